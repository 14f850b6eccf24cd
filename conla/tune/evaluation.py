"""The evaluation of a sweep's trials (``evaluate``): ``conla evaluate`` on every finished trial's
export, on the held-out folder ``evaluate_data`` (checked before any work by
:func:`check_evaluate_data`) or else on the data the trial trained on; the per-trial table of
:mod:`conla.tune.results` and, with ``seed_key``, the summary over seeds of :mod:`conla.tune.summary`.
Running the trials is :mod:`conla.tune.sweep`'s."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from conla import storage
from conla.config import ConfigError, build, to_dict
from conla.tune.config import SweepConfig, check_points, resolve_path
from conla.tune.results import evaluation_values, write_evaluation


def check_evaluate_data(cfg: SweepConfig) -> str | None:
    """``evaluate_data`` resolved: a prepared folder whose frames the model of every trial takes."""
    from conla.data.tables import describe_pairs

    folder = resolve_path(cfg.evaluate_data, Path.cwd())
    if not folder:
        return None
    try:
        info = describe_pairs(folder)
    except ConfigError as err:
        raise ConfigError(f"evaluate_data: {str(err).removeprefix('data.dir: ')}") from None
    base = cfg.base_data()
    sizes = sorted({cfg.trial_config(p, base).model.image_size for p in check_points(cfg.space)})
    if sizes != [info["size"]]:
        shown = " and ".join(f"{s} px" for s in sizes)
        raise ConfigError(
            f"evaluate_data: {folder} holds {info['size']} px pairs but the trials' model takes {shown}; "
            f"prepare it with pairs.size={sizes[0]}"
        )
    return folder


def evaluate_trials(
    rows: list[dict[str, Any]],
    keys: list[str],
    out: Path,
    cfg: SweepConfig,
    run,
    name: str,
    evaluate_data: str | None = None,
) -> list[Path]:
    """``conla evaluate`` on each finished trial's export, on ``evaluate_data`` (held-out clips) or
    else on the data the trial trained on; writes evaluation.csv / evaluation.md with the trials side
    by side (the ablation table) and, with ``seed_key``, the summary over seeds and its plot."""
    import yaml

    from conla.eval import run_evaluate
    from conla.eval.config import EvaluateConfig

    table = []
    for row in rows:
        if row["status"] != "completed" or not row.get("export"):
            continue
        trial_dir = storage.parent(row["export"])  # a folder or an object-store URI
        data_dir = (
            evaluate_data
            or yaml.safe_load(storage.read_text(storage.join(trial_dir, "config.yaml")))["data"]["dir"]
        )
        tracking = {**to_dict(cfg.tracking), "run_name": f"{name}-{row['trial']}-evaluate"}
        ev_cfg = build(
            EvaluateConfig,
            {
                "data": {"dir": data_dir},
                "init": {"from": row["export"]},
                "device": "cpu",
                "output": {"dir": storage.join(trial_dir, "evaluate"), "overwrite": True},
                "tracking": tracking,
            },
        )
        result = run_evaluate(ev_cfg, parent=run)
        row["evaluation"] = str(result.output_dir)
        table.append((row, evaluation_values(result.metrics)))
    csv_path, md_path = write_evaluation(table, keys, cfg.metric, out, name, evaluate_data)
    print(md_path.read_text())
    paths = [csv_path, md_path]
    if cfg.seed_key:
        paths += summarize_seeds(table, keys, cfg, out, name, evaluate_data)
    return paths


def summarize_seeds(
    table: list[tuple[dict[str, Any], dict[str, Any]]],
    keys: list[str],
    cfg: SweepConfig,
    out: Path,
    name: str,
    evaluate_data: str | None,
) -> list[Path]:
    """evaluation_summary.csv / .md / .png: the evaluated trials' metrics, mean ± std over ``seed_key``."""
    from conla.tune.summary import write_seed_study

    final = f"final {cfg.metric}"
    records = [{**row["values"], final: row["metrics"].get(cfg.metric), **values} for row, values in table]
    paths = write_seed_study(records, keys, cfg.seed_key, cfg.metric, out, name, evaluate_data)
    print(paths[1].read_text())
    return paths
