"""Every file a sweep writes about its trials, in ``output.dir``: the results table (one row per
trial: swept values, status, final metrics, steps, seconds) as ``results.csv``, ``results.md`` and
``results.json``; its plot ``results.png`` (per-trial curves of the sweep metric; the final metric per
trial); and, with ``evaluate``, the ablation table of the trials' ``conla evaluate`` metrics as
``evaluation.csv`` and ``evaluation.md``, its columns listed once in ``EVAL_COLUMNS``. Running the sweep is :mod:`conla.tune.sweep`'s."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

SHOWN_METRICS = (
    "loss/mse",
    "loss/total",
    "loss/action",
    "loss/visual",
    "codebook/usage",
    "codebook/perplexity",
)


RESULTS_CSV, RESULTS_MD, RESULTS_JSON, RESULTS_PNG = (
    "results.csv",
    "results.md",
    "results.json",
    "results.png",
)
EVALUATION_CSV, EVALUATION_MD = "evaluation.csv", "evaluation.md"


@dataclasses.dataclass(frozen=True)
class EvalColumn:
    """One column of the evaluation table: the first of ``paths`` (dotted, into ``conla evaluate``'s
    metrics.json) that holds a number (or, with ``text``, a string), passed through ``derive(value,
    metrics)`` when given. A column whose metric is absent (an older or newer evaluate, a measurement
    that was skipped) shows ``-``. ``plot``: a panel of the seed summary's plot."""

    name: str
    paths: tuple[str, ...]
    derive: Callable[[Any, Mapping[str, Any]], Any] | None = None
    plot: bool = False
    text: bool = False  # not a metric: shown per trial, left out of the mean over seeds

    def value(self, metrics: Mapping[str, Any]) -> Any:
        for path in self.paths:
            found = _dig(metrics, tuple(path.split(".")))
            if found is None or isinstance(found, Mapping | list):
                continue
            if not self.text and (isinstance(found, bool) or not isinstance(found, int | float)):
                continue
            return self.derive(found, metrics) if self.derive else found
        return None


def _codes_used(usage: float, metrics: Mapping[str, Any]) -> int | None:
    size = _dig(metrics, ("codebook", "codebook_size")) or _dig(metrics, ("export", "codebook_size"))
    return round(usage * size) if isinstance(size, int) else None


def _counterfactual(embedding: str, relation: str, *older: str) -> tuple[str, ...]:
    """The path of a counterfactual similarity, then the names other versions of evaluate give it."""
    return (f"counterfactual.{embedding}.{relation}", *(f"counterfactual.{o}" for o in older))


# The evaluation table (evaluation.csv / .md) and the summary over seeds: one place for its columns.
EVAL_COLUMNS = [
    EvalColumn("evaluated on", ("data.dir",), text=True),
    EvalColumn("perplexity", ("codebook.perplexity",), plot=True),
    EvalColumn("codes used", ("codebook.usage",), derive=_codes_used, plot=True),
    EvalColumn("sequences", ("codebook.distinct_sequences",)),
    EvalColumn("NMI", ("clustering.sequence.nmi",), plot=True),
    EvalColumn("NMI adj.", ("clustering.sequence.nmi_adjusted",)),
    EvalColumn("class from Z_a", ("probes.class_from_z_a.test_accuracy",), plot=True),
    EvalColumn("class from Z_v", ("probes.class_from_z_v.test_accuracy",)),
    EvalColumn("class from codes", ("probes.class_from_codes.test_accuracy",), plot=True),
    # The same two measures on each pair's own reconstruction: what the transplant can reach at most,
    # since a decoder that loses the object in its own prediction loses it in a transplanted one too.
    EvalColumn("recon. direction", ("reconstruction.direction.accuracy",)),
    EvalColumn("recon. located", ("reconstruction.direction.lost",), derive=lambda lost, _: 1.0 - lost),
    EvalColumn("transplant match", ("transplant.accuracy",)),
    # The share of transplanted decodes in which the object locator found the object at all.
    EvalColumn("transplant located", ("transplant.lost",), derive=lambda lost, _: 1.0 - lost),
    EvalColumn("recon. MSE", ("reconstruction.mse",), plot=True),
    EvalColumn("copy O_t MSE", ("reconstruction.copy_mse",)),
    # The same copy scaled to O_t+k's light: the baseline of a ``model.light`` decoder.
    EvalColumn("copy, O_t+k's light", ("reconstruction.copy_light_mse",)),
    EvalColumn("mean-colour MSE", ("reconstruction.mean_colour_mse",)),
    EvalColumn("MSE, another clip's latent", ("reconstruction.shuffled_latent_mse",)),
    # Whole-code agreement of (O_t+k, O_t) with (O_t, O_t+k): high when the code ignores the motion.
    EvalColumn(
        "reverse agreement",
        ("reconstruction.reverse_code_agreement.sequence", "reconstruction.reverse_code_agreement"),
        plot=True,
    ),
    # On a counterfactual set: mean cosine of pairs with the same motion in another scene, and of
    # pairs in the same scene with another motion (Z_a should follow the motion, Z_v the scene).
    EvalColumn(
        "Z_a cos same motion", _counterfactual("z_a", "same_motion_other_scene", "z_a.same_motion"), plot=True
    ),
    EvalColumn(
        "Z_a cos same scene", _counterfactual("z_a", "same_scene_other_motion", "z_a.same_scene"), plot=True
    ),
    EvalColumn("Z_v cos same motion", _counterfactual("z_v", "same_motion_other_scene", "z_v.same_motion")),
    EvalColumn("Z_v cos same scene", _counterfactual("z_v", "same_scene_other_motion", "z_v.same_scene")),
    # The share of such pairs whose whole code is identical.
    EvalColumn(
        "same code, same motion",
        _counterfactual("codes", "identical.same_motion_other_scene", "codes.same_motion_code_share"),
    ),
    EvalColumn(
        "same code, same scene",
        _counterfactual("codes", "identical.same_scene_other_motion", "codes.same_scene_code_share"),
    ),
]


