"""Benchmark of latent labeling: ``conla.train.latents.label_latents`` (Ray Data batch inference, an actor
pool holding the stage-1 export) against a plain PyTorch loop over the same pairs, in the same process run.

    python benchmarks/bench_latents.py [--preset mid] [--pairs 1152 4608] [--repeats 3] [--quick] [--out FILE.json]

Both paths do the whole job end to end: read the prepared pairs, decode the frames, run the encoder and
quantizer (``latent_actions``), write ``latents/*.parquet`` with the same columns, and summarise the codes
(histogram, plot). The plain loop is one process with ``--threads`` torch threads (default: every core),
``conla.models.io.load_lam`` and ``pyarrow``; the pipeline runs one single-threaded actor per core. The
model is a seeded random export of the preset (a model's cost does not depend on its weights). The
pairs are the prepared real SSv2 clips (or generated ones) repeated to ``--pairs`` rows.
Figures: median of ``--repeats`` paired runs after a warm-up of each (none with ``--quick``; spread:
min-max). Goal: >= 0.9x the plain loop, on the largest size (the smaller shows the fixed start of the actors).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import Figure, WorkerMemory, markdown_table, prepared_pairs, row, start_ray

GROUP = "latent labeling"
ACTOR_ROLE = "LatentLabeler"  # in the Ray process title of the inference actors
SIZES = {"debug": 64, "mid": 128, "paper": 256}
DEFAULTS = {"quick": ("debug", [288]), "full": ("mid", [1152, 4608])}


def random_export(folder: Path, preset: str) -> Path:
    import torch

    from conla.models.io import LAM_KIND, save_export
    from conla.models.lam import LatentActionModel, lam_config

    torch.manual_seed(0)
    cfg = lam_config(preset)
    model = LatentActionModel(cfg).eval()
    # Codes on encoder outputs, as stage 1 starts them: a random codebook labels every pair alike,
    # which latent labeling refuses.
    o_t = torch.rand(16, 3, cfg.image_size, cfg.image_size)
    model.start_codebook(o_t, (o_t + 0.2 * torch.rand_like(o_t)).clamp(0, 1))
    save_export(folder, LAM_KIND, cfg, model.state_dict())
    return folder


def repeated_pairs(source: Path, target: Path, pairs: int) -> int:
    """A prepared folder whose ``pairs/`` holds the source's files repeated until ``pairs`` rows (one
    Parquet file per copy, so Ray Data has blocks for every actor). Returns the row count."""
    import pyarrow.parquet as pq

    files = sorted((source / "pairs").glob("*.parquet"))
    rows = sum(pq.ParquetFile(f).metadata.num_rows for f in files)
    copies = max(1, math.ceil(pairs / rows))
    (target / "pairs").mkdir(parents=True, exist_ok=True)
    for c in range(copies):
        for i, f in enumerate(files):
            shutil.copyfile(f, target / "pairs" / f"copy{c:03d}-{i:03d}.parquet")
    if (source / "classes.json").exists():
        shutil.copyfile(source / "classes.json", target / "classes.json")
    return rows * copies


def plain_loop(data: Path, export: Path, out: Path, batch_size: int, threads: int) -> int:
    """The baseline: one process, plain PyTorch and pyarrow, the same inputs, outputs and summary."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    import torch

    from conla.data.frames import decode_pairs, pair_tensors
    from conla.data.tables import LATENT_KEPT_COLUMNS
    from conla.models.io import load_lam
    from conla.train.latents import plot_tokens, token_summary

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    shutil.rmtree(out, ignore_errors=True)
    (out / "latents").mkdir(parents=True)
    model = load_lam(export)
    tokens = []
    for n, path in enumerate(sorted((data / "pairs").glob("*.parquet"))):
        parquet = pq.ParquetFile(path)
        keep = [c for c in LATENT_KEPT_COLUMNS if c in parquet.schema_arrow.names]
        for b, batch in enumerate(
            parquet.iter_batches(batch_size=batch_size, columns=sorted({*keep, "frame_tk"}))
        ):
            columns = {c: batch.column(c).to_numpy(zero_copy_only=False) for c in batch.schema.names}
            o_t, o_tk, _ = pair_tensors(decode_pairs(columns), "cpu")
            latent = model.latent_actions(o_t, o_tk).tolist()
            table = pa.table(
                {**{c: batch.column(c) for c in keep}, "latent": pa.array(latent, pa.list_(pa.int64()))}
            )
            pq.write_table(table, out / "latents" / f"{n:05d}-{b:05d}.parquet")
            tokens.append(np.asarray(latent))
    summary = token_summary(np.concatenate(tokens), model.cfg.codebook_size)
    (out / "summary.json").write_text(json.dumps(summary))
    plot_tokens(summary, out / "latent_histogram.png")
    torch.set_num_threads(previous)
    return sum(len(t) for t in tokens)


