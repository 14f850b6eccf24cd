"""Benchmark of the policy endpoint: a bounded load test (``conla.serve.loadtest``) of the Serve app
with ``@serve.batch`` batching (``batching.max_batch_size`` > 1) against the same app unbatched
(``max_batch_size=1``), both on 127.0.0.1 in the same run, on the same requests.

    python benchmarks/bench_serve.py [--requests 200] [--concurrency 8] [--batch 8] [--repeats 3] [--quick] [--out FILE.json]

Both apps serve one seeded random debug policy export (action head, autoregressive decoding, as
``conla stage3`` writes it) from one replica of 1 CPU (1 torch thread), on a local Ray cluster of
this process. Each repeat runs the two load tests one after the other (the order alternating), each
``--requests`` POSTs at ``--concurrency`` in flight, after a warm-up; a run with an error, or with an
answer that differs from the in-process ``predict_action``, fails the benchmark. The row's ratio is
batched over unbatched throughput (requests/s); the note gives both p50/p99 latencies.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import Figure, markdown_table, row, start_ray

GROUP = "policy serving"
DEFAULTS = {"quick": (40, 4, 1), "full": (200, 8, 3)}  # requests, concurrency, repeats
INSTRUCTIONS = ("put the spoon in the pot", "move the can to the left", "pick up the block")


def tiny_export(folder: Path) -> Path:
    """The debug policy with an action head, as the serve tests make it (seed 0)."""
    import torch

    from conla.models.actions import ActionBins
    from conla.models.policy import ConLAPolicy

    torch.manual_seed(0)
    policy = ConLAPolicy.build("debug")
    acts = np.random.default_rng(0).normal(size=(200, 7))
    acts[:, 6] = acts[:, 6] > 0
    policy.set_action_head(ActionBins.fit(acts))
    return policy.save_pretrained(folder)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def cases(size: int) -> list[tuple[np.ndarray, str]]:
    rng = np.random.default_rng(0)
    return [(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), text) for text in INSTRUCTIONS]


def deploy(export: Path, port: int, batch: int) -> dict[str, str]:
    """Two apps of one replica each on one Serve: batched at /batched, unbatched at /unbatched."""
    from ray import serve

    from conla.config import build
    from conla.serve.config import ServeConfig
    from conla.serve.deployment import build_app

    serve.start(http_options={"host": "127.0.0.1", "port": port}, logging_config={"log_level": "WARNING"})
    urls = {}
    for name, size in (("batched", batch), ("unbatched", 1)):
        cfg = build(
            ServeConfig,
            {
                "init": {"from": str(export)},
                "batching": {"max_batch_size": size, "batch_wait_timeout_s": 0.005},
                "log_level": "WARNING",
            },
        )
        serve.run(build_app(cfg, str(export)), name=f"bench-{name}", route_prefix=f"/{name}")
        urls[name] = f"http://127.0.0.1:{port}/{name}"
    return urls


def run(
    quick: bool,
    repeats: int,
    work: Path | None = None,
    requests: int | None = None,
    concurrency: int | None = None,
    batch: int = 8,
) -> list[dict]:
    import ray
    from ray import serve

    from conla.models.policy import ConLAPolicy
    from conla.serve.loadtest import load_test

    default_requests, default_concurrency, _ = DEFAULTS["quick" if quick else "full"]
    requests = requests or default_requests
    concurrency = concurrency or default_concurrency
    work = work or Path(tempfile.mkdtemp(prefix="bench-serve-"))
    export = tiny_export(work / "export")
    policy = ConLAPolicy.from_pretrained(export)
    work_cases = cases(policy.image_size)
    expected = [policy.predict_action(image, text) for image, text in work_cases]
    start_ray(num_cpus=4)  # 2 replicas of 1 CPU, and room for Serve's controller and proxy
    results: dict[str, list] = {"batched": [], "unbatched": []}
    try:
        urls = deploy(export, free_port(), batch)
        for i in range(repeats):
            for name in ("batched", "unbatched") if i % 2 == 0 else ("unbatched", "batched"):
                result = load_test(urls[name], work_cases, requests, concurrency, expected=expected)
                if result.errors or not result.equal:
                    raise RuntimeError(f"{name}: {result.describe()} ({result.statuses})")
                results[name].append(result)
        import requests as http

        served = http.get(urls["batched"], timeout=30).json()["served"]  # did requests share forwards?
    finally:
        serve.shutdown()
        ray.shutdown()
    b, u = results["batched"], results["unbatched"]
    ratio = Figure.of([x.throughput / y.throughput for x, y in zip(b, u, strict=True)])
    p50 = {k: Figure.of([r.p50_ms for r in v]).median for k, v in results.items()}
    p99 = {k: Figure.of([r.p99_ms for r in v]).median for k, v in results.items()}
    r = row(
        "serve_debug",
        GROUP,
        f"Serve endpoint, @serve.batch (max {batch}) vs unbatched: debug policy, autoregressive, 1 replica of 1 CPU",
        f"{requests} requests at concurrency {concurrency} on 127.0.0.1 x {repeats} repeats, requests/s; "
        "0 errors, every answer equal to in-process",
        Figure.of([x.throughput for x in b]),
        "req/s",
        Figure.of([y.throughput for y in u]),
        ratio,
        note=(
            f"p50/p99 {p50['batched']:.0f}/{p99['batched']:.0f} ms batched, "
            f"{p50['unbatched']:.0f}/{p99['unbatched']:.0f} ms unbatched; "
            f"mean batch {served['requests'] / served['batches']:.1f}"
        ),
    )
    r["latency_ms"] = {k: {"p50": p50[k], "p99": p99[k]} for k in results}
    r["served_batched"] = served
    return [r]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--requests", type=int, default=None, help="requests a load test (default 200; --quick: 40)"
    )
    parser.add_argument("--concurrency", type=int, default=None, help="in flight (default 8; --quick: 4)")
    parser.add_argument("--batch", type=int, default=8, help="batching.max_batch_size of the batched app")
    parser.add_argument("--repeats", type=int, default=None, help="load tests a path (default 3; --quick: 1)")
    parser.add_argument("--quick", action="store_true", help="small sizes (CI: checks it runs)")
    parser.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    args = parser.parse_args()
    repeats = args.repeats or DEFAULTS["quick" if args.quick else "full"][2]
    rows = run(args.quick, repeats, None, args.requests, args.concurrency, args.batch)
    print(f"\nserve benchmark: batched vs unbatched throughput, median of {repeats} (spread)")
    print(markdown_table(rows))
    for r in rows:
        lat = r["latency_ms"]
        print(
            f"  {r['key']}: batched {r['pipeline']['median']:.1f} req/s (p50 {lat['batched']['p50']:.1f} ms, "
            f"p99 {lat['batched']['p99']:.1f} ms), unbatched {r['baseline']['median']:.1f} req/s "
            f"(p50 {lat['unbatched']['p50']:.1f} ms, p99 {lat['unbatched']['p99']:.1f} ms), "
            f"ratio {r['ratio']['median']:.2f}x"
        )
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
