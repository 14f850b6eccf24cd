"""Benchmark of stage-1 training: the Ray Train + DeepSpeed path against a plain PyTorch loop of the same
model, batch, optimizer and data, and 2 Ray Train workers against 1, in the same process run.

    python benchmarks/bench_stage1.py [--presets debug mid] [--repeats 3] [--batch 16] [--quick] [--out FILE.json]
    python benchmarks/bench_stage1.py --paper [--repeats 3]   # the conla step at the paper preset, batch 2

The Ray figure of a run is the median of rank 0's logged ``samples_per_s`` (one value per ``log every``
steps, the first interval dropped as warm-up); the plain figure is the median over the same intervals of
a loop that does forward, the losses, backward, gradient clipping and AdamW. Both use ``--threads`` torch
threads per process (default 1: on a 2-core VM two OpenMP threads per process were slower than one).
The 2-worker runs keep each worker's micro-batch (``--batch``), so the global batch doubles: the ratio
is data-parallel scaling, 2.0x at best. Each figure is the median over ``--repeats`` runs of each path
(spread: min-max), and so is the RSS high-water mark of the Train worker processes.
Goal: Ray Train + DeepSpeed overhead of at most 10% (ratio >= 0.90).

``--paper`` (``python -m benchmarks --only paper``): the full ``conla`` step at the paper preset, fp32,
batch 2, 256 px, 2 threads, through Ray Train + DeepSpeed and through the plain loop, each also as a
multiple of LAPA's LAQ figure from its public code on a machine like this (0.352 samples/s, issue 18).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import Figure, WorkerMemory, markdown_table, prepared_pairs, row, start_ray, steady
from conla.config import build
from conla.train.config import Stage1Config

GROUP = "stage-1 training"
TRAIN_ROLE = "RayTrainWorker"  # in the Ray process title of a Train worker
SIZES = {"debug": 64, "mid": 128, "paper": 256}
# Steps and metric interval per preset: enough intervals for a median, within minutes on 2 cores.
# (steps, log every). The debug step takes about 60 ms: 60 steps (4 s) measured mostly the start of
# the worker and the spells of a shared VM (0.66x-1.07x over five runs); 240 steps in intervals of 20.
STEPS = {"debug": (240, 20), "mid": (30, 5), "paper": (12, 3)}
QUICK_STEPS = (20, 5)


def stage1_config(
    data: Path,
    out: Path,
    preset: str,
    steps: int,
    batch: int,
    log_every: int,
    uri: str,
    threads: int,
    workers: int = 1,
    model: dict | None = None,
) -> Stage1Config:
    return build(
        Stage1Config,
        {
            "model": {"preset": preset, **(model or {})},
            "loss": {"warmup_steps": 0},  # contrastive terms on from the start: the full step is timed
            "optim": {"steps": steps, "batch_size": batch * workers, "micro_batch_size": batch, "lr": 1e-4},
            "data": {"dir": str(data), "sampler": "random"},
            "deepspeed": {"zero_stage": 2},
            # Ray sets each worker's OMP threads from its CPUs, and train_loop sets torch's threads to them.
            "scaling": {"num_workers": workers, "cpus_per_worker": threads},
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
    run_id = result.run.split()[2]
    history = MlflowClient(cfg.tracking.uri).get_metric_history(run_id, "samples_per_s")
    rates = [m.value for m in sorted(history, key=lambda m: m.step)]
    return steady(
        rates, f"Ray Train run {run_id} ({cfg.optim.steps} steps, samples_per_s every {cfg.log.every})"
    )


def plain_samples_per_s(cfg: Stage1Config, threads: int) -> list[float]:
    """The same step without Ray or DeepSpeed: forward, losses, backward, clip, AdamW."""
    import pyarrow.parquet as pq

    from conla.data.frames import decode_pairs, pair_tensors
    from conla.data.tables import STAGE1_COLUMNS
    from conla.models.lam import LatentActionModel
    from conla.models.losses import LossWeights, stage1_losses

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    torch.manual_seed(cfg.data.seed)
    table = pq.read_table(
        Path(cfg.data.dir) / "pairs",
        columns=STAGE1_COLUMNS,
    )
    data = decode_pairs({c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names})
    model = LatentActionModel(cfg.model)
    opt = torch.optim.AdamW(  # fused, as conla's DeepSpeed config has it on CPU
        model.parameters(),
        lr=cfg.optim.lr,
        betas=tuple(cfg.optim.betas),
        weight_decay=cfg.optim.weight_decay,
        fused=True,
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
        o_t, o_tk, labels = pair_tensors({k: v[idx] for k, v in data.items()}, "cpu")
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
    torch.set_num_threads(previous)
    return steady(rates, f"plain loop ({cfg.optim.steps} steps, timed every {cfg.log.every})")


def run_preset(
    preset: str, work: Path, repeats: int, batch: int, threads: int, steps: int, log_every: int
) -> dict:
    """``repeats`` rounds of (plain loop, Ray 1 worker, Ray 2 workers) on one preset."""
    data, source = prepared_pairs(work, SIZES[preset])
    uri = f"sqlite:///{work / 'mlflow.db'}"
    figures: dict[str, list[float]] = {"plain": [], "ray1": [], "ray2": [], "mem1": [], "mem2": []}
    for r in range(repeats):
        for workers in (1, 2):
            cfg = stage1_config(
                data,
                work / f"{preset}-{workers}w-{r}",
                preset,
                steps,
                batch,
                log_every,
                uri,
                threads,
                workers,
            )
            if workers == 1:
                figures["plain"].append(statistics.median(plain_samples_per_s(cfg, threads)))
            with WorkerMemory() as mem:
                figures[f"ray{workers}"].append(statistics.median(ray_samples_per_s(cfg)))
            if mem.peak_mib(TRAIN_ROLE):
                figures[f"mem{workers}"].append(mem.peak_mib(TRAIN_ROLE))
    from conla.models.lam import LatentActionModel, lam_config

    params = sum(p.numel() for p in LatentActionModel(lam_config(preset)).parameters())
    return {"preset": preset, "source": source, "params": params, **figures}


def rows_of(result: dict, batch: int, threads: int, steps: int, log_every: int) -> list[dict]:
    preset, size = result["preset"], SIZES[result["preset"]]
    model = f"{preset} ({size} px, {result['params'] / 1e6:.1f} M params)"
    run = f"batch {batch}, {steps} steps, median of {log_every}-step intervals, {threads} thread(s) a process; {result['source']}"
    rows = [
        row(
            f"stage1_{preset}",
            GROUP,
            f"Ray Train + DeepSpeed, 1 worker, vs plain PyTorch: {model}",
            run,
            Figure.of(result["ray1"]),
            "samples/s",
            Figure.of(result["plain"]),
            Figure.of([a / b for a, b in zip(result["ray1"], result["plain"], strict=True)]),
            goal=0.90,
            note="ZeRO off at 1 fp32 worker",
        ),
        row(
            f"stage1_{preset}_2v1",
            GROUP,
            f"Ray Train, 2 workers vs 1: {model}",
            f"batch {batch} per worker (global {2 * batch} vs {batch}), ZeRO-2 at 2 workers; {run}",
            Figure.of(result["ray2"]),
            "samples/s",
            Figure.of(result["ray1"]),
            Figure.of([a / b for a, b in zip(result["ray2"], result["ray1"], strict=True)]),
            note="2.0x is linear",
        ),
    ]
    for workers in (1, 2):
        if result[f"mem{workers}"]:
            rows.append(
                row(
                    f"memory_train_{preset}_{workers}w",
                    "peak memory per worker",
                    f"Ray Train worker, {workers} worker(s): {model}",
                    "RSS high-water mark, largest Train worker of a run",
                    Figure.of(result[f"mem{workers}"]),
                    "MiB",
                )
            )
    return rows


# ConLA's step against LAPA's (issue 18): LAPA's LAQ from its public code, fp32, batch 2, 256 px, on a
# 2-core machine like this one: 0.352 samples/s a step (463 GFLOP). A reference, not measured here.
LAQ_SAMPLES_PER_S = 0.352
SCRATCH_SAMPLES_PER_S = 0.325  # the same issue's figure of our conla step before the reuse (724 GFLOP)
PAPER_BATCH, PAPER_STEPS = 2, (8, 2)  # (steps, log every): 3 measured intervals after the warm-up one
# --quick: the paper preset's shapes (256 px, 32 px patches, 16 heads) with narrow, shallow layers.
PAPER_QUICK = {"width": 256, "spatial_layers": 2, "temporal_layers": 2, "decoder_layers": 1}


def forward_from_scratch(model, o_t: torch.Tensor, o_tk: torch.Tensor):
    """ConLA's forward as it was before the reversed pair reused the forward pair's spatial tokens:
    ``[O_{t+k}, O_t]`` goes through the whole encoder beside ``[O_t, O_{t+k}]`` (the same losses and
    gradients, tests/models/test_lam_reverse.py; 27% more FLOPs at the paper preset)."""
    from conla.models.lam import LAMOutput

    n, half = o_t.shape[0], model.cfg.width // 2
    emb = model.encoder.embed(torch.cat([o_t, o_tk]))
    emb_t, emb_tk = emb[:n], emb[n:]
    z = model.encoder.forward_embedded(torch.cat([emb_t, emb_tk]), torch.cat([emb_tk, emb_t]))
    z_a, z_v = model._heads(z[:n])
    quant = model.quantizer(z_a)
    pred = model._predict(o_t, emb_t.detach(), quant.quantized, o_tk)
    return LAMOutput(
        pred=pred,
        target=o_tk,
        z=z[:n],
        z_a=z_a,
        z_v=z_v,
        z_v_pos=model.visual_head(z[n:, :, half:]),
        indices=quant.indices,
        quant=quant,
        source=o_t,
    )


def reuse_against_scratch(cfg: Stage1Config, threads: int, steps: int) -> tuple[list[float], list[float]]:
    """Seconds a plain-loop step of the reversed pair reusing the spatial tokens and of encoding it from
    scratch, the two alternating step by step on one model and batch (a busy spell hits both)."""
    from conla.models.lam import LatentActionModel
    from conla.models.losses import LossWeights, stage1_losses

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = LatentActionModel(cfg.model)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.optim.lr, fused=True)
    size, b = cfg.model.image_size, cfg.optim.batch_size
    o_t, o_tk = torch.rand(b, 3, size, size), torch.rand(b, 3, size, size)
    labels = torch.arange(b) % max(1, b // 2)
    times: dict[bool, list[float]] = {True: [], False: []}
    for step in range(steps + 1):  # the first round is warm-up
        for reuse in (True, False):
            t0 = time.perf_counter()
            out = model(o_t, o_tk, reverse=True) if reuse else forward_from_scratch(model, o_t, o_tk)
            losses = stage1_losses(out, labels, step + 1, LossWeights(warmup_steps=0))
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            opt.step()
            if step:
                times[reuse].append(time.perf_counter() - t0)
    torch.set_num_threads(previous)
    return times[True], times[False]


def paper_rows(quick: bool, repeats: int, work: Path, threads: int = 2) -> list[dict]:
    """The full ``conla`` step at the paper preset (fp32, batch 2, 256 px, the reversed pair and both
    contrastive terms on): Ray Train + DeepSpeed against a plain PyTorch loop of the same model, and
    both against LAPA's LAQ reference figure. ``threads``: torch threads of both (the issue's LAQ
    figure used the machine's 2 cores)."""
    from benchmarks.flops import forward_flops, lam_step_flops
    from conla.models.lam import lam_config

    model = PAPER_QUICK if quick else {}
    steps, log_every = (4, 1) if quick else PAPER_STEPS
    data, source = prepared_pairs(work, SIZES["paper"])
    uri = f"sqlite:///{work / 'mlflow.db'}"
    plain, ray1, reuse, scratch = [], [], [], []
    for r in range(repeats):
        cfg = stage1_config(
            data, work / f"paper-{r}", "paper", steps, PAPER_BATCH, log_every, uri, threads, model=model
        )
        plain.append(statistics.median(plain_samples_per_s(cfg, threads)))
        ray1.append(statistics.median(ray_samples_per_s(cfg)))
        with_reuse, from_scratch = reuse_against_scratch(cfg, threads, steps // 2)
        reuse.append(PAPER_BATCH / statistics.median(with_reuse))
        scratch.append(PAPER_BATCH / statistics.median(from_scratch))
    shape = lam_config("paper", **model)
    gflop = lam_step_flops(shape, PAPER_BATCH) / 1e9
    scratch_gflop = 3 * forward_flops(shape, PAPER_BATCH, reuse_spatial=False) / 1e9
    what = "paper preset" + (" shapes, narrow layers (quick)" if quick else "")
    p, r_ = statistics.median(plain), statistics.median(ray1)
    return [
        row(
            "stage1_paper_conla",
            GROUP,
            f"conla step, Ray Train + DeepSpeed vs plain PyTorch: {what}, fp32, batch {PAPER_BATCH}, 256 px",
            f"{steps} steps, median of {log_every}-step intervals, {threads} threads; {gflop:.0f} GFLOP a step; {source}",
            Figure.of(ray1),
            "samples/s",
            Figure.of(plain),
            Figure.of([a / b for a, b in zip(ray1, plain, strict=True)]),
            note=(
                "quick: narrow layers, not comparable with LAQ"
                if quick
                else f"vs LAPA's LAQ {LAQ_SAMPLES_PER_S} samples/s (463 GFLOP, its public code, same machine kind): "
                f"plain {p / LAQ_SAMPLES_PER_S:.2f}x, Ray {r_ / LAQ_SAMPLES_PER_S:.2f}x"
            ),
        ),
        row(
            "stage1_paper_reuse",
            GROUP,
            f"conla step, reversed pair reusing the spatial tokens vs encoding it from scratch: {what}",
            f"plain loop, fp32, batch {PAPER_BATCH}, the two alternating step by step, {steps // 2} steps each "
            f"after a warm-up, {threads} threads; {gflop:.0f} vs {scratch_gflop:.0f} GFLOP a step",
            Figure.of(reuse),
            "samples/s",
            Figure.of(scratch),
            Figure.of([a / b for a, b in zip(reuse, scratch, strict=True)]),
            note="quick: narrow layers"
            if quick
            else (
                f"issue 18 measured the from-scratch step at {SCRATCH_SAMPLES_PER_S} samples/s on a quiet machine "
                f"({SCRATCH_SAMPLES_PER_S / LAQ_SAMPLES_PER_S:.2f}x LAQ); times this ratio: "
                f"{SCRATCH_SAMPLES_PER_S * statistics.median(reuse) / statistics.median(scratch) / LAQ_SAMPLES_PER_S:.2f}x LAQ"
            ),
        ),
    ]


def run(
    quick: bool,
    repeats: int,
    work: Path,
    presets: list[str] | None = None,
    batch: int = 16,
    threads: int = 1,
) -> list[dict]:
    """Every stage-1 measurement as rows of the results table (see benchmarks/__main__.py)."""
    import ray

    presets = presets or (["debug"] if quick else ["debug", "mid"])
    start_ray(4)  # logical CPUs: room for the Train workers and the Ray Data tasks that feed them
    rows = []
    for preset in presets:
        steps, log_every = QUICK_STEPS if quick else STEPS[preset]
        result = run_preset(preset, work, repeats, batch, threads, steps, log_every)
        rows += rows_of(result, batch, threads, steps, log_every)
    ray.shutdown()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--presets", nargs="+", default=None, choices=sorted(SIZES))
    parser.add_argument("--repeats", type=int, default=None, help="runs of each path (default 3; --quick: 1)")
    parser.add_argument("--batch", type=int, default=16, help="micro-batch per worker")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads of both paths (the Ray worker's CPUs)"
    )
    parser.add_argument("--quick", action="store_true", help="debug preset, few steps (CI: checks it runs)")
    parser.add_argument(
        "--paper",
        action="store_true",
        help="only the conla step at the paper preset, fp32, batch 2, against LAPA's LAQ reference",
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    args = parser.parse_args()
    repeats = args.repeats or (1 if args.quick else 3)
    with tempfile.TemporaryDirectory() as tmp:
        if args.paper:
            import ray

            start_ray(4)
            rows = paper_rows(args.quick, repeats, Path(tmp), max(2, args.threads))
            ray.shutdown()
        else:
            rows = run(args.quick, repeats, Path(tmp), args.presets, args.batch, args.threads)
    print(f"\nstage-1 benchmark: samples/s, median of {repeats} run(s) of each path (spread)")
    print(markdown_table(rows))
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