def ray_config(data: Path, export: Path, out: Path, batch_size: int, workers: int):
    from conla.config import build
    from conla.train.config import LabelLatentsConfig

    return build(
        LabelLatentsConfig,
        {
            "data": {"dir": str(data)},
            "init": {"from": str(export)},
            # Half a logical CPU per actor leaves room for the read tasks that feed them.
            "inference": {"batch_size": batch_size, "workers": workers, "cpus_per_worker": 0.5},
            "output": {"dir": str(out)},
            "tracking": {"enabled": False},
        },
    )


def run(
    quick: bool,
    repeats: int,
    work: Path,
    preset: str | None = None,
    pairs: list[int] | None = None,
    workers: int | None = None,
    threads: int | None = None,
    batch_size: int = 64,
) -> list[dict]:
    """The latent-labeling measurements as rows of the results table (see benchmarks/__main__.py).

    One row per size in ``pairs``: the Ray path pays a fixed start (one process per actor importing
    torch and loading the model, the read tasks) that the plain loop in the warm driver does not, so
    the smaller size shows that cost and the largest one, which carries the goal, the throughput of a
    job long enough to be worth a cluster."""
    import ray

    from conla.train.latents import label_latents

    default_preset, default_pairs = DEFAULTS["quick" if quick else "full"]
    preset, sizes = preset or default_preset, sorted(pairs or default_pairs)
    workers = workers or os.cpu_count() or 2
    threads = threads or os.cpu_count() or 2
    start_ray(workers)
    prepared, source = prepared_pairs(work, SIZES[preset])
    export = random_export(work / f"export-{preset}", preset)
    if not quick:  # warm-up of both paths on the unrepeated pairs: worker processes, imports, file cache
        label_latents(ray_config(prepared, export, work / "warm-ray", batch_size, workers))
        plain_loop(prepared, export, work / "warm-plain", batch_size, threads)
    model = f"{preset} LAM ({SIZES[preset]} px)"
    out, memory = [], []
    for size in sizes:
        data = work / f"latents-data-{preset}-{size}"
        rows = repeated_pairs(prepared, data, size)
        ray_s, plain_s = [], []
        for _ in range(repeats):
            with WorkerMemory() as mem:
                t0 = time.perf_counter()
                result = label_latents(ray_config(data, export, work / "ray", batch_size, workers))
                ray_s.append(time.perf_counter() - t0)
            if mem.peak_mib(ACTOR_ROLE):
                memory.append(mem.peak_mib(ACTOR_ROLE))
            t0 = time.perf_counter()
            labeled = plain_loop(data, export, work / "plain", batch_size, threads)
            plain_s.append(time.perf_counter() - t0)
            if result["pairs"] != rows or labeled != rows:
                raise RuntimeError(f"labeled {result['pairs']} (Ray) and {labeled} (plain) of {rows} pairs")
        largest = size == sizes[-1]
        out.append(
            row(
                f"latents_{preset}" if largest else f"latents_{preset}_{rows}",
                GROUP,
                f"label_latents (Ray Data, {workers} actors x 1 thread) vs plain PyTorch loop: {model}, {rows} pairs",
                f"{rows} pairs ({source}, repeated), batch {batch_size}; baseline: 1 process, {threads} torch threads",
                Figure.of(ray_s),
                "s",
                Figure.of(plain_s),
                Figure.of([p / r for p, r in zip(plain_s, ray_s, strict=True)]),
                goal=0.90 if largest else None,
                note=""
                if largest
                else "shows the fixed start of the actors; the goal is on the largest size",
            )
        )
    ray.shutdown()
    if memory:
        out.append(
            row(
                f"memory_latents_{preset}",
                "peak memory per worker",
                f"Ray Data LatentLabeler actor: {model}",
                f"RSS high-water mark, largest of {workers} actors",
                Figure.of(memory),
                "MiB",
            )
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", choices=sorted(SIZES), default=None, help="default mid (--quick: debug)")
    parser.add_argument(
        "--pairs",
        type=int,
        nargs="+",
        default=None,
        help="rows to label, one row each (default 1152 4608; --quick: 288)",
    )
    parser.add_argument("--repeats", type=int, default=None, help="paired runs (default 3; --quick: 1)")
    parser.add_argument("--workers", type=int, default=None, help="actors (default: one per core)")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch threads of the plain loop (default: every core)"
    )
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--quick", action="store_true", help="debug preset, few pairs (CI: checks it runs)")
    parser.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    args = parser.parse_args()
    repeats = args.repeats or (1 if args.quick else 3)
    with tempfile.TemporaryDirectory() as tmp:
        rows = run(
            args.quick,
            repeats,
            Path(tmp),
            args.preset,
            args.pairs,
            args.workers,
            args.threads,
            args.batch_size,
        )
    print(f"\nlatent labeling benchmark: seconds end to end, median of {repeats} (spread)")
    print(markdown_table(rows))
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
