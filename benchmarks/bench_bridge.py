"""Decoding the Bridge raw layout into pairs, per core: the rate for the cost table of docs/performance.md.

    python benchmarks/bench_bridge.py [--root ../shared/data/bridge/raw_sample] [--rounds 3]

``conla prepare``'s per-clip work (``conla.data.pairs.clip_to_pairs``: the JPEG frames a trajectory's
pairs need read and decoded, resized to 256 px, stored as ``pairs.frame_format`` (raw, the default),
the actions read) in one process at one thread, over the trajectories of a Bridge raw folder, twice:

- ``as stored``: the sample's own camera frames (the real BridgeData v1 trajectories: 64x64 JPEG);
- ``at 640x480``: the same trajectories with every camera frame replaced by a real 640x480 frame of
  the Bridge videos in ``--videos`` (BridgeData V2's raw images are 640x480), written as JPEG at
  quality 95, so the decode costs what a V2 frame costs.

Reports trajectories, pairs and frames decoded per second of the process's CPU time (one core), and
the frames decoded per pair written (every start at the Bridge interval k = 5 reuses frames: a pair's
``O_{t+k}`` is a later pair's ``O_t``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import REPO
from conla.config import build
from conla.data.clips import Clip
from conla.data.config import PrepareConfig
from conla.data.pairs import clip_to_pairs
from conla.data.readers.bridge import BridgeReader, frame_files

SHARED = REPO.parent / "shared" / "data" / "bridge"


def video_frames(videos: Path) -> list:
    frames = []
    for video in sorted(videos.glob("*.mp4")):
        cap = cv2.VideoCapture(str(video))
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame)
        cap.release()
    if not frames:
        raise SystemExit(f"{videos}: no .mp4 frames to build the 640x480 copy from")
    return frames


def full_size_copy(root: Path, camera: str, frames: list, out: Path) -> Path:
    """``root`` copied to ``out`` with every ``camera`` frame replaced by a real video frame."""
    shutil.copytree(root, out)
    used = 0
    for traj in BridgeReader(out, camera).trajectories():
        for f in frame_files(traj / camera):
            cv2.imwrite(str(f), frames[used % len(frames)], [cv2.IMWRITE_JPEG_QUALITY, 95])
            used += 1
    return out


def one_pass(root: Path, cfg: PrepareConfig) -> dict:
    clips = [c.to_row() for c in BridgeReader(root, cfg.dataset.camera).read() if isinstance(c, Clip)]
    w0, c0 = time.perf_counter(), time.process_time()
    pairs = frames = 0
    for clip in clips:
        rows = clip_to_pairs(clip, "bridge", cfg.pairs, cfg.decode)
        pairs += len(rows)
        frames += len({r["index_t"] for r in rows} | {r["index_tk"] for r in rows})
    return {
        "trajectories": len(clips),
        "pairs": pairs,
        "frames_decoded": frames,
        "cpu_s": time.process_time() - c0,
        "wall_s": time.perf_counter() - w0,
    }


def measure(root: Path, cfg: PrepareConfig, rounds: int) -> dict:
    one_pass(root, cfg)  # warm-up: the page cache and OpenCV's first calls
    runs = [one_pass(root, cfg) for _ in range(rounds)]
    cpu = statistics.median(r["cpu_s"] for r in runs)
    first = runs[0]
    sample = cv2.imread(
        str(frame_files(BridgeReader(root, cfg.dataset.camera).trajectories()[0] / cfg.dataset.camera)[0])
    )
    return {
        **{k: first[k] for k in ("trajectories", "pairs", "frames_decoded")},
        "stored_size": [int(sample.shape[1]), int(sample.shape[0])],  # width, height of the camera frames
        "cpu_s": cpu,
        "wall_s": statistics.median(r["wall_s"] for r in runs),
        "trajectories_per_core_s": first["trajectories"] / cpu,
        "pairs_per_core_s": first["pairs"] / cpu,
        "frames_per_core_s": first["frames_decoded"] / cpu,
        "frames_per_pair": first["frames_decoded"] / first["pairs"],
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=SHARED / "raw_sample")
    parser.add_argument("--videos", type=Path, default=SHARED / "real_videos")
    parser.add_argument("--camera", default="images0")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", help="write the result as JSON here")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    cfg = build(
        PrepareConfig,
        {
            "dataset": {"format": "bridge", "root": str(args.root), "camera": args.camera},
            "pairs": {"size": args.size, "per_clip": "all"},
        },
    )
    result = {"size": args.size, "rounds": args.rounds, "stored": measure(args.root, cfg, args.rounds)}
    with tempfile.TemporaryDirectory(prefix="conla-bridge-") as tmp:
        big = full_size_copy(args.root, args.camera, video_frames(args.videos), Path(tmp) / "raw")
        result["640x480"] = measure(big, cfg, args.rounds)
    for name in ("stored", "640x480"):
        r = result[name]
        print(
            f"{name:>8}: {r['trajectories']} trajectories, {r['pairs']} pairs, {r['frames_decoded']} frames "
            f"({r['frames_per_pair']:.2f} a pair) in {r['cpu_s']:.2f} CPU-s: {r['trajectories_per_core_s']:.1f} "
            f"trajectories/s, {r['pairs_per_core_s']:.1f} pairs/s, {r['frames_per_core_s']:.0f} frames/s a core"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
