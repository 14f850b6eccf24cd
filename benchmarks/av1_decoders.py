"""Which decoders read AV1 (LeRobot's default video codec) here, and how fast, on one clip.

    .venv-lerobot/bin/python benchmarks/av1_decoders.py write /tmp/av1.mp4   # PyAV + libsvtav1 (lerobot's settings)
    .venv/bin/python benchmarks/av1_decoders.py measure /tmp/av1.mp4         # decord, OpenCV (conla's decoders)
    .venv-lerobot/bin/python benchmarks/av1_decoders.py measure /tmp/av1.mp4 # PyAV (libdav1d)

``write`` encodes 300 frames of 640x480 at 30 fps as lerobot's ``encode_video_frames`` does by default
(libsvtav1, yuv420p, g=2, crf=30). ``measure`` decodes the whole clip sequentially with each decoder
that imports (one decoding thread where the decoder takes a count), best of ``--repeats``, and says
which cannot open it. Frames per second on a shared machine are noisy: compare runs made one right
after the other, and read the load average printed with them.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def write(path: str, frames: int = 300, width: int = 640, height: int = 480, fps: int = 30) -> None:
    import av
    import numpy as np

    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (height, width, 3), np.uint8)
    with av.open(path, "w") as out:
        stream = out.add_stream("libsvtav1", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = {"g": "2", "crf": "30"}
        for i in range(frames):
            frame = av.VideoFrame.from_ndarray(np.roll(base, 3 * i, axis=1), format="rgb24")
            out.mux(stream.encode(frame))
        out.mux(stream.encode())


def best_rate(decode, repeats: int) -> tuple[int, float]:
    best, count = float("inf"), 0
    for _ in range(repeats):
        start = time.perf_counter()
        count = decode()
        best = min(best, time.perf_counter() - start)
    return count, count / best


def decode_opencv(path: str) -> int:
    import cv2

    cap, count = cv2.VideoCapture(path), 0
    while cap.read()[0]:
        count += 1
    cap.release()
    return count


def decode_decord(path: str) -> int:
    import decord

    reader = decord.VideoReader(path, ctx=decord.cpu(0), num_threads=1)
    return sum(1 for i in range(len(reader)) if reader[i] is not None)


def decode_pyav(path: str) -> int:
    import av

    with av.open(path) as container:
        stream = container.streams.video[0]
        stream.thread_count = 1
        return sum(1 for frame in container.decode(stream) if frame.to_ndarray(format="rgb24") is not None)


def measure(path: str, repeats: int) -> None:
    print(f"{Path(path).name}: load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    for name, module, decode in (
        ("decord", "decord", decode_decord),
        ("OpenCV", "cv2", decode_opencv),
        ("PyAV", "av", decode_pyav),
    ):
        try:
            lib = __import__(module)
        except ImportError:
            continue
        version = getattr(lib, "__version__", "?")
        try:
            count, rate = best_rate(lambda d=decode: d(path), repeats)
        except Exception as err:  # a decoder that cannot open AV1 says so in its own words
            print(f"  {name} {version}: cannot read it ({str(err).strip().splitlines()[-1][:120]})")
            continue
        if count == 0:
            print(f"  {name} {version}: opens it but decodes no frame")
            continue
        print(f"  {name} {version}: {count} frames, {rate:.0f} frames/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("write", "measure"))
    parser.add_argument("path")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if args.what == "write":
        write(args.path)
    else:
        measure(args.path, args.repeats)


if __name__ == "__main__":
    sys.exit(main())
