"""Benchmark of the policy's two decodings: latency per prediction of ``ConLAPolicy.predict_tokens``
(what ``predict_action`` and the Serve endpoint call) with ``decoding=autoregressive`` (LAPA's: one pass
over the prompt, then one position a step over the KV cache, K - 1 steps) against
``decoding=parallel`` (the K query slots in one pass), in the same process run.

    python benchmarks/bench_decoding.py [--preset debug] [--batches 1 8] [--calls 30] [--repeats 3] [--quick] [--out FILE.json]

Both policies are the same seeded random VLM (the autoregressive one also has its fed-back token
embeddings), in eval mode, on the same frames and instructions; both heads are measured: the latent
head (stage 2, K = 4 tokens of 8 codes) and the action head (stage 3, K = 7 tokens of 256 bins). A
figure is the median latency of ``--calls`` calls after warm-up calls, one figure per repeat (the
two decodings' calls alternate one by one, so a busy spell of a shared machine hits both); the row
shows the median of the repeats (spread: min-max). The table's ratio is parallel latency over
autoregressive latency (a throughput ratio, as every row of the table); the note gives the latency
ratio autoregressive / parallel, what the autoregressive decoding costs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import Figure, markdown_table, row

GROUP = "policy decoding"
DEFAULTS = {"quick": ([1, 2], 3, 1), "full": ([1, 8], 30, 3)}  # batches, calls, warm-up calls
HEADS = ("latent", "action")
INSTRUCTION = "put the spoon in the pot to the left of the stove"


def build_policy(preset: str, decoding: str, head: str, device: str):
    """The seeded random policy of ``preset``; with ``head="action"``, an action head over bins fitted
    on random actions (a head's cost does not depend on its bins)."""
    import torch

    from conla.models.actions import ActionBins
    from conla.models.policy import ConLAPolicy

    torch.manual_seed(0)
    policy = ConLAPolicy.build(preset, decoding=decoding)
    if head == "action":
        rng = np.random.default_rng(0)
        actions = np.column_stack([rng.uniform(-0.05, 0.05, (500, 6)), rng.random(500) > 0.5])
        policy.set_action_head(ActionBins.fit(actions))
    return policy.to(device).eval()


def call_ms(policy, frames: np.ndarray, texts: list[str]) -> float:
    """The wall time of one ``predict_tokens`` call (frames to tokens on the host), in ms."""
    t0 = time.perf_counter()
    policy.predict_tokens(frames, texts)  # ends with .cpu(): the device has finished
    return (time.perf_counter() - t0) * 1000.0


def paired_latency_ms(a, b, frames: np.ndarray, texts: list[str], calls: int) -> tuple[float, float]:
    """The median latency of ``calls`` calls of each policy, the calls alternating one by one, so
    that a busy spell of a shared machine hits both about equally."""
    times_a, times_b = [], []
    for _ in range(calls):
        times_a.append(call_ms(a, frames, texts))
        times_b.append(call_ms(b, frames, texts))
    return statistics.median(times_a), statistics.median(times_b)


def run(
    quick: bool,
    repeats: int,
    work: Path | None = None,
    preset: str = "debug",
    batches: list[int] | None = None,
    calls: int | None = None,
    threads: int | None = None,
    device: str = "cpu",
) -> list[dict]:
    """The rows: one per head and batch size. ``work`` is unused (nothing is written): the signature
    matches the other benchmarks'."""
    import torch

    default_batches, default_calls, warmup = DEFAULTS["quick" if quick else "full"]
    batches = batches or default_batches
    calls = calls or default_calls
    previous = torch.get_num_threads()
    threads = threads or os.cpu_count() or 2
    if device == "cpu":
        torch.set_num_threads(threads)
    out = []
    try:
        for head in HEADS:
            ar = build_policy(preset, "autoregressive", head, device)
            par = build_policy(preset, "parallel", head, device)
            k = ar.spec.num_tokens
            size = ar.image_size
            for batch in batches:
                frames = np.random.default_rng(batch).integers(0, 256, (batch, size, size, 3), dtype=np.uint8)
                texts = [INSTRUCTION] * batch
                paired_latency_ms(ar, par, frames, texts, warmup)  # allocator, first-call kernels
                ar_ms, par_ms = [], []
                for _ in range(repeats):
                    a, p = paired_latency_ms(ar, par, frames, texts, calls)
                    ar_ms.append(a)
                    par_ms.append(p)
                cost = Figure.of([a / p for a, p in zip(ar_ms, par_ms, strict=True)])
                r = row(
                    f"decoding_{preset}_{head}_b{batch}",
                    GROUP,
                    f"predict_tokens, autoregressive (KV cache) vs parallel decoding: {preset} policy, "
                    f"{head} head (K = {k}), batch {batch}",
                    f"median of {calls} calls x {repeats} repeats, latency per call; {device}"
                    + (f", {threads} torch threads" if device == "cpu" else ""),
                    Figure.of(ar_ms),
                    "ms",
                    Figure.of(par_ms),
                    Figure.of([p / a for a, p in zip(ar_ms, par_ms, strict=True)]),
                    note=f"latency autoregressive / parallel {cost.median:.2f}x",
                )
                r["latency_ratio"] = cost.to_dict()  # autoregressive / parallel, as the issue asks
                out.append(r)
    finally:
        torch.set_num_threads(previous)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", choices=["debug", "llava-7b"], default="debug")
    parser.add_argument(
        "--batches", type=int, nargs="+", default=None, help="batch sizes (default 1 8; --quick: 1 2)"
    )
    parser.add_argument(
        "--calls", type=int, default=None, help="timed calls a figure (default 30; --quick: 3)"
    )
    parser.add_argument("--repeats", type=int, default=None, help="figures a path (default 3; --quick: 1)")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch threads on CPU (default: every core)"
    )
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--quick", action="store_true", help="few calls (CI: checks it runs)")
    parser.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    args = parser.parse_args()
    repeats = args.repeats or (1 if args.quick else 3)
    rows = run(args.quick, repeats, None, args.preset, args.batches, args.calls, args.threads, args.device)
    print(f"\ndecoding benchmark: latency per predict_tokens call, median of {repeats} (spread)")
    print(markdown_table(rows))
    for r in rows:
        print(f"  {r['key']}: autoregressive / parallel latency {r['latency_ratio']['median']:.2f}x")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