def write_csv(path: Path, header: Sequence[str], body: Sequence[Sequence[str]]) -> Path:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(body)
    return path


def markdown_table(header: Sequence[str], body: Sequence[Sequence[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(row) + " |" for row in body),
    ]


# ----------------------------------------------------------------------------- the results table


def columns(keys: Sequence[str], metric: str) -> list[str]:
    shown = [metric, *(m for m in SHOWN_METRICS if m != metric)]
    return ["trial", *keys, "status", *shown, "step", "seconds"]


def _cell(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def table_rows(rows: Sequence[Mapping[str, Any]], keys: Sequence[str], metric: str) -> list[list[str]]:
    out = []
    for row in rows:
        metrics = row["metrics"]
        shown = [metric, *(m for m in SHOWN_METRICS if m != metric)]
        out.append(
            [
                row["trial"],
                *(_cell(row["values"].get(k)) for k in keys),
                row["status"],
                *(_cell(metrics.get(m)) for m in shown),
                _cell(row.get("step")),
                _cell(round(row["seconds"], 1) if row.get("seconds") is not None else None),
            ]
        )
    return out


def best_row(rows: Sequence[Mapping[str, Any]], metric: str, mode: str) -> Mapping[str, Any] | None:
    scored = [r for r in rows if isinstance(r["metrics"].get(metric), int | float) and r["status"] != "error"]
    if not scored:
        return None
    pick = min if mode == "min" else max
    return pick(scored, key=lambda r: r["metrics"][metric])


def write_tables(
    rows: Sequence[Mapping[str, Any]], keys: Sequence[str], metric: str, mode: str, out: Path, title: str
) -> tuple[Path, Path]:
    """``results.csv`` and ``results.md`` in ``out``."""
    header = columns(keys, metric)
    body = table_rows(rows, keys, metric)
    csv_path = write_csv(out / RESULTS_CSV, header, body)
    best = best_row(rows, metric, mode)
    lines = [f"# {title}", ""]
    if best is not None:
        shown = ", ".join(f"{k}={_cell(v)}" for k, v in best["values"].items())
        lines += [
            f"Best by {metric} ({mode}): {best['trial']} ({shown}): {_cell(best['metrics'][metric])}",
            "",
        ]
    lines += markdown_table(header, [[cell.replace("|", "\\|") for cell in row] for row in body])
    errors = [r for r in rows if r.get("error")]
    if errors:
        lines += ["", "Errors:", ""] + [
            f"- {r['trial']}: {str(r['error']).splitlines()[0][:300]}" for r in errors
        ]
    md_path = out / RESULTS_MD
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


def write_json(rows: Sequence[Mapping[str, Any]], out: Path) -> Path:
    """``results.json`` in ``out``: the rows whole (errors, exports, every numeric metric)."""
    path = out / RESULTS_JSON
    path.write_text(json.dumps(rows, indent=2, default=str))
    return path


# ----------------------------------------------------------------------------- the plot


def values_label(values: Mapping[str, Any]) -> str:
    return ", ".join(f"{k.split('.')[-1]}={_cell(v)}" for k, v in values.items())


def plot_results(
    rows: Sequence[Mapping[str, Any]],
    curves: Mapping[str, Sequence[tuple[int, float]]],
    keys: Sequence[str],
    metric: str,
    path: Path,
    log_x: bool = False,
) -> Path:
    """Left: the metric over steps, one line per trial. Right: the final metric against the swept
    value (one numeric key) or per trial (a bar each)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5))
    for row in rows:
        points = curves.get(row["trial"]) or []
        if points:
            steps, values = zip(*points, strict=True)
            left.plot(
                steps,
                values,
                marker="." if len(points) < 30 else None,
                label=f"{row['trial']}: {values_label(row['values'])}",
            )
    left.set_xlabel("step")
    left.set_ylabel(metric)
    left.set_title(f"{metric} per trial")
    if left.lines:
        left.legend(fontsize=7)
    scored = [r for r in rows if isinstance(r["metrics"].get(metric), int | float)]
    numeric = len(keys) == 1 and all(
        isinstance(r["values"].get(keys[0]), int | float) and not isinstance(r["values"].get(keys[0]), bool)
        for r in scored
    )
    if scored and numeric:
        xs = [r["values"][keys[0]] for r in scored]
        right.scatter(xs, [r["metrics"][metric] for r in scored], color="#3b7dd8")
        right.set_xlabel(keys[0])
        if log_x:
            right.set_xscale("log")
    elif scored:
        right.bar(range(len(scored)), [r["metrics"][metric] for r in scored], color="#3b7dd8")
        right.set_xticks(
            range(len(scored)),
            [values_label(r["values"]) for r in scored],
            rotation=30,
            ha="right",
            fontsize=7,
        )
    right.set_ylabel(f"final {metric}")
    right.set_title(f"final {metric} per trial")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- the evaluation table


def _dig(metrics: Mapping[str, Any], path: tuple[str, ...]) -> Any:
    node: Any = metrics
    for key in path:
        if not isinstance(node, Mapping) or key not in node:
            return None
        node = node[key]
    return node


def evaluation_values(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The evaluation table's columns (EVAL_COLUMNS) out of ``conla evaluate``'s metrics."""
    return {col.name: col.value(metrics) for col in EVAL_COLUMNS}


def _evaluation_cell(value: Any) -> str:
    return "-" if value is None else (f"{value:.3f}" if isinstance(value, float) else str(value))


def evaluation_header(keys: Sequence[str], metric: str) -> list[str]:
    return ["trial", *keys, "steps", f"final {metric}", *(c.name for c in EVAL_COLUMNS)]


def write_evaluation(
    table: Sequence[tuple[Mapping[str, Any], Mapping[str, Any]]],
    keys: Sequence[str],
    metric: str,
    out: Path,
    name: str,
    evaluated_on: str | None = None,
) -> tuple[Path, Path]:
    """``evaluation.csv`` and ``evaluation.md`` in ``out``: one line per (row, evaluation_values) of
    ``table``, the evaluated trials side by side. The CSV keeps 6 significant digits and leaves a
    missing value empty; the Markdown shows 3 decimals and ``-``. ``evaluated_on``: the one folder
    every export was evaluated on (None: each on the data it trained on)."""
    header = evaluation_header(keys, metric)

    def cells(row: Mapping[str, Any], values: Mapping[str, Any]) -> list[Any]:
        return [
            row["trial"],
            *(row["values"].get(k) for k in keys),
            row.get("step"),
            row["metrics"].get(metric),
            *(values[c.name] for c in EVAL_COLUMNS),
        ]

    rows = [cells(row, values) for row, values in table]
    csv_path = write_csv(out / EVALUATION_CSV, header, [[_cell(v) for v in r] for r in rows])
    where = f"on `{evaluated_on}` (`evaluate_data`)" if evaluated_on else "each on the data it trained on"
    md = [
        f"# Sweep {name}: every trial's export evaluated (`conla evaluate`)",
        "",
        f"Evaluated {where}.",
        "",
        *markdown_table(header, [[_evaluation_cell(v) for v in r] for r in rows]),
        "",
    ]
    md_path = out / EVALUATION_MD
    md_path.write_text("\n".join(md))
    return csv_path, md_path
