"""Benchmark of ``conla prepare``'s two parallel stages against plain single-process loops, measured in
one process run and reported as ratios (figures from different runs or machines are not comparable).

1. Decoding: the Ray Data decode stage (pool of single-threaded decord tasks, rows to Parquet) against
   a plain loop that calls decord directly on the same clips, same frames and same output size and
   also writes the pairs to Parquet.
2. Labeling: the labeling stage (an actor pool of ActionLabeler) against plain ``nlp.pipe`` of the
   same spaCy model over the same sentences (real SSv2 label texts from ../shared/data when present,
   else the generated Bridge instructions).
3. Peak memory: the RSS high-water mark of the decode task workers and of the labeling actors.

    python benchmarks/bench_prepare.py [--clips 32] [--copies 4] [--repeats 3] [--quick] [--out FILE.json]

Each figure is the median of ``--repeats`` paired runs (pipeline then baseline, alternating; spread:
min-max of the per-run figures), after a warm-up run of each path (none with ``--quick``).
Goals on 2 cores: decoding >= 1.6x, labeling >= 1.5x.
``python -m benchmarks`` runs this with the other benchmarks into one table.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import (
    REAL_SSV2_LABELS,
    Figure,
    WorkerMemory,
    markdown_table,
    real_ssv2_clips,
    row,
    start_ray,
)
from conla.config import build
from conla.data.clips import Clip
from conla.data.config import PrepareConfig
from conla.data.frames import encode_frame
from conla.data.pairs import pair_starts

GROUP = "data preparation"
DECODE_ROLE, LABEL_ROLE = "decode_batch", "_LabelBatch"  # in the Ray process titles of the two stages
SIZES = {
    "full": {"clips": 32, "copies": 4, "real_copies": 12, "sentences": 0, "clips_per_task": 8},
    "quick": {"clips": 6, "copies": 1, "real_copies": 1, "sentences": 400, "clips_per_task": 8},
}


def plain_decord_loop(clips: list[Clip], cfg: PrepareConfig, out: Path) -> int:
    """The baseline: one process, decord called directly, the same pairs written to one Parquet file."""
    import decord

    k, size = cfg.pairs.interval_for("manifest"), cfg.pairs.size
    rows = []
    for clip in clips:
        vr = decord.VideoReader(clip.path, ctx=decord.cpu(0), width=size, height=size, num_threads=1)
        starts = pair_starts(len(vr), k, cfg.pairs.per_clip)
        indices = sorted(set(starts) | {t + k for t in starts})
        frames = dict(zip(indices, vr.get_batch(indices).asnumpy(), strict=True))
        for t in starts:
            rows.append(
                {
                    "clip_id": clip.clip_id,
                    "index_t": t,
                    "frame_t": encode_frame(frames[t], "raw"),
                    "frame_tk": encode_frame(frames[t + k], "raw"),
                }
            )
    pq.write_table(pa.Table.from_pylist(rows), out / "baseline.parquet")
    return len(rows)


def replicate(videos: list[Path], copies: int, folder: Path) -> list[Clip]:
    """``copies`` links to each video under distinct clip ids: enough work to measure throughput
    rather than start-up, without encoding hundreds of clips first."""
    folder.mkdir(parents=True, exist_ok=True)
    clips = []
    for c in range(copies):
        for i, video in enumerate(videos):
            link = folder / f"{c}_{i}{video.suffix}"
            if not link.exists():
                link.symlink_to(video.resolve())
            clips.append(
                Clip(clip_id=link.stem, dataset="bench", path=str(link), class_id=0, class_name="bench")
            )
    return clips


def bench_decode(
    videos: list[Path], copies: int, work: Path, repeats: int, warmup: bool = True, clips_per_task: int = 8
) -> dict:
    from conla.data.prepare import decode_clips, read_pair_index

    cfg = build(
        PrepareConfig,
        {
            "dataset": {"format": "manifest", "manifest": "unused.csv"},
            "pairs": {"size": 256, "per_clip": 4, "interval": 30},
            "decode": {"workers": None, "clips_per_task": clips_per_task},
            "output": {"dir": str(work / "ray")},
        },
    )
    clips = replicate(videos, copies, work / "clips")
    out = Path(cfg.output.dir)
    memory: list[float] = []

    def ray_run() -> float:
        shutil.rmtree(out, ignore_errors=True)
        with WorkerMemory() as mem:
            t0 = time.perf_counter()
            decode_clips(clips, cfg, out)
            seconds = time.perf_counter() - t0
        if mem.peak_mib(DECODE_ROLE):
            memory.append(mem.peak_mib(DECODE_ROLE))
        return seconds

    def plain_run() -> float:
        t0 = time.perf_counter()
        plain_decord_loop(clips, cfg, work)
        return time.perf_counter() - t0

    if warmup:
        ray_run()  # starts the worker processes and imports decord in them
        plain_run()  # file cache, imports
        memory.clear()
    ray_s, plain_s = [], []
    for _ in range(repeats):
        ray_s.append(ray_run())
        plain_s.append(plain_run())
    pairs = read_pair_index(out).num_rows
    return {
        "clips": len(clips),
        "pairs": pairs,
        "ray_s": ray_s,
        "plain_s": plain_s,
        "ratios": [p / r for p, r in zip(plain_s, ray_s, strict=True)],
        "worker_peak_mib": memory,
    }


def sentences(limit: int, sample: Path) -> tuple[list[str], str]:
    if REAL_SSV2_LABELS.exists():
        texts = [e["label"] for e in json.loads(REAL_SSV2_LABELS.read_text())]
        source = "real SSv2 validation label texts"
    else:
        texts = [
            (p / "lang.txt").read_text().splitlines()[0]
            for p in (sample / "bridge").rglob("traj*")
            if (p / "lang.txt").exists()
        ]
        source = "generated Bridge instructions (real data absent)"
    texts = list(dict.fromkeys(texts))  # unique, as the job labels unique instructions
    return (texts[:limit] if limit else texts), source


def bench_label(texts: list[str], repeats: int, workers: int, warmup: bool = True) -> dict:
    import spacy

    from conla.data.prepare import run_labeler

    cfg = build(
        PrepareConfig,
        {"dataset": {"format": "bridge", "root": "."}, "labeling": {"workers": workers, "batch_size": 512}},
    )
    memory: list[float] = []

    def ray_run() -> float:
        with WorkerMemory() as mem:
            t0 = time.perf_counter()
            run_labeler(texts, cfg)
            seconds = time.perf_counter() - t0
        if mem.peak_mib(LABEL_ROLE):
            memory.append(mem.peak_mib(LABEL_ROLE))
        return seconds

    if warmup:
        run_labeler(texts[:200], cfg)  # worker processes and imports
    nlp = spacy.load(cfg.labeling.spacy_model)
    list(nlp.pipe(texts[:200]))

    def plain_run() -> float:
        t0 = time.perf_counter()
        list(nlp.pipe(texts))
        return time.perf_counter() - t0

    ray_s, plain_s = [], []
    for _ in range(repeats):
        ray_s.append(ray_run())
        plain_s.append(plain_run())
    return {
        "sentences": len(texts),
        "ray_s": ray_s,
        "plain_s": plain_s,
        "ratios": [p / r for p, r in zip(plain_s, ray_s, strict=True)],
        "worker_peak_mib": memory,
    }


def run(quick: bool, repeats: int, workers: int, work: Path, sizes: dict | None = None) -> list[dict]:
    """Every prepare measurement as rows of the results table (see benchmarks/__main__.py)."""
    from conla.data.sample import generate_sample

    sizes = sizes or SIZES["quick" if quick else "full"]
    start_ray(workers)
    size = (160, 120) if quick else (320, 240)
    generate_sample(work / "sample", clips=sizes["clips"], seed=0, bridge=True, video_size=size, frames=64)
    videos = sorted((work / "sample" / "ssv2" / "videos").glob("*.webm"))
    decodes = [(f"synthetic {size[0]}x{size[1]} VP9, 64 frames", "decode_synthetic", videos, sizes["copies"])]
    real = real_ssv2_clips()
    if real:
        decodes.append(("the real SSv2 VP9 clips (240p to 1080p)", "decode_real", real, sizes["real_copies"]))
    rows, memory = [], []
    for name, key, clips, copies in decodes:
        d = bench_decode(
            clips, copies, work / key, repeats, warmup=not quick, clips_per_task=sizes["clips_per_task"]
        )
        rows.append(
            row(
                key,
                GROUP,
                f"decode 256 px pairs, {name}",
                f"{d['clips']} clips, {d['pairs']} pairs; baseline: 1 process, decord",
                Figure.of(d["ray_s"]),
                "s",
                Figure.of(d["plain_s"]),
                Figure.of(d["ratios"]),
                goal=1.6,
            )
        )
        if d["worker_peak_mib"]:
            memory.append(
                row(
                    f"memory_{key}",
                    "peak memory per worker",
                    f"Ray Data decode task worker: {name}",
                    f"RSS high-water mark, largest of the {workers} task workers",
                    Figure.of(d["worker_peak_mib"]),
                    "MiB",
                )
            )
    texts, source = sentences(sizes["sentences"], work / "sample")
    label = bench_label(texts, repeats, workers, warmup=not quick)
    rows.append(
        row(
            "label",
            GROUP,
            "label instructions",
            f"{label['sentences']} unique sentences ({source}); baseline: nlp.pipe",
            Figure.of(label["ray_s"]),
            "s",
            Figure.of(label["plain_s"]),
            Figure.of(label["ratios"]),
            goal=1.5,
        )
    )
    rows += memory
    if label["worker_peak_mib"]:
        rows.append(
            row(
                "memory_label",
                "peak memory per worker",
                "Ray Data labeling actor (spaCy)",
                f"RSS high-water mark, largest of {workers} actors",
                Figure.of(label["worker_peak_mib"]),
                "MiB",
            )
        )
    import ray

    ray.shutdown()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--clips", type=int, default=None, help="distinct generated clips (default 32)")
    parser.add_argument("--copies", type=int, default=None, help="ids per clip (see replicate(); default 4)")
    parser.add_argument("--real-copies", type=int, default=None, help="ids per real SSv2 clip (default 12)")
    parser.add_argument("--sentences", type=int, default=None, help="0: every unique sentence")
    parser.add_argument("--clips-per-task", type=int, default=None, help="clips a decode task (default 8)")
    parser.add_argument("--repeats", type=int, default=None, help="paired runs (default 3; --quick: 1)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    parser.add_argument(
        "--quick", action="store_true", help="tiny sizes, one repetition (CI: checks it runs)"
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    args = parser.parse_args()
    sizes = dict(SIZES["quick" if args.quick else "full"])
    for key in sizes:
        if getattr(args, key) is not None:
            sizes[key] = getattr(args, key)
    repeats = args.repeats or (1 if args.quick else 3)
    with tempfile.TemporaryDirectory() as tmp:
        rows = run(args.quick, repeats, args.workers, Path(tmp), sizes)
    print(f"\nprepare benchmark: {os.cpu_count()} cores, {args.workers} Ray workers, median of {repeats}")
    print(markdown_table(rows))
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
