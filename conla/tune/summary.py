"""A sweep's study over seeds (``seed_key``): the evaluated trials grouped by the other swept keys,
each metric as mean and sample standard deviation over the seeds that finished, written as
``evaluation_summary.csv`` and ``.md`` and plotted as ``evaluation_summary.png`` (bars with std error
bars, one panel per key metric). The per-trial table is :mod:`conla.tune.results`'s."""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from conla.tune.results import EVAL_COLUMNS, markdown_table, values_label, write_csv

SUMMARY_CSV, SUMMARY_MD, SUMMARY_PNG = (
    "evaluation_summary.csv",
    "evaluation_summary.md",
    "evaluation_summary.png",
)


@dataclasses.dataclass(frozen=True)
class Stat:
    """One metric of one group: mean and sample standard deviation (ddof=1; None for one value)
    over the ``n`` trials that have it."""

    mean: float
    std: float | None
    n: int

    @classmethod
    def of(cls, values: Sequence[Any]) -> Stat | None:
        numbers = [
            float(v)
            for v in values
            if isinstance(v, int | float) and not isinstance(v, bool) and not math.isnan(v)
        ]
        if not numbers:
            return None
        std = statistics.stdev(numbers) if len(numbers) > 1 else None
        return cls(statistics.fmean(numbers), std, len(numbers))


@dataclasses.dataclass
class Group:
    """The trials of one combination of the other swept keys."""

    values: dict[str, Any]  # the other swept keys' values
    seeds: list[Any]  # the seed of each trial in the group
    stats: dict[str, Stat | None]  # column -> its statistic (None: no trial has it)

    @property
    def n(self) -> int:
        return len(self.seeds)


def summarize(
    records: Sequence[Mapping[str, Any]], keys: Sequence[str], seed_key: str, columns: Sequence[str]
) -> list[Group]:
    """Group ``records`` (flat: each swept key and each column -> its value) by every swept key in
    ``keys`` but ``seed_key``, in the order the groups first appear, and take each column's
    :class:`Stat` over the group's records that have a number for it."""
    others = [k for k in keys if k != seed_key]
    grouped: dict[str, list[Mapping[str, Any]]] = {}
    for record in records:
        ident = json.dumps([record.get(k) for k in others], default=str)
        grouped.setdefault(ident, []).append(record)
    return [
        Group(
            values={k: members[0].get(k) for k in others},
            seeds=[m.get(seed_key) for m in members],
            stats={c: Stat.of([m.get(c) for m in members]) for c in columns},
        )
        for members in grouped.values()
    ]


def summary_columns(metric: str) -> list[str]:
    """The columns averaged over seeds: the final training metric, then every evaluation metric."""
    return [f"final {metric}", *(c.name for c in EVAL_COLUMNS if not c.text)]


def stat_cell(stat: Stat | None, n: int) -> str:
    """``mean ± std`` (the Markdown cell); ``(n=k)`` when fewer than the group's ``n`` trials have it."""
    if stat is None:
        return "-"
    shown = f"{stat.mean:.4g}" if stat.std is None else f"{stat.mean:.4g} ± {stat.std:.2g}"
    return shown if stat.n == n else f"{shown} (n={stat.n})"


def _number(value: float | None) -> str:
    return "" if value is None else repr(float(value))  # reads back to the same float


def _shown(value: Any) -> str:
    return "" if value is None else str(value)


def write_summary(
    groups: Sequence[Group],
    keys: Sequence[str],
    seed_key: str,
    columns: Sequence[str],
    out: Path,
    name: str,
    evaluated_on: str | None = None,
) -> tuple[Path, Path]:
    """``evaluation_summary.csv`` (per column: mean, std, n; exact floats) and
    ``evaluation_summary.md`` (per column: ``mean ± std``) in ``out``, one row per group."""
    others = [k for k in keys if k != seed_key]
    seeds = [", ".join(_shown(s) for s in g.seeds) for g in groups]
    csv_header = [*others, "n", "seeds", *(f"{c} {part}" for c in columns for part in ("mean", "std", "n"))]
    csv_body = [
        [
            *(_shown(g.values[k]) for k in others),
            str(g.n),
            shown_seeds,
            *(
                cell
                for c in columns
                for cell in (
                    (_number(g.stats[c].mean), _number(g.stats[c].std), str(g.stats[c].n))
                    if g.stats[c]
                    else ("", "", "0")
                )
            ),
        ]
        for g, shown_seeds in zip(groups, seeds, strict=True)
    ]
    csv_path = write_csv(out / SUMMARY_CSV, csv_header, csv_body)
    md_header = [*others, "n", seed_key, *columns]
    md_body = [
        [
            *(_shown(g.values[k]) for k in others),
            str(g.n),
            shown_seeds,
            *(stat_cell(g.stats[c], g.n) for c in columns),
        ]
        for g, shown_seeds in zip(groups, seeds, strict=True)
    ]
    where = f"on `{evaluated_on}` (`evaluate_data`)" if evaluated_on else "each on the data it trained on"
    md = [
        f"# Sweep {name}: mean ± std over {seed_key}",
        "",
        f"Each cell: the mean ± the sample standard deviation (ddof=1) over the n trials of the row "
        f"that finished and were evaluated ({where}); `(n=k)` where only k of them have the metric.",
        "",
        *markdown_table(md_header, md_body),
        "",
    ]
    md_path = out / SUMMARY_MD
    md_path.write_text("\n".join(md))
    return csv_path, md_path


def plotted_columns(metric: str) -> list[str]:
    return [f"final {metric}", *(c.name for c in EVAL_COLUMNS if c.plot)]


def plot_summary(groups: Sequence[Group], columns: Sequence[str], seed_key: str, path: Path) -> Path:
    """One panel per column that some group has: a bar per group at its mean, the std as error bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [c for c in columns if any(g.stats.get(c) for g in groups)]
    cols = max(1, min(4, len(shown)))
    rows = max(1, math.ceil(len(shown) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.2 * rows), squeeze=False)
    labels = [values_label(g.values) or "all" for g in groups]
    for ax, column in zip(axes.flat, shown, strict=False):
        stats = [g.stats.get(column) for g in groups]
        means = [s.mean if s else math.nan for s in stats]
        errors = [s.std if s and s.std is not None else math.nan for s in stats]  # none for one value
        ax.bar(range(len(groups)), means, yerr=errors, capsize=4, color="#3b7dd8")
        ax.set_xticks(range(len(groups)), labels, rotation=30, ha="right", fontsize=7)
        ax.set_title(column, fontsize=9)
    for ax in list(axes.flat)[len(shown) :]:
        ax.axis("off")
    fig.suptitle(f"mean ± std over {seed_key} (n = {', '.join(str(g.n) for g in groups)})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_seed_study(
    records: Sequence[Mapping[str, Any]],
    keys: Sequence[str],
    seed_key: str,
    metric: str,
    out: Path,
    name: str,
    evaluated_on: str | None = None,
) -> list[Path]:
    """The study over seeds of ``records`` (each swept key, ``final <metric>`` and the evaluation
    columns -> its value): ``evaluation_summary.csv`` / ``.md`` / ``.png`` in ``out``."""
    columns = summary_columns(metric)
    groups = summarize(records, keys, seed_key, columns)
    csv_path, md_path = write_summary(groups, keys, seed_key, columns, out, name, evaluated_on)
    png = plot_summary(groups, plotted_columns(metric), seed_key, out / SUMMARY_PNG)
    return [csv_path, md_path, png]
