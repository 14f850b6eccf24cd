"""Mean ± std over seeds of stage-1 runs trained one by one, as ``conla sweep`` summarises its trials.

    python tools/summarize_runs.py outputs/study/pool/conla-center-*-seed? --out outputs/study/table3-center
    python tools/summarize_runs.py RUN... --keys preset data.fraction --out DIR
    python tools/summarize_runs.py RUN... --evaluation real-ssv2 --out DIR   # RUN/real-ssv2/metrics.json

Each RUN is a ``conla stage1`` output folder (``config.yaml``, ``result.json``) that ``conla evaluate``
has scored into ``RUN/evaluate`` (or into the folder inside RUN that ``--evaluation`` names). The runs
are grouped by ``--keys`` (``preset``: the Table 3 variant whose settings the run's config holds; any
other key: a dotted path into ``config.yaml``), each group's seeds are ``--seed-key``'s values, and
``evaluation_summary.csv`` / ``.md`` / ``.png`` are written to ``--out`` with the columns of a sweep's
summary (:mod:`conla.tune.summary`). A run that is not finished or not evaluated is named and left out.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import yaml

from conla.train.config import Stage1Config
from conla.tune.results import evaluation_values
from conla.tune.summary import write_seed_study


def _dig(config: dict[str, Any], key: str) -> Any:
    value: Any = config
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            raise KeyError(key)
        value = value[part]
    return value


def variant(config: dict[str, Any]) -> str | None:
    """The Table 3 preset whose every setting ``config`` holds, else None."""
    for name, settings in Stage1Config.PRESETS.items():
        if all(
            _dig(config, f"{section}.{key}") == value
            for section, values in settings.items()
            for key, value in values.items()
        ):
            return name
    return None


def record(
    run: Path, keys: list[str], seed_key: str, metric: str, evaluation: str = "evaluate"
) -> dict[str, Any]:
    """One run's swept values, its final training metric and its evaluation columns."""
    config = yaml.safe_load((run / "config.yaml").read_text())
    result = json.loads((run / "result.json").read_text())
    metrics = json.loads((run / evaluation / "metrics.json").read_text())
    values = {k: (variant(config) if k == "preset" else _dig(config, k)) for k in [*keys, seed_key]}
    return {**values, f"final {metric}": result["metrics"].get(metric), **evaluation_values(metrics)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="conla stage1 output folders")
    parser.add_argument("--keys", nargs="+", default=["preset"], help="what groups the runs")
    parser.add_argument("--seed-key", default="data.seed")
    parser.add_argument("--metric", default="loss/mse", help="the final training metric shown")
    parser.add_argument("--evaluation", default="evaluate", help="the conla evaluate output inside each run")
    parser.add_argument("--out", type=Path, required=True, help="folder for evaluation_summary.*")
    args = parser.parse_args(argv)

    records = []
    for run in args.runs:
        missing = [
            f
            for f in ("config.yaml", "result.json", f"{args.evaluation}/metrics.json")
            if not (run / f).is_file()
        ]
        if missing:
            print(f"{run}: left out, no {' and no '.join(missing)}", file=sys.stderr)
            continue
        try:
            records.append(record(run, args.keys, args.seed_key, args.metric, args.evaluation))
        except KeyError as err:
            parser.error(
                f"{run / 'config.yaml'}: no key {err.args[0]!r} (--keys and --seed-key name config keys)"
            )
    if not records:
        parser.error("no run is finished and evaluated")
    args.out.mkdir(parents=True, exist_ok=True)
    keys = [*args.keys, args.seed_key]
    _, md, _ = write_seed_study(records, keys, args.seed_key, args.metric, args.out, args.out.name)
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
