"""Run every CPU benchmark and write one table of ratios measured in this run.

    python -m benchmarks                 # full sizes, median of 3 (about 30 minutes on 2 cores)
    python -m benchmarks --quick         # small sizes, one repetition (CI: checks that it runs)
    python -m benchmarks --only paper    # the conla step at the paper preset against LAPA's LAQ figure
    python -m benchmarks --repeats 5 --only prepare latents --out /tmp/bench

Writes ``results.md`` (the table, the machine, how it was run) and ``results.json`` (the same rows with
every figure, the machine and the settings) into ``--out`` (default: ``benchmarks/``; with ``--quick``,
``benchmarks/quick/``, so a smoke run never replaces the measured table), after each benchmark, so
a run that fails half-way still leaves the rows it measured; then prints the table.
Every figure is the median of the repeated runs with its spread (min-max); every ratio compares two
paths measured in this run, on the same inputs, pipeline over baseline as a throughput.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path

from benchmarks import bench_decoding, bench_latents, bench_prepare, bench_serve, bench_stage1, common
from benchmarks.common import REPO, figures_of, finite_positive, machine, markdown_table

BENCHMARKS = ("prepare", "stage1", "paper", "gather", "latents", "decoding", "serve")
# Left out of --quick unless named with --only: the paper preset's model takes minutes to build and step.
NOT_QUICK = ("paper",)
RESULTS_MD, RESULTS_JSON = "results.md", "results.json"


def run_one(name: str, args: argparse.Namespace, work: Path) -> list[dict]:
    work.mkdir(parents=True, exist_ok=True)
    if name == "prepare":
        return bench_prepare.run(args.quick, args.repeats, args.workers, work)
    if name == "stage1":
        return bench_stage1.run(args.quick, args.repeats, work, args.stage1_presets)
    if name == "paper":  # the conla step at the paper preset, fp32, batch 2 (issue 18's LAQ comparison)
        import ray

        common.start_ray(4)
        try:
            return bench_stage1.paper_rows(args.quick, args.repeats, work)
        finally:
            ray.shutdown()
    if name == "gather":  # 2 gloo ranks, no Ray: what the global-batch losses' gather costs a step
        from benchmarks import bench_gather

        return bench_gather.run(args.quick, args.repeats, work, args.stage1_presets)
    if name == "decoding":  # in-process, no Ray; quick: 3 calls a figure
        return bench_decoding.run(args.quick, args.repeats, work)
    if name == "serve":  # two Serve apps on 127.0.0.1; quick: 40 requests at concurrency 4 each
        return bench_serve.run(args.quick, args.repeats, work)
    return bench_latents.run(args.quick, args.repeats, work, args.latents_preset, workers=args.workers)


def render(report: dict) -> str:
    m = report["machine"]
    lines = [
        "# Benchmark results",
        "",
        f"`{report['command']}`, {report['started']} ({report['seconds']:.0f} s in all).",
        "",
        f"Machine: {m.get('cpu', '?')}, {m['cores']} cores, {m.get('memory_gib', '?')} GiB, "
        f"GPU: {m.get('gpu') or 'none'}; load average at the start {', '.join(f'{x:.1f}' for x in m.get('load_average', []))}; "
        f"Python {m['python']}, torch {m['torch']}, Ray {m['ray']}, DeepSpeed {m['deepspeed']}.",
        "",
        f"Mode: {'quick (small sizes, not for comparison)' if report['quick'] else 'full'}; every figure is the "
        f"median of {report['repeats']} run(s) (spread: min-max); ratio = pipeline / baseline as a throughput "
        "(baseline time / pipeline time, or pipeline samples/s / baseline samples/s). Ray's workers ran at "
        f"niceness {report['worker_niceness']}, the baselines (in the driver) at 0.",
        "",
        markdown_table(report["rows"]),
    ]
    if report["errors"]:
        lines += ["", "Failed benchmarks:", ""] + [
            f"- {k}: {v.splitlines()[-1]}" for k, v in report["errors"].items()
        ]
    return "\n".join(lines) + "\n"


def write(report: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / RESULTS_JSON).write_text(json.dumps(report, indent=2))
    (out / RESULTS_MD).write_text(render(report))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="small sizes, one repetition")
    parser.add_argument("--repeats", type=int, default=None, help="runs of each path (default 3; --quick: 1)")
    parser.add_argument(
        "--only", nargs="+", choices=BENCHMARKS, default=None, help="default: all (--quick: all but paper)"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder for results.md/.json (default benchmarks/, --quick: benchmarks/quick/)",
    )
    parser.add_argument(
        "--workers", type=int, default=os.cpu_count() or 2, help="Ray workers (default: cores)"
    )
    parser.add_argument(
        "--worker-niceness",
        type=int,
        default=common.WORKER_NICENESS,
        help="niceness of Ray's worker processes (default 0, the baselines' own; Ray's default is 15)",
    )
    parser.add_argument(
        "--stage1-presets",
        nargs="+",
        default=None,
        choices=sorted(bench_stage1.SIZES),
        help="default: debug mid (--quick: debug)",
    )
    parser.add_argument(
        "--latents-preset",
        default=None,
        choices=sorted(bench_latents.SIZES),
        help="default: mid (--quick: debug)",
    )
    args = parser.parse_args(argv)
    args.repeats = args.repeats or (1 if args.quick else 3)
    args.only = args.only or [b for b in BENCHMARKS if not (args.quick and b in NOT_QUICK)]
    args.out = args.out or REPO / "benchmarks" / ("quick" if args.quick else "")
    common.WORKER_NICENESS = args.worker_niceness
    report = {
        "command": "python -m benchmarks " + " ".join(sys.argv[1:] if argv is None else argv),
        "started": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "quick": args.quick,
        "repeats": args.repeats,
        "worker_niceness": args.worker_niceness,
        "machine": machine(),
        "seconds": 0.0,
        "seconds_by_benchmark": {},
        "rows": [],
        "errors": {},
    }
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="conla-bench-") as tmp:
        for name in args.only:
            t = time.perf_counter()
            print(f"== {name}", flush=True)
            try:
                report["rows"] += run_one(name, args, Path(tmp) / name)
            except Exception:
                report["errors"][name] = traceback.format_exc()
                print(report["errors"][name], file=sys.stderr, flush=True)
                import ray

                ray.shutdown()
            report["seconds_by_benchmark"][name] = time.perf_counter() - t
            report["seconds"] = time.perf_counter() - t0
            write(report, args.out)
    bad = [r["key"] for r in report["rows"] if not finite_positive(figures_of(r))]
    if bad:
        report["errors"]["figures"] = f"rows with a figure that is not finite and positive: {', '.join(bad)}"
        write(report, args.out)
    print("\n" + render(report))
    print(f"written: {args.out / RESULTS_MD}, {args.out / RESULTS_JSON}")
    return 1 if report["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
