"""The driver side that stage 1 and the policy stages share: fit the ``TorchTrainer`` whose run name
is the MLflow run's (a rerun resumes from its last checkpoint), then record what came out.

    trained = fit_stage(ctx, loop, loop_config, dataset, "stage 1")
    ... write the export from trained.checkpoint ...
    finish_stage(ctx, trained, export_dir, [export_dir / "export.json"], "conla-lam")
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

from conla import storage
from conla.config import to_dict
from conla.job import JobContext
from conla.models.mlflow_models import LoggedExport
from conla.tracking import resolve_uri


@dataclasses.dataclass
class Trained:
    checkpoint: str  # the last checkpoint's folder (a local copy of it for an object store)
    step: int
    metrics: dict[str, float]  # the last report's numbers
    checkpoint_uri: str | None = None  # where the checkpoint lives when that is an object store

    @property
    def location(self) -> str:
        """Where the checkpoint is kept: its object-store URI, or its folder."""
        return self.checkpoint_uri or self.checkpoint


def fit_stage(
    ctx: JobContext, loop, loop_config: dict[str, Any], dataset, label: str, callbacks=None
) -> Trained:
    """Train with Ray Train + DeepSpeed; ``loop_config`` gets the config, the MLflow run and the device."""
    from conla import logs
    from conla.train.checkpoint import checkpoint_state, torch_trainer
    from conla.train.guards import fit

    cfg, run = ctx.cfg, ctx.run
    env = {"DS_ACCELERATOR": "cuda" if cfg.scaling.use_gpu else "cpu"}
    if cfg.tracking.enabled:
        env["MLFLOW_TRACKING_URI"] = resolve_uri(cfg.tracking)
    # Where the object store is (rank 0 logs artifacts to it); the credentials stay the nodes' own.
    env.update({k: os.environ[k] for k in storage.ENDPOINT_ENV if os.environ.get(k)})
    trainer = torch_trainer(
        loop,
        loop_config={
            "cfg": to_dict(cfg),
            "run_id": run.run_id,
            "tracking_uri": run.uri,
            "use_gpu": cfg.scaling.use_gpu,
            "interactive": logs.interactive(),  # decided here: a worker's stdout is never a terminal
            "fetched": ctx.fetched,  # a worker on another node copies these from the store itself
            **loop_config,
        },
        cfg=cfg,
        name=ctx.run_name,
        out=ctx.dest,
        env=env,
        dataset=dataset,
        callbacks=callbacks,
    )
    result = fit(trainer, ctx.dest, label)
    if result.checkpoint is None:
        raise RuntimeError(f"{label} ended without a checkpoint: {result.error}")
    metrics = {k: float(v) for k, v in (result.metrics or {}).items() if isinstance(v, int | float)}
    if not storage.is_remote(ctx.dest):
        state = checkpoint_state(result.checkpoint.path)
        return Trained(result.checkpoint.path, int(state["step"]), metrics)
    # In an object store: the checkpoint is read from a local copy; its URI is what gets recorded.
    uri = f"{storage.scheme(ctx.dest)}://{result.checkpoint.path}"
    local = storage.local_copy(uri, "checkpoints")
    return Trained(str(local), int(checkpoint_state(local)["step"]), metrics, uri)


def finish_stage(
    ctx: JobContext, trained: Trained, export_dir: Path, artifacts: list[Path], model_name: str
) -> LoggedExport | None:
    """Tag the MLflow run with the checkpoint and the export, log the export's description files,
    log the export as an MLflow model registered as ``tracking.registered_model`` (default
    ``model_name``), and write ``result.json``. The logged model, or None (tracking or
    ``tracking.log_model`` off)."""
    from conla.models.mlflow_models import log_export

    run, tracking = ctx.run, ctx.cfg.tracking
    export = (
        storage.join(ctx.dest, str(export_dir.relative_to(ctx.out)))
        if export_dir.is_relative_to(ctx.out)
        else str(export_dir)
    )
    run.set_tags({"conla.checkpoint": trained.location, "conla.export": export})
    for path in artifacts:
        run.log_artifact(path)
    logged = None
    if tracking.log_model:
        name = model_name if tracking.registered_model is None else tracking.registered_model
        logged = log_export(run, export_dir, name)
    (ctx.out / "result.json").write_text(
        json.dumps(
            {
                "step": trained.step,
                "checkpoint": trained.location,
                "export": export,
                "metrics": trained.metrics,
                "model": dataclasses.asdict(logged) if logged else None,
            },
            indent=2,
        )
    )
    return logged
