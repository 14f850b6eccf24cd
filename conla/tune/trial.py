"""The trial side of a sweep: what a Tune trial process gets (:class:`TrialContext`, plain data) and
runs (:func:`run_trial`: one ``conla stage1`` job with the trial's values, its reports reaching Tune)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from conla import storage
from conla.tune.cleanup import placement_group_recorder
from conla.tune.config import FRACTION_KEY, resolve_path, stage1_for
from conla.tune.runs import open_run


@dataclasses.dataclass
class TrialContext:
    """What a trial process needs (plain data: it travels to Tune's trial actors)."""

    base: dict[str, Any]  # the stage-1 job, raw keys
    cwd: str  # the driver's working directory: trials run elsewhere, relative paths resolve against it
    trials_dir: str  # a folder or an object-store URI
    subsets: dict[str, str]  # "<data.dir>|<fraction>" -> the subset folder
    tracking: dict[str, Any] | None  # the trials' tracking section (None: tracking off)
    ray: dict[str, Any]
    parent_uri: str | None
    parent_id: str | None
    run_prefix: str

    def stage1_config(self, values: dict[str, Any], trial: str):
        """The stage-1 config of one trial, every path absolute, its own output folder and MLflow run."""
        cfg = stage1_for(self.base, values)
        cwd = Path(self.cwd)
        data_dir = resolve_path(cfg.data.dir, cwd)
        if FRACTION_KEY in values:
            data_dir = self.subsets.get(subset_key(data_dir, values[FRACTION_KEY]), data_dir)
        tracking = (
            {**self.tracking, "run_name": f"{self.run_prefix}-{trial}"}
            if self.tracking
            else {"enabled": False}
        )
        extra = {
            "data": {"dir": data_dir},
            "init": {"from": resolve_path(cfg.init.from_, cwd)},
            "output": {"dir": storage.join(self.trials_dir, trial), "overwrite": True},
            "tracking": tracking,
            "ray": self.ray,
        }
        return stage1_for(self.base, values, extra)


def subset_key(data_dir: str | None, fraction: float) -> str:
    return f"{data_dir}|{float(fraction):g}"


def trial_name(trial: Any) -> str:
    """``trial-000``, from the counter Tune puts at the end of a trial id (stable under restore)."""
    suffix = str(trial.trial_id).rsplit("_", 1)[-1]
    return f"trial-{int(suffix):03d}" if suffix.isdigit() else f"trial-{trial.trial_id}"


def run_trial(values: dict[str, Any], ctx: TrialContext) -> None:
    """Tune trainable: one stage-1 run with the trial's values; Train reports reach Tune."""
    from ray import tune
    from ray.tune.integration.ray_train import TuneReportCallback

    from conla.train.stage1 import run_stage1

    trial = tune.get_context().get_trial_name()
    cfg = ctx.stage1_config(values, trial)
    t0 = time.perf_counter()
    callbacks = [TuneReportCallback(), placement_group_recorder(cfg.output.dir)]
    result = run_stage1(
        cfg, parent=open_run(ctx.parent_uri, ctx.parent_id), callbacks=[c for c in callbacks if c is not None]
    )
    # One last report marks the trial complete (a trial stopped by the scheduler never gets here).
    tune.report(
        {
            **result.metrics,
            "step": result.step,
            "trial/completed": 1,
            "trial/seconds": time.perf_counter() - t0,
            "trial/export": str(result.export_dir),
        }
    )
