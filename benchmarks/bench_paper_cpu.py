"""The conla step at the paper preset, now against before, in CPU time of one thread: a comparison that
holds on a machine shared with other work, where wall time also counts the waits for a core.

    python benchmarks/bench_paper_cpu.py [--rounds 3] [--batch 2] [--laq]

Three steps alternate on one model and batch (fp32, 256 px, the reversed pair and both contrastive
terms on), in an order that flips every round, after a warm-up round: the reversed pair reusing the
spatial tokens with torch's fused AdamW (conla's CPU step now), reusing them with the for-loop AdamW
(the reuse alone), and encoding it from scratch with the for-loop AdamW (the step of before, issue
18's 0.325 samples/s, 0.92x LAPA's LAQ). Prints the median CPU seconds a step of each and the
throughput ratios to the step of before.

``--laq`` adds a model of LAQ's shapes and layers (``benchmarks/laq_shape.py``, 463 GFLOP a step at
batch 2 as issue 18 counts LAQ's own) to the alternation, trained as LAPA's trainer does (MSE, Adam
with betas 0.9/0.99 in torch's default CPU implementation, gradients clipped at 0.5), and once more
with torch's fused Adam; every path then clips its gradients (ours at 1.0, with torch's foreach
kernels as the worker loop does), and the ratios are also given against LAQ's step.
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

from benchmarks.bench_stage1 import LAQ_SAMPLES_PER_S, SCRATCH_SAMPLES_PER_S, forward_from_scratch
from benchmarks.laq_shape import LAQShapedModel

LAQ_TRAINER = "LAQ's shape: Adam (for-loop), clip 0.5"


def main() -> None:
    from conla.models.lam import LatentActionModel, lam_config
    from conla.models.losses import LossWeights, stage1_losses

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=3, help="measured rounds after the warm-up one")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--laq", action="store_true", help="time a model of LAQ's shapes beside ours")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = LatentActionModel(lam_config("paper"))
    fused = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=True)
    loop = torch.optim.AdamW(model.parameters(), lr=1e-4)
    b = args.batch
    o_t, o_tk = torch.rand(b, 3, 256, 256), torch.rand(b, 3, 256, 256)
    labels = torch.arange(b) % max(1, b // 2)
    weights = LossWeights(warmup_steps=0)
    clip = (
        (lambda: torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0, foreach=True)) if args.laq else None
    )

    def ours(reuse: bool, opt: torch.optim.Optimizer):
        def step(r: int) -> None:
            out = model(o_t, o_tk, reverse=True) if reuse else forward_from_scratch(model, o_t, o_tk)
            loss = stage1_losses(out, labels, r + 1, weights)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if clip:
                clip()
            opt.step()

        return step

    paths = {
        "now: reuse, fused AdamW": ours(True, fused),
        "reuse, for-loop AdamW": ours(True, loop),
        "before: from scratch, for-loop AdamW": ours(False, loop),
    }
    if args.laq:
        laq = LAQShapedModel()

        def laq_step(opt: torch.optim.Optimizer):
            def step(r: int) -> None:
                loss = laq(o_t, o_tk)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(laq.parameters(), 0.5)
                opt.step()

            return step

        paths[LAQ_TRAINER] = laq_step(torch.optim.Adam(laq.parameters(), lr=1e-4, betas=(0.9, 0.99)))
        paths["LAQ's shape: fused Adam, clip 0.5"] = laq_step(
            torch.optim.Adam(laq.parameters(), lr=1e-4, betas=(0.9, 0.99), fused=True)
        )
    seconds: dict[str, list[float]] = {k: [] for k in paths}
    for r in range(args.rounds + 1):
        for name in list(paths)[:: 1 if r % 2 == 0 else -1]:
            c0 = time.process_time()
            paths[name](r)
            if r:
                seconds[name].append(time.process_time() - c0)
    before = statistics.median(seconds["before: from scratch, for-loop AdamW"])
    laq_s = statistics.median(seconds[LAQ_TRAINER]) if args.laq else None
    print(f"paper preset, fp32, batch {b}, CPU seconds a step of one thread, median of {args.rounds}:")
    for name, values in seconds.items():
        s = statistics.median(values)
        line = f"  {name:<38} {s:6.2f} s  {before / s:5.2f}x before  "
        if laq_s is None:
            line += f"(at issue 18's {SCRATCH_SAMPLES_PER_S} samples/s for before: {SCRATCH_SAMPLES_PER_S * before / s / LAQ_SAMPLES_PER_S:.2f}x LAQ)"
        else:
            line += f"{laq_s / s:5.2f}x LAQ's shape as LAPA trains it  ({b / s:.3f} samples/s of CPU time)"
        print(line)


if __name__ == "__main__":
    main()
