"""Benchmark of the global-batch contrastive losses: what gathering the embeddings and labels across
data-parallel ranks costs per stage-1 step, on 2 real gloo ranks, with the gather on vs off.

    python benchmarks/bench_gather.py [--presets debug mid] [--repeats 3] [--batch 16] [--quick] [--out FILE.json]

Both ranks run the step the Ray Train workers run, without Ray and DeepSpeed around it (their cost is
the same with and without the gather, see bench_stage1.py): forward of the pair and the reversed pair,
``stage1_losses`` with the contrastive terms on, backward, the data-parallel average of the gradients
(one all-reduce of the flattened gradients, as DDP/DeepSpeed do it in buckets), gradient clipping and
AdamW. "On" gathers ``Z_a``, ``Z_v``, the reversed pair's ``Z_v`` (one collective) and the labels, and
computes both losses over the 2 x batch pairs; "off" is the per-rank loss of before. The two alternate
step by step in the same processes, so a slow spell of a shared machine hits both; a round's figure is
the median step of each mode over its steps, as samples/s of both ranks, and each figure is the median
over ``--repeats`` rounds (spread min-max). The note gives the collectives alone (the gather forward,
a reduce-scatter backward, the labels' gather), timed in the same run, and the step's share of them.
Frames are synthetic: the gather's cost depends on the sizes only.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import tempfile
import time
from datetime import timedelta
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import Figure, markdown_table, row

GROUP = "stage-1 training"
WORLD = 2
SIZES = {"debug": 64, "mid": 128, "paper": 256}
# Steps of each mode per round, and warm-up steps of each before the first round.
STEPS = {"debug": 40, "mid": 6, "paper": 3}
QUICK_STEPS = 4
WARMUP = 2
CLASSES = 4  # labels drawn from 4 classes: every batch has positives


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, port: int, preset: str, batch: int, steps: int, rounds: int, threads: int, out: str):
    import torch
    import torch.distributed as dist

    from conla.models import LatentActionModel, LossWeights, lam_config, stage1_losses
    from conla.train.distributed import all_gather, gather_fn

    torch.set_num_threads(threads)
    dist.init_process_group(
        "gloo",
        init_method=f"tcp://127.0.0.1:{port}",
        rank=rank,
        world_size=WORLD,
        timeout=timedelta(minutes=5),
    )
    try:
        torch.manual_seed(0)
        model = LatentActionModel(lam_config(preset))
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        params = [p for p in model.parameters() if p.requires_grad]
        weights = LossWeights(warmup_steps=0)
        size = SIZES[preset]
        gen = torch.Generator().manual_seed(rank)
        o_t = torch.rand(batch, 3, size, size, generator=gen)
        o_tk = (o_t + 0.1 * torch.rand(batch, 3, size, size, generator=gen)).clamp(0, 1)
        labels = torch.randint(0, CLASSES, (batch,), generator=gen)
        gather = gather_fn(WORLD)

        def step(gathered: bool) -> None:
            out = model(o_t, o_tk, reverse=True)
            losses = stage1_losses(out, labels, 1, weights, gather if gathered else None)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            flat = torch.cat([p.grad.flatten() for p in params])
            dist.all_reduce(flat)
            flat /= WORLD
            offset = 0
            for p in params:
                p.grad.copy_(flat[offset : offset + p.numel()].view_as(p))
                offset += p.numel()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()

        def timed_step(gathered: bool) -> float:
            dist.barrier()
            t0 = time.perf_counter()
            step(gathered)  # ends in the gradient all-reduce: both ranks finish together
            return time.perf_counter() - t0

        def rounds_of_steps() -> tuple[float, float]:
            """Median step time of each mode over ``steps`` steps of each, alternating step by step so
            that the load of a shared machine hits both alike."""
            times: dict[bool, list[float]] = {True: [], False: []}
            for _ in range(steps):
                for gathered in (False, True):
                    times[gathered].append(timed_step(gathered))
            return statistics.median(times[True]), statistics.median(times[False])

        # The collectives alone, on an embedding of the step's shape: gather forward, reduce-scatter back.
        with torch.no_grad():
            z = model(o_t, o_tk, reverse=True)
        emb = torch.cat([z.z_a.flatten(1), z.z_v.flatten(1), z.z_v_pos.flatten(1)], 1)

        def collectives() -> float:
            x = emb.clone().requires_grad_(True)
            dist.barrier()
            t0 = time.perf_counter()
            for _ in range(steps):
                all_gather(x).sum().backward()
                all_gather(labels)
            dist.barrier()
            return (time.perf_counter() - t0) / steps

        for _ in range(WARMUP):
            step(False)
            step(True)
        on, off, comm = [], [], []
        for _ in range(rounds):
            t_on, t_off = rounds_of_steps()
            on.append(WORLD * batch / t_on)
            off.append(WORLD * batch / t_off)
            comm.append(collectives())
        if rank == 0:
            Path(out).write_text(json.dumps({"on": on, "off": off, "collective_s": comm}))
    finally:
        dist.destroy_process_group()


def measure(preset: str, work: Path, rounds: int, batch: int, threads: int, steps: int) -> dict:
    import torch.multiprocessing as mp

    from conla.models import LatentActionModel, lam_config

    work.mkdir(parents=True, exist_ok=True)
    out = work / f"gather-{preset}.json"
    mp.start_processes(
        _worker,
        args=(_free_port(), preset, batch, steps, rounds, threads, str(out)),
        nprocs=WORLD,
        start_method="spawn",
    )
    result = json.loads(out.read_text())
    cfg = lam_config(preset)
    result["params"] = sum(p.numel() for p in LatentActionModel(cfg).parameters())
    result["preset"] = preset
    return result


def rows_of(result: dict, batch: int, threads: int, steps: int) -> list[dict]:
    preset = result["preset"]
    model = f"{preset} ({SIZES[preset]} px, {result['params'] / 1e6:.1f} M params)"
    on, off = result["on"], result["off"]
    step_ms = 1000 * WORLD * batch / statistics.median(on)
    comm_ms = 1000 * statistics.median(result["collective_s"])
    note = (
        f"step {step_ms:.0f} ms with the gather; the collectives alone {comm_ms:.2f} ms, "
        f"{100 * comm_ms / step_ms:.1f}% of it"
    )
    return [
        row(
            f"stage1_gather_{preset}",
            GROUP,
            f"Global-batch contrastive losses, gather on vs off, 2 gloo ranks: {model}",
            f"batch {batch} per rank (losses over {WORLD * batch} vs {batch}), {steps} steps of each a round, "
            f"{threads} thread(s) a rank, synthetic frames",
            Figure.of(on),
            "samples/s",
            Figure.of(off),
            Figure.of([a / b for a, b in zip(on, off, strict=True)]),
            note=note,
        )
    ]


def run(
    quick: bool,
    repeats: int,
    work: Path,
    presets: list[str] | None = None,
    batch: int = 16,
    threads: int = 1,
) -> list[dict]:
    """The gather's cost as rows of the results table (see benchmarks/__main__.py)."""
    presets = presets or (["debug"] if quick else ["debug", "mid"])
    rows = []
    for preset in presets:
        steps = QUICK_STEPS if quick else STEPS[preset]
        result = measure(preset, work, repeats, batch, threads, steps)
        rows += rows_of(result, batch, threads, steps)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--presets", nargs="+", default=None, choices=sorted(SIZES))
    parser.add_argument("--repeats", type=int, default=None, help="rounds of on/off (default 3; --quick: 1)")
    parser.add_argument("--batch", type=int, default=16, help="micro-batch per rank")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per rank")
    parser.add_argument("--quick", action="store_true", help="debug preset, few steps (CI: checks it runs)")
    parser.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    args = parser.parse_args()
    repeats = args.repeats or (1 if args.quick else 3)
    with tempfile.TemporaryDirectory() as tmp:
        rows = run(args.quick, repeats, Path(tmp), args.presets, args.batch, args.threads)
    print(f"\nglobal-batch gather: samples/s, median of {repeats} round(s) (spread)")
    print(markdown_table(rows))
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
