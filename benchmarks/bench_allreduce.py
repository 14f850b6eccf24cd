"""DeepSpeed's per-step work that the worker loop turns off or replaces: what each costs a step.

    python benchmarks/bench_allreduce.py [--preset paper] [--batch 2] [--rounds 3] [--threads 2] [--steps 1]
    python benchmarks/bench_allreduce.py --clipping --preset debug --batch 16 --threads 1 --rounds 8 --steps 15

``conla stage1``'s worker loop at world size 1 (``benchmarks/gpu_stage1.py``'s ``stage1_loop``: fp32 on
CPU, every loss term on), ``--steps`` steps with DeepSpeed's way and as many with the loop's,
alternating for ``--rounds`` rounds after a warm-up step; the median wall and CPU seconds a step of
each. Default: the gradient all-reduce at one rank without ZeRO, which the loop turns off
(``conla.train.loop.skip_identity_allreduce``) and this puts back for the "deepspeed" steps.
``--clipping``: DeepSpeed's per-tensor fp32 gradient clipping against torch's foreach clipping that
the loop puts in its place (``conla.train.loop.foreach_clipping``).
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
    import types

    import torch

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="paper", choices=("debug", "mid", "paper"))
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=1, help="steps of each way a round")
    parser.add_argument("--clipping", action="store_true", help="time the gradient clipping instead")
    args = parser.parse_args(argv)
    loop = stage1_loop(args.preset, args.batch, "cpu", True)
    torch.set_num_threads(args.threads)
    engine = loop.engine
    loop.run(1)  # warm-up
    if args.clipping:
        what = "clipping"
        ours = engine.clip_fp32_gradients
        theirs = types.MethodType(type(engine).clip_fp32_gradients, engine)

        def use(deepspeed: bool) -> None:
            engine.clip_fp32_gradients = theirs if deepspeed else ours
    else:
        what = "all-reduce"

        def use(deepspeed: bool) -> None:
            engine.enable_backward_allreduce = deepspeed

    times: dict[bool, list[tuple[float, float]]] = {True: [], False: []}
    for _ in range(args.rounds):
        for deepspeed in (True, False):
            use(deepspeed)
            wall, cpu = time.perf_counter(), time.process_time()
            loop.run(loop.step + args.steps)
            times[deepspeed].append(
                ((time.perf_counter() - wall) / args.steps, (time.process_time() - cpu) / args.steps)
            )
    result = {}
    for deepspeed, runs in times.items():
        wall = statistics.median(w for w, _ in runs)
        cpu = statistics.median(c for _, c in runs)
        name = "deepspeed" if deepspeed else "loop"
        result[name] = {"wall_s": wall, "cpu_s": cpu}
        print(
            f"{what}, {name:9}: {wall * 1000:.1f} ms wall, {cpu * 1000:.1f} ms CPU a step "
            f"({args.preset}, batch {args.batch})"
        )
    return result


if __name__ == "__main__":
    main()
