"""The one place a DeepSpeed config is made: from the typed stage config, never edited by hand."""

from __future__ import annotations

from typing import Any


def resolve_precision(precision: str, use_gpu: bool) -> str:
    if precision == "auto":
        return "bf16" if use_gpu else "fp32"
    if precision == "bf16" and not use_gpu:
        raise ValueError(
            "deepspeed.precision: bf16 needs a GPU here (scaling.use_gpu=true); use fp32 or auto on CPU"
        )
    return precision


def build_deepspeed_config(
    *,
    batch_size: int,
    micro_batch_size: int,
    world_size: int,
    lr: float,
    weight_decay: float,
    betas: list[float],
    grad_clip: float,
    zero_stage: int,
    offload_optimizer: bool,
    precision: str,
    use_gpu: bool,
    lr_warmup_steps: int = 0,
    lr_schedule: str = "constant",
    total_steps: int | None = None,
) -> dict[str, Any]:
    """A DeepSpeed config dict. On CPU: torch's fused AdamW (DeepSpeed's fused CPU Adam needs a
    compiled op) and fp32; on GPU: bf16 and DeepSpeed's fused AdamW."""
    accumulation = batch_size // (micro_batch_size * world_size)
    if accumulation < 1 or accumulation * micro_batch_size * world_size != batch_size:
        raise ValueError(
            f"batch {batch_size} is not micro {micro_batch_size} x accumulation x world {world_size}"
        )
    precision = resolve_precision(precision, use_gpu)
    if world_size == 1 and not offload_optimizer and precision == "fp32":
        # ZeRO partitions optimizer state and gradients across data-parallel ranks: with one rank there
        # is nothing to partition, and its flat buffers cost ~28% of a CPU step (measured, debug LAM).
        # (bf16 keeps ZeRO: its optimizer holds the fp32 master weights the export is made from.)
        zero_stage = 0
    zero: dict[str, Any] = {"stage": zero_stage}
    if zero_stage >= 2:
        zero.update({"overlap_comm": use_gpu, "contiguous_gradients": True, "reduce_bucket_size": 5e7})
    if offload_optimizer:
        zero["offload_optimizer"] = {"device": "cpu", "pin_memory": use_gpu}
    config: dict[str, Any] = {
        "train_batch_size": batch_size,
        "train_micro_batch_size_per_gpu": micro_batch_size,
        "gradient_accumulation_steps": accumulation,
        "gradient_clipping": grad_clip,
        "zero_optimization": zero,
        "optimizer": {
            "type": "AdamW",
            "params": {
                "lr": lr,
                "betas": list(betas),
                "eps": 1e-8,
                "weight_decay": weight_decay,
                "torch_adam": not use_gpu or offload_optimizer,
                # torch's fused CPU kernel: one pass over each tensor instead of the for-loop
                # implementation's six (at the paper preset 0.5 s a step instead of 2.4 s on one core).
                **({"fused": True} if not use_gpu else {}),
            },
        },
        "steps_per_print": 10**9,  # progress goes to MLflow and our own log lines
        "wall_clock_breakdown": False,
    }
    if precision == "bf16":
        config["bf16"] = {"enabled": True}
    if lr_schedule == "cosine":
        if total_steps is None:
            raise ValueError("lr_schedule cosine needs total_steps")
        config["scheduler"] = {
            "type": "WarmupCosineLR",
            "params": {
                "total_num_steps": total_steps,
                # WarmupCosineLR needs a warm-up of at least one step: without one, it starts at lr.
                "warmup_min_ratio": 0.0 if lr_warmup_steps > 0 else 1.0,
                "warmup_num_steps": max(1, lr_warmup_steps),
                "warmup_type": "linear",
                "cos_min_ratio": 0.0,
            },
        }
    elif lr_warmup_steps > 0:
        config["scheduler"] = {
            "type": "WarmupLR",
            "params": {
                "warmup_min_lr": 0.0,
                "warmup_max_lr": lr,
                "warmup_num_steps": lr_warmup_steps,
                "warmup_type": "linear",
            },
        }
    return config


def stage_deepspeed_config(cfg, world_size: int | None = None) -> dict[str, Any]:
    """``build_deepspeed_config`` from a stage config with ``optim``, ``deepspeed`` and ``scaling``."""
    world = world_size or cfg.scaling.num_workers
    return build_deepspeed_config(
        batch_size=cfg.optim.batch_size,
        micro_batch_size=cfg.micro_batch(),
        world_size=world,
        lr=cfg.optim.lr,
        weight_decay=cfg.optim.weight_decay,
        betas=cfg.optim.betas,
        grad_clip=cfg.optim.grad_clip,
        zero_stage=cfg.deepspeed.zero_stage,
        offload_optimizer=cfg.deepspeed.offload_optimizer,
        precision=cfg.deepspeed.precision,
        use_gpu=cfg.scaling.use_gpu,
        lr_warmup_steps=cfg.optim.lr_warmup_steps,
        lr_schedule=cfg.optim.lr_schedule,
        total_steps=cfg.optim.steps,
    )
