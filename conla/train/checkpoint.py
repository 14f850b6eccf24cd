"""Checkpoints through Ray Train: every rank saves its DeepSpeed shards, ``ray.train.report`` merges
them into one folder in the run's storage; ``state.json`` (rank 0) records the step and the MLflow run.
A save that did not finish is never registered by Ray Train (and has no ``state.json``), so it is never
resumed from (tests/train/test_faults.py)."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

STATE = "state.json"
TAG = "model"  # one DeepSpeed tag per checkpoint folder: each report is its own folder


def save_and_report(engine, step: int, metrics: dict[str, Any], state: dict[str, Any]) -> None:
    """Collective: every rank calls it at the same step."""
    import ray.train
    from ray.train import Checkpoint

    with tempfile.TemporaryDirectory() as tmp:
        engine.save_checkpoint(tmp, tag=TAG)
        if ray.train.get_context().get_world_rank() == 0:
            (Path(tmp) / STATE).write_text(json.dumps({**state, "step": step}))
        ray.train.report({**metrics, "step": step}, checkpoint=Checkpoint.from_directory(tmp))


def restore(engine) -> dict[str, Any] | None:
    """Load the latest reported checkpoint into ``engine``; its state, or None to start fresh."""
    import ray.train

    checkpoint = ray.train.get_checkpoint()
    if checkpoint is None:
        return None
    with checkpoint.as_directory() as folder:
        state_file = Path(folder) / STATE
        if not state_file.is_file():
            # Ray Train registers a checkpoint only once every rank reported it, so this should not
            # happen; if it does, starting over silently would throw the run's progress away.
            raise RuntimeError(
                f"the checkpoint to resume from, {checkpoint.path}, has no {STATE} (an interrupted save?); "
                "remove it from the run's storage to resume from the one before"
            )
        engine.load_checkpoint(folder, tag=TAG)
        return json.loads(state_file.read_text())


def consolidated_state_dict(checkpoint_dir: str | Path) -> dict:
    """fp32 weights from a DeepSpeed checkpoint of any ZeRO stage (merges the rank shards)."""
    folder = Path(checkpoint_dir) / TAG
    if not any(folder.glob("*optim_states.pt")) or not any(folder.glob("zero_pp_rank_*")):
        # ZeRO off (one fp32 worker): the module's own state dict is the full fp32 model.
        import torch

        return torch.load(folder / "mp_rank_00_model_states.pt", map_location="cpu", weights_only=False)[
            "module"
        ]
    from deepspeed.utils.zero_to_fp32 import get_fp32_state_dict_from_zero_checkpoint

    from conla.logs import ZERO_TO_FP32_LINES, drop_lines

    with drop_lines(*ZERO_TO_FP32_LINES):
        return get_fp32_state_dict_from_zero_checkpoint(str(checkpoint_dir), tag=TAG)


def checkpoint_state(checkpoint_dir: str | Path) -> dict[str, Any]:
    return json.loads((Path(checkpoint_dir) / STATE).read_text())


def train_storage(dest: str) -> tuple[str, Any]:
    """Ray Train's ``(storage_path, storage_filesystem)`` for the output location ``dest``: ``<dest>/ray``
    on the local disk, or in the object store (every node writes its checkpoints there, so no shared
    file system is needed)."""
    from conla import storage

    where = storage.join(dest, "ray")
    if not storage.is_remote(where):
        return str(Path(where)), None
    fs, path = storage.resolve(where)
    return path, fs


def torch_trainer(
    loop, loop_config: dict[str, Any], cfg, name: str, out: str, env: dict[str, str], dataset, callbacks=None
):
    """The ``TorchTrainer`` of a stage: scaling, failure and checkpoint settings from the stage config,
    storage under ``out/ray`` (``out``: a folder or an object-store URI) with the stable run ``name``
    (running the job again resumes it)."""
    import ray.train
    from ray.train.torch import TorchConfig, TorchTrainer

    from conla import logs

    storage_path, storage_filesystem = train_storage(str(out))

    return TorchTrainer(
        loop,
        train_loop_config=loop_config,
        torch_config=TorchConfig(backend="nccl" if cfg.scaling.use_gpu else "gloo"),
        scaling_config=ray.train.ScalingConfig(
            num_workers=cfg.scaling.num_workers,
            use_gpu=cfg.scaling.use_gpu,
            resources_per_worker={"CPU": cfg.scaling.cpus_per_worker},
        ),
        run_config=ray.train.RunConfig(
            name=name,
            storage_path=storage_path,
            storage_filesystem=storage_filesystem,
            failure_config=ray.train.FailureConfig(max_failures=cfg.checkpoint.max_failures),
            checkpoint_config=ray.train.CheckpointConfig(num_to_keep=cfg.checkpoint.keep),
            worker_runtime_env={"env_vars": env},
            callbacks=callbacks,
            logging_config=ray.train.LoggingConfig(log_level=logs.train_log_level()),
        ),
        datasets={"train": dataset},
    )
