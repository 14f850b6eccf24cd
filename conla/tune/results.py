"""The sweep's results: one row per trial (swept values, status, final metrics, steps, seconds) as
CSV and Markdown, and a plot (per-trial curves of the sweep metric; the final metric per trial)."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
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
    csv_path, md_path = out / "results.csv", out / "results.md"
    with csv_path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(body)
    best = best_row(rows, metric, mode)
    lines = [f"# {title}", ""]
    if best is not None:
        shown = ", ".join(f"{k}={_cell(v)}" for k, v in best["values"].items())
        lines += [
            f"Best by {metric} ({mode}): {best['trial']} ({shown}): {_cell(best['metrics'][metric])}",
            "",
        ]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in body]
    errors = [r for r in rows if r.get("error")]
    if errors:
        lines += ["", "Errors:", ""] + [
            f"- {r['trial']}: {str(r['error']).splitlines()[0][:300]}" for r in errors
        ]
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


def _label(values: Mapping[str, Any]) -> str:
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
                label=f"{row['trial']}: {_label(row['values'])}",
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
            range(len(scored)), [_label(r["values"]) for r in scored], rotation=30, ha="right", fontsize=7
        )
    right.set_ylabel(f"final {metric}")
    right.set_title(f"final {metric} per trial")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
