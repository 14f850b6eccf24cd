"""Benchmark of ``conla prepare``'s two parallel stages against plain single-process loops, measured in
one process run and reported as ratios (figures from different runs or machines are not comparable).

1. Decoding: the Ray Data decode stage (pool of single-threaded decord tasks, rows to Parquet) against
   a plain loop that calls decord directly on the same clips, same frames and same output size and
   also writes the pairs to Parquet.
2. Labeling: the labeling stage (an actor pool of ActionLabeler) against plain ``nlp.pipe`` of the
   same spaCy model over the same sentences (real SSv2 label texts from ../shared/data when present,
   else the generated Bridge instructions).

    python benchmarks/bench_prepare.py [--clips 48] [--repeats 3] [--quick]

Each figure is the median of ``--repeats`` runs (spread: min-max). Goals on 2 cores: decoding >= 1.6x,
labeling >= 1.5x.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from conla.config import build
from conla.data.clips import Clip
from conla.data.config import PrepareConfig
from conla.data.pairs import encode_frame, pair_starts

REAL_SSV2_CLIPS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ssv2" / "webm_clips"
REAL_SSV2_LABELS = (
    Path(__file__).resolve().parents[1].parent
    / "shared"
    / "data"
    / "ssv2"
    / "annotations"
    / "something-something-v2-validation.json"
)


def timed(fn, repeats: int) -> tuple[float, float, float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times), max(times)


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


def bench_decode(videos: list[Path], copies: int, work: Path, repeats: int) -> dict:
    from conla.data.prepare import decode_clips, read_pair_index

    cfg = build(
        PrepareConfig,
        {
            "dataset": {"format": "manifest", "manifest": "unused.csv"},
            "pairs": {"size": 256, "per_clip": 4, "interval": 30},
            "decode": {"workers": None, "clips_per_task": 8},
            "output": {"dir": str(work / "ray")},
        },
    )
    clips = replicate(videos, copies, work / "clips")
    out = Path(cfg.output.dir)

    def ray_run():
        import shutil

        shutil.rmtree(out, ignore_errors=True)
        decode_clips(clips, cfg, out)

    ray_run()  # warm-up: starts the worker processes and imports decord in them
    pairs = read_pair_index(out).num_rows
    ray_t = timed(ray_run, repeats)
    plain_decord_loop(clips, cfg, work)  # warm-up (file cache, imports)
    base_t = timed(lambda: plain_decord_loop(clips, cfg, work), repeats)
    return {
        "clips": len(clips),
        "pairs": pairs,
        "ray_s": ray_t,
        "plain_s": base_t,
        "ratio": base_t[0] / ray_t[0],
    }


def sentences(limit: int, sample: Path) -> list[str]:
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
    return texts[:limit] if limit else texts, source


def bench_label(texts: list[str], repeats: int, workers: int) -> dict:
    import spacy

    from conla.data.prepare import run_labeler

    cfg = build(
        PrepareConfig,
        {"dataset": {"format": "bridge", "root": "."}, "labeling": {"workers": workers, "batch_size": 512}},
    )
    run_labeler(texts[:200], cfg)  # warm-up: worker processes and imports
    ray_t = timed(lambda: run_labeler(texts, cfg), repeats)
    nlp = spacy.load(cfg.labeling.spacy_model)
    list(nlp.pipe(texts[:200]))
    base_t = timed(lambda: list(nlp.pipe(texts)), repeats)
    return {"sentences": len(texts), "ray_s": ray_t, "plain_s": base_t, "ratio": base_t[0] / ray_t[0]}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--clips", type=int, default=32, help="distinct generated clips")
    parser.add_argument("--copies", type=int, default=4, help="ids per clip (see replicate())")
    parser.add_argument("--sentences", type=int, default=0, help="0: every unique sentence")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    parser.add_argument(
        "--quick", action="store_true", help="tiny sizes, one repetition (CI: checks it runs)"
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    args = parser.parse_args()
    if args.quick:
        args.clips, args.copies, args.sentences, args.repeats = 6, 1, 400, 1

    import ray

    from conla.data.sample import generate_sample

    ray.init(num_cpus=args.workers, include_dashboard=False, logging_level="ERROR")
    ray.data.DataContext.get_current().enable_progress_bars = False
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        size = (160, 120) if args.quick else (320, 240)
        generate_sample(tmp / "sample", clips=args.clips, seed=0, bridge=True, video_size=size, frames=64)
        videos = sorted((tmp / "sample" / "ssv2" / "videos").glob("*.webm"))
        decode = bench_decode(videos, args.copies, tmp / "synthetic", args.repeats)
        real = sorted(REAL_SSV2_CLIPS.glob("*/*.webm")) if REAL_SSV2_CLIPS.is_dir() else []
        decode_real = bench_decode(real, args.copies * 3, tmp / "real", args.repeats) if real else None
        texts, source = sentences(args.sentences, tmp / "sample")
        label = bench_label(texts, args.repeats, args.workers)
    ray.shutdown()

    def fmt(t):
        return f"{t[0]:.2f} s ({t[1]:.2f}-{t[2]:.2f})"

    print(
        f"\nprepare benchmark: {os.cpu_count()} cores, {args.workers} Ray workers, median of {args.repeats}"
    )
    print("| stage | work | Ray pipeline | plain loop | pipeline / plain (throughput) | goal |")
    print("|---|---|---|---|---|---|")
    rows = [("synthetic 320x240 VP9", decode)] + (
        [("real SSv2 VP9 (9 clips, 240p-1080p)", decode_real)] if decode_real else []
    )
    for name, d in rows:
        print(
            f"| decode 256 px pairs, {name} | {d['clips']} clips, {d['pairs']} pairs | {fmt(d['ray_s'])} | {fmt(d['plain_s'])} | {d['ratio']:.2f}x | >= 1.6x |"
        )
    print(
        f"| label instructions | {label['sentences']} sentences ({source}) | {fmt(label['ray_s'])} | {fmt(label['plain_s'])} | {label['ratio']:.2f}x | >= 1.5x |"
    )
    print(
        f"\npairs/s: pipeline {decode['pairs'] / decode['ray_s'][0]:.1f}, plain decord loop {decode['pairs'] / decode['plain_s'][0]:.1f}"
    )
    print(
        f"sentences/s: pipeline {label['sentences'] / label['ray_s'][0]:.0f}, plain nlp.pipe {label['sentences'] / label['plain_s'][0]:.0f}"
    )
    if args.out:
        args.out.write_text(
            json.dumps(
                {"decode": decode, "decode_real": decode_real, "label": label, "source": source}, indent=2
            )
        )


if __name__ == "__main__":
    main()
