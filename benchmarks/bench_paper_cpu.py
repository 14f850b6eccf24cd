"""The conla step at the paper preset, now against before, in CPU time of one thread: a comparison that
holds on a machine shared with other work, where wall time also counts the waits for a core.

    python benchmarks/bench_paper_cpu.py [--rounds 3] [--batch 2]

Three steps alternate on one model and batch (fp32, 256 px, the reversed pair and both contrastive
terms on), in an order that flips every round, after a warm-up round: the reversed pair reusing the
spatial tokens with torch's fused AdamW (conla's CPU step now), reusing them with the for-loop AdamW
(the reuse alone), and encoding it from scratch with the for-loop AdamW (the step of before, issue
18's 0.325 samples/s, 0.92x LAPA's LAQ). Prints the median CPU seconds a step of each and the
throughput ratios to the step of before.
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


def main() -> None:
    from conla.models.lam import LatentActionModel, lam_config
    from conla.models.losses import LossWeights, stage1_losses

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=3, help="measured rounds after the warm-up one")
    parser.add_argument("--batch", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = LatentActionModel(lam_config("paper"))
    fused = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=True)
    loop = torch.optim.AdamW(model.parameters(), lr=1e-4)
    paths = {
        "now: reuse, fused AdamW": (True, fused),
        "reuse, for-loop AdamW": (True, loop),
        "before: from scratch, for-loop AdamW": (False, loop),
    }
    b = args.batch
    o_t, o_tk = torch.rand(b, 3, 256, 256), torch.rand(b, 3, 256, 256)
    labels = torch.arange(b) % max(1, b // 2)
    seconds: dict[str, list[float]] = {k: [] for k in paths}
    for r in range(args.rounds + 1):
        for name in list(paths)[:: 1 if r % 2 == 0 else -1]:
            reuse, opt = paths[name]
            c0 = time.process_time()
            out = model(o_t, o_tk, reverse=True) if reuse else forward_from_scratch(model, o_t, o_tk)
            loss = stage1_losses(out, labels, r + 1, LossWeights(warmup_steps=0))["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if r:
                seconds[name].append(time.process_time() - c0)
    before = statistics.median(seconds["before: from scratch, for-loop AdamW"])
    print(f"paper preset, fp32, batch {b}, CPU seconds a step of one thread, median of {args.rounds}:")
    for name, values in seconds.items():
        s = statistics.median(values)
        print(
            f"  {name:<38} {s:6.2f} s  {before / s:5.2f}x before  "
            f"(at issue 18's {SCRATCH_SAMPLES_PER_S} samples/s for before: {SCRATCH_SAMPLES_PER_S * before / s / LAQ_SAMPLES_PER_S:.2f}x LAQ)"
        )


if __name__ == "__main__":
    main()
