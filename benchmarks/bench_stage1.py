"""Benchmark of stage-1 training: the Ray Train + DeepSpeed path (1 worker) against a plain PyTorch loop
of the same model, batch, optimizer and data, in the same process run, as a throughput ratio.

    python benchmarks/bench_stage1.py [--presets debug mid] [--steps 60] [--batch 16] [--quick]

The Ray figure is the median of rank 0's logged ``samples_per_s`` (one value per ``--log-every`` steps,
the first interval dropped as warm-up); the plain figure is the median over the same intervals of a
loop that does forward, the losses, backward, gradient clipping and AdamW. Both use ``--threads``
torch threads (default 1: on this 2-core VM two OpenMP threads per process were slower than one).
Goal: Ray Train + DeepSpeed overhead of at most 10% (ratio >= 0.90).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from conla.config import build
from conla.data.config import PrepareConfig
from conla.train.config import Stage1Config

SIZES = {"debug": 64, "mid": 128, "paper": 256}


def prepared(sample: Path, out: Path, size: int) -> Path:
    from conla.data.prepare import prepare
    from conla.data.sample import dataset_section

    cfg = build(
        PrepareConfig,
        {
            "dataset": dataset_section(sample, "ssv2"),
            "pairs": {"size": size, "per_clip": 4},
            "output": {"dir": str(out)},
            "tracking": {"enabled": False},
        },
    )
    prepare(cfg)
    return out


def stage1_config(
    data: Path, out: Path, preset: str, steps: int, batch: int, log_every: int, uri: str, threads: int
) -> Stage1Config:
    return build(
        Stage1Config,
        {
            "model": {"preset": preset},
            "loss": {"warmup_steps": 0},  # contrastive terms on from the start: the full step is timed
            "optim": {"steps": steps, "batch_size": batch, "lr": 1e-4},
            "data": {"dir": str(data), "sampler": "random"},
            "deepspeed": {"zero_stage": 2},
            "scaling": {
                "num_workers": 1,
                "cpus_per_worker": threads,
            },  # Ray sets the worker's OMP threads from this
            "checkpoint": {"every": steps},
            "log": {"every": log_every, "images_every": 0},
            "output": {"dir": str(out)},
            "tracking": {"uri": uri, "experiment": "bench-stage1"},
        },
    )


def ray_samples_per_s(cfg: Stage1Config) -> list[float]:
    from mlflow.tracking import MlflowClient

    from conla.train.stage1 import run_stage1

    result = run_stage1(cfg)
    history = MlflowClient(cfg.tracking.uri).get_metric_history(result.run.split()[2], "samples_per_s")
    return [m.value for m in sorted(history, key=lambda m: m.step)][1:]


def plain_samples_per_s(cfg: Stage1Config, threads: int) -> list[float]:
    """The same step without Ray or DeepSpeed: forward, losses, backward, clip, AdamW."""
    import pyarrow.parquet as pq

    from conla.models.lam import LatentActionModel
    from conla.models.losses import LossWeights, stage1_losses
    from conla.train.data import decode_batch, to_tensors

    torch.set_num_threads(threads)
    torch.manual_seed(cfg.data.seed)
    table = pq.read_table(
        Path(cfg.data.dir) / "pairs",
        columns=["frame_t", "frame_tk", "height", "width", "encoding", "class_id"],
    )
    data = decode_batch({c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names})
    model = LatentActionModel(cfg.model.build())
    opt = torch.optim.AdamW(
        model.parameters(), lr=cfg.optim.lr, betas=tuple(cfg.optim.betas), weight_decay=cfg.optim.weight_decay
    )
    weights = LossWeights(
        action=cfg.loss.action,
        visual=cfg.loss.visual,
        temperature=cfg.loss.temperature,
        warmup_steps=cfg.loss.warmup_steps,
    )
    rng = np.random.default_rng(0)
    n, batch = len(data["class_id"]), cfg.optim.batch_size
    rates, t0 = [], time.perf_counter()
    for step in range(1, cfg.optim.steps + 1):
        idx = rng.choice(n, size=batch, replace=n < batch)
        o_t, o_tk, labels = to_tensors({k: v[idx] for k, v in data.items()}, "cpu")
        out = model(o_t, o_tk, reverse=True)
        losses = stage1_losses(out, labels, step, weights)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
        opt.step()
        if step % cfg.log.every == 0:
            now = time.perf_counter()
            rates.append(batch * cfg.log.every / (now - t0))
            t0 = now
    return rates[1:]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--presets", nargs="+", default=["debug", "mid"], choices=sorted(SIZES))
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--log-every", type=int, default=10)
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads of both paths (the Ray worker's CPUs)"
    )
    parser.add_argument("--quick", action="store_true", help="debug preset, few steps (CI: checks it runs)")
    args = parser.parse_args()
    if args.quick:
        args.presets, args.steps, args.log_every = ["debug"], 20, 5

    import ray

    from conla.data.sample import generate_sample

    ray.init(num_cpus=4, include_dashboard=False, logging_level="ERROR")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        generate_sample(tmp / "sample", clips=12, seed=0, bridge=False)
        uri = f"sqlite:///{tmp / 'mlflow.db'}"
        for preset in args.presets:
            data = prepared(tmp / "sample", tmp / f"prepared-{preset}", SIZES[preset])
            cfg = stage1_config(
                data,
                tmp / f"stage1-{preset}",
                preset,
                args.steps,
                args.batch,
                args.log_every,
                uri,
                args.threads,
            )
            plain_rates = plain_samples_per_s(cfg, args.threads)
            ray_rates = ray_samples_per_s(cfg)
            rows.append((preset, ray_rates, plain_rates))
    ray.shutdown()

    def fmt(r):
        return f"{statistics.median(r):.1f} ({min(r):.1f}-{max(r):.1f})"

    print(
        f"\nstage-1 benchmark: batch {args.batch}, {args.steps} steps, samples/s median over {args.log_every}-step intervals (spread)"
    )
    print(
        "| preset | Ray Train + DeepSpeed, 1 worker (zero_stage=2 asked; ZeRO is off at 1 fp32 worker) | plain PyTorch loop | ratio | goal |"
    )
    print("|---|---|---|---|---|")
    for preset, ray_rates, plain_rates in rows:
        ratio = statistics.median(ray_rates) / statistics.median(plain_rates)
        print(f"| {preset} | {fmt(ray_rates)} | {fmt(plain_rates)} | {ratio:.2f}x | >= 0.90x |")


if __name__ == "__main__":
    main()
