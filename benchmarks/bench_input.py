"""Can one CPU core feed a GPU? The stage-1 and stage-2 input paths, per core, against what one H100
consumes at 40% MFU (issue 18).

    python benchmarks/bench_input.py [--seconds 3] [--batch 12] [--out rows.json]

Stage 1, paper preset: a micro-batch of pairs as a Train worker gets it. The stored frames (256 px,
as ``conla prepare`` writes them: JPEG at ``pairs.jpeg_quality``, default 95) are decoded by
:func:`conla.data.frames.decode_pairs` (what stage 1's Ray Data map runs), the micro-batch is drawn
from the decoded rows (the fancy-indexing copy of ``conla.train.data``), and becomes the tensors the
step takes: uint8 ``(B, H, W, 3)`` tensors, pinned where a GPU is (``pin_memory`` needs one; here
they are not), as :func:`conla.data.frames.frames_to_tensor` sends them; the conversion to float runs
on the device. Stage 1 has no augmentation on the host (the ``second_view`` ablation's jitter runs
on the device). Stage 2, the 7B: one 336 px frame decoded and the prompt tokenized and padded as
``ConLAPolicy.encode_prompts`` does (the byte-level ByT5 tokenizer, the only one that needs no files;
LLaVA's Llama tokenizer is of the same order); the resize to the vision tower's size runs on the device.

Every figure is samples/s on one core (OpenCV and torch at 1 thread, one process), over ``--seconds``
of batches after a warm-up batch; a loaded machine lowers it. The frames are real SSv2 frames where
../shared/data has them (resized to 256 / 336 px), else generated ones.

The demand: ``benchmarks/flops.py``'s step FLOPs per pair at the paper preset (3 x forward, the
reversed pair included) and, for the 7B, ``6 x parameters x tokens`` (650 tokens a sample: 576 image
tokens and the prompt), each at 40% of 989.4 TFLOP/s (H100 SXM dense bf16). Cores per GPU = demand /
per-core rate (one process a core, no sharing).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import SHARED_DATA, real_ssv2_clips

PEAK_TFLOPS, MFU = 989.4, 0.40
STAGE2_PARAMS, STAGE2_TOKENS = 7.06e9, 650
INSTRUCTIONS = (
    "put the spoon in the pot",
    "Pushing something from left to right",
    "move the red block next to the blue cup on the table",
    "Pretending to pick something up",
)


def real_bridge_clips() -> list[Path]:
    folder = SHARED_DATA / "bridge" / "real_videos"
    return sorted(folder.glob("*.mp4")) if folder.is_dir() else []


def source_frames(size: int, which: str = "SSv2", count: int = 48) -> tuple[list[np.ndarray], str]:
    """``count`` RGB uint8 frames at ``size`` px: from the real SSv2 (or Bridge) clips, else generated."""
    frames: list[np.ndarray] = []
    clips = real_ssv2_clips() if which == "SSv2" else real_bridge_clips()
    for path in clips:
        cap = cv2.VideoCapture(str(path))
        ok, i = True, 0
        while ok and len(frames) < count:
            ok, bgr = cap.read()
            if ok and i % 2 == 0:
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                frames.append(cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA))
            i += 1
        cap.release()
        if len(frames) >= count:
            break
    if len(frames) >= count // 2:
        return frames, f"frames of the {len(clips)} real {which} clips"
    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 256, (size // 8, size // 8, 3), dtype=np.uint8), (size, size))
    return [np.roll(base, 3 * k, axis=1) for k in range(count)], "generated frames (real data absent)"


def stored(frames: list[np.ndarray], encoding: str, quality: int = 95) -> dict[str, np.ndarray]:
    """Pairs-table rows (consecutive frames as pairs), as a numpy batch of the stored columns."""
    from conla.data.frames import encode_frame

    data = [encode_frame(f, encoding, quality) for f in frames]
    n = len(frames) - 1
    h, w = frames[0].shape[:2]
    return {
        "frame_t": np.array(data[:n], dtype=object),
        "frame_tk": np.array(data[1:], dtype=object),
        "encoding": np.array([encoding] * n, dtype=object),
        "height": np.full(n, h),
        "width": np.full(n, w),
        "class_id": np.arange(n) % 4,
    }


def rate(step: Callable[[int], int], seconds: float) -> tuple[float, float]:
    """Samples per second of this process's CPU time and of wall time, of ``step(i) -> samples``
    over ``seconds`` of wall time after one warm-up call. The CPU-time figure is the one a core
    delivers: on a machine shared with other work the wall-time one also counts the time the
    process waited for a core."""
    step(0)
    done, i, t0, c0 = 0, 1, time.perf_counter(), time.process_time()
    while (elapsed := time.perf_counter() - t0) < seconds or i < 3:  # at least 2 timed calls
        done += step(i)
        i += 1
    return done / (time.process_time() - c0), done / elapsed


def stage1_step(rows: dict[str, np.ndarray], batch: int, decode: Callable | None = None):
    """One micro-batch of the stage-1 input path: decode, draw, uint8 tensors (pinned with a GPU)."""
    import torch

    from conla.data.frames import decode_pairs

    pin = torch.cuda.is_available()
    n = len(rows["class_id"])
    rng = np.random.default_rng(0)

    def step(i: int) -> int:
        start = (i * batch) % (n - batch + 1)
        block = {k: v[start : start + batch] for k, v in rows.items()}
        if decode is None:
            decoded = decode_pairs(block)
        else:
            decoded = {
                "frame_t": np.stack([decode(b) for b in block["frame_t"]]),
                "frame_tk": np.stack([decode(b) for b in block["frame_tk"]]),
                "class_id": block["class_id"].astype(np.int64),
            }
        drawn = {k: v[rng.permutation(batch)] for k, v in decoded.items()}  # conla.train.data._sample
        for key in ("frame_t", "frame_tk"):
            t = torch.from_numpy(drawn[key])
            if pin:
                t = t.pin_memory()
        return batch

    return step


def stage2_step(rows: dict[str, np.ndarray], batch: int):
    """One micro-batch of the stage-2 input path: decode one frame a row, tokenize and pad the prompts."""
    import torch
    from transformers import ByT5Tokenizer

    from conla.data.frames import decode_column

    tokenizer = ByT5Tokenizer()
    head, tail = [1] + [2] * 576, [3] * 4  # BOS, the 7B's 576 image tokens; the query slots
    n = len(rows["class_id"])

    def step(i: int) -> int:
        start = (i * batch) % (n - batch + 1)
        frames = decode_column(rows, "frame_t", range(start, start + batch))
        ids = [
            head + tokenizer(f"In: What action should the robot take to {t}?\nOut:")["input_ids"] + tail
            for t in (INSTRUCTIONS[(start + j) % len(INSTRUCTIONS)] for j in range(batch))
        ]
        length = max(len(r) for r in ids)
        input_ids = torch.zeros((batch, length), dtype=torch.long)
        for j, r in enumerate(ids):
            input_ids[j, length - len(r) :] = torch.tensor(r)
        torch.from_numpy(frames)
        return batch

    return step


def optional_decoders() -> dict[str, Callable[[bytes], np.ndarray]]:
    """Other ways to decode a JPEG: OpenCV through BGR (as decode_frame did before OpenCV 4.10's
    straight-to-RGB flag), and the decoders installed here (``pip install simplejpeg``)."""
    found: dict[str, Callable[[bytes], np.ndarray]] = {
        "OpenCV to BGR, then to RGB (before)": lambda b: cv2.cvtColor(
            cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
        ),
    }
    try:
        import simplejpeg

        found["simplejpeg"] = lambda b: simplejpeg.decode_jpeg(b, colorspace="RGB")
        found["simplejpeg, fast DCT and upsampling"] = lambda b: simplejpeg.decode_jpeg(
            b, colorspace="RGB", fastdct=True, fastupsample=True
        )
    except ImportError:
        pass
    return found


def demand() -> dict[str, float]:
    from benchmarks.flops import lam_step_flops
    from conla.models.lam import lam_config

    peak = PEAK_TFLOPS * 1e12 * MFU
    per_pair = lam_step_flops(lam_config("paper"), 96) / 96
    return {
        "stage1_step_gflop_per_pair": per_pair / 1e9,
        "stage1_samples_per_s": peak / per_pair,
        "stage2_samples_per_s": peak / (6 * STAGE2_PARAMS * STAGE2_TOKENS),
    }


def run(seconds: float, batch: int) -> dict:
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    need = demand()
    results = []
    sources = []

    def add(stage: str, what: str, rows: dict, step) -> None:
        per_core, wall = rate(step, seconds)
        want = need[f"{stage}_samples_per_s"]
        size = float(np.mean([len(b) for b in rows["frame_t"]])) / 1024
        results.append(
            {
                "stage": stage,
                "frames": which,
                "path": what,
                "kib_per_frame": size,
                "samples_per_s_per_core": per_core,
                "samples_per_s_wall": wall,
                "cores_per_gpu": want / per_core,
            }
        )
        print(
            f"{stage} {which:<6} {what:<44} {size:6.1f} KiB a frame  {per_core:7.1f} samples/s a core "
            f"({wall:7.1f} of wall time)  {want / per_core:5.2f} cores per H100",
            flush=True,
        )

    for which in ("SSv2", "Bridge"):
        frames256, source = source_frames(256, which)
        sources.append(source)
        for quality in (95, 90, 75):
            rows = stored(frames256, "jpeg", quality)
            add("stage1", f"JPEG q{quality}, OpenCV (decode_pairs)", rows, stage1_step(rows, batch))
            if quality == 95:
                for name, fn in optional_decoders().items():
                    add("stage1", f"JPEG q{quality}, {name}", rows, stage1_step(rows, batch, fn))
        rows = stored(frames256, "raw")
        add("stage1", "raw uint8 (decode_pairs)", rows, stage1_step(rows, batch))
        rows = stored(source_frames(336, which)[0], "jpeg", 95)
        add("stage2", "JPEG q95 336 px, OpenCV, ByT5 prompt", rows, stage2_step(rows, batch))
    return {"demand": need, "source": "; ".join(sources), "batch": batch, "seconds": seconds, "rows": results}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=3.0, help="timed seconds per path")
    parser.add_argument("--batch", type=int, default=12, help="micro-batch (the paper's 96 over 8 GPUs)")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    args = parser.parse_args()
    result = run(args.seconds, args.batch)
    d = result["demand"]
    print(
        f"\ndemand of one H100 at {MFU:.0%} MFU of {PEAK_TFLOPS} TFLOP/s: stage 1 paper preset "
        f"{d['stage1_samples_per_s']:.0f} pairs/s ({d['stage1_step_gflop_per_pair']:.0f} GFLOP a pair a step), "
        f"stage 2 7B {d['stage2_samples_per_s']:.1f} samples/s; frames: {result['source']}"
    )
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
