"""DeepSpeed's gradient all-reduce at one rank without ZeRO: what it costs a step of the real worker loop.

    python benchmarks/bench_allreduce.py [--preset paper] [--batch 2] [--rounds 3] [--threads 2]

``conla stage1``'s worker loop at world size 1 (``benchmarks/gpu_stage1.py``'s ``stage1_loop``: fp32 on
CPU, every loss term on), one step with the engine's all-reduce on and one with it off, alternating
for ``--rounds`` rounds after a warm-up step; the median wall and CPU seconds a step of each. The loop
turns it off by itself at one rank (``conla.train.loop.skip_identity_allreduce``); this puts it back
for the timed "on" steps.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.gpu_stage1 import stage1_loop


def main(argv: list[str] | None = None) -> dict:
    import torch

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="paper", choices=("debug", "mid", "paper"))
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    loop = stage1_loop(args.preset, args.batch, "cpu", True)
    torch.set_num_threads(args.threads)
    loop.run(1)  # warm-up
    times: dict[bool, list[tuple[float, float]]] = {True: [], False: []}
    for _ in range(args.rounds):
        for on in (True, False):
            loop.engine.enable_backward_allreduce = on
            wall, cpu = time.perf_counter(), time.process_time()
            loop.run(loop.step + 1)
            times[on].append((time.perf_counter() - wall, time.process_time() - cpu))
    result = {}
    for on, runs in times.items():
        wall = statistics.median(w for w, _ in runs)
        cpu = statistics.median(c for _, c in runs)
        result["on" if on else "off"] = {"wall_s": wall, "cpu_s": cpu}
        print(
            f"all-reduce {'on ' if on else 'off'}: {wall:.2f} s wall, {cpu:.2f} s CPU a step ({args.preset}, batch {args.batch})"
        )
    return result


if __name__ == "__main__":
    main()
