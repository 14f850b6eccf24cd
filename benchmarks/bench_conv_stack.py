"""The latent action conv stack on the CPU: ``GridConv2d`` (an unfold and one matrix product) against
the library's convolution (oneDNN, and with oneDNN off), in CPU time of one thread.

    python benchmarks/bench_conv_stack.py [--rounds 4] [--preset paper] [--grids 8]

First the stack alone (``Downsample`` of the preset: 1024 channels, 8x8 -> 4x4 -> 2x2 at the paper
preset), forward and backward of ``--grids`` grids, median of ``--rounds``; then the whole ``conla``
step (fp32, batch 2, the reversed pair and both contrastive terms on, fused AdamW, clipping at 1.0),
the two convolutions alternating step by step on one model and batch after a warm-up round. Prints
the median CPU seconds of each and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def cpu_seconds(fn) -> float:
    start = time.process_time()
    fn()
    return time.process_time() - start


def main() -> None:
    from conla.models.blocks import GridConv2d
    from conla.models.lam import LatentActionModel, lam_config
    from conla.models.losses import LossWeights, stage1_losses

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=4, help="measured rounds after the warm-up one")
    parser.add_argument("--preset", default="paper", choices=("paper", "mid", "debug"))
    parser.add_argument(
        "--grids", type=int, default=8, help="grids through the stack alone (2 pairs x 2 frames x 2 orders)"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = LatentActionModel(lam_config(args.preset))
    stack, cfg = model.encoder.downsample, model.cfg
    ours, library = GridConv2d.forward, torch.nn.Conv2d.forward

    def use(forward) -> None:
        GridConv2d.forward = forward

    x = torch.randn(args.grids, cfg.action_dim, cfg.grid, cfg.grid, requires_grad=True)
    alone: dict[str, list[float]] = {"GridConv2d": [], "oneDNN": [], "oneDNN off": []}
    for r in range(args.rounds + 1):
        for name in alone:
            use(ours if name == "GridConv2d" else library)
            with torch.backends.mkldnn.flags(enabled=name != "oneDNN off"):
                s = cpu_seconds(lambda: stack(x).square().sum().backward())
            if r:
                alone[name].append(s)
    use(ours)
    print(
        f"{args.preset} preset conv stack alone, {args.grids} grids forward and backward, median of {args.rounds}:"
    )
    for name, v in alone.items():
        print(f"  {name:12s} {statistics.median(v):7.3f} s")

    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=True)
    size = cfg.image_size
    o_t, o_tk = torch.rand(2, 3, size, size), torch.rand(2, 3, size, size)
    labels, weights = torch.zeros(2, dtype=torch.long), LossWeights(warmup_steps=0)

    def step(r: int) -> None:
        out = model(o_t, o_tk, reverse=True)
        loss = stage1_losses(out, labels, r + 1, weights)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0, foreach=True)
        opt.step()

    steps: dict[str, list[float]] = {"GridConv2d": [], "Conv2d (oneDNN)": []}
    for r in range(args.rounds + 1):
        for name in steps if r % 2 == 0 else reversed(list(steps)):
            use(ours if name == "GridConv2d" else library)
            s = cpu_seconds(lambda r=r: step(r))
            if r:
                steps[name].append(s)
    use(ours)
    grid, conv = (statistics.median(v) for v in steps.values())
    print(f"the whole conla step, batch 2, median of {args.rounds}:")
    print(f"  GridConv2d       {grid:7.2f} s")
    print(f"  Conv2d (oneDNN)  {conv:7.2f} s   GridConv2d takes {grid / conv:.2f}x the time")


if __name__ == "__main__":
    main()
