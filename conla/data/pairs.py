"""Sampling frame pairs ``(O_t, O_{t+k})`` from a clip, and turning one clip into pair rows.

Short clips (the documented rule): a clip of ``n`` frames has a pair at interval ``k`` only when
``n > k``. With ``pairs.short_clips=reject`` (default) a shorter clip becomes a reject row saying how
many frames it has and how many it needs; with ``shrink`` it is paired at the largest interval it
allows, ``n - 1``, as long as that is at least ``pairs.min_interval``, and the interval used is stored
in the row.

How many pairs a clip gives: ``pairs.per_clip`` starts (evenly spaced or seeded-random), or with
``per_clip: all`` every start ``t`` with ``t + k < n``, i.e. ``n - k`` pairs. Either way each frame a
clip's pairs need is decoded once and encoded once, though with "all" a frame can end one pair and
start another (every frame from k to n - k - 1 does, e.g. Bridge trajectories at k = 5).

Segments (manifest rows with ``start`` / ``end``): the clip is the frames ``[first, stop)`` of its
video (:func:`segment_frames`), ``n`` counts those frames, and pairs are drawn only inside them. The
rows' ``index_t`` / ``index_tk`` are frame indices in the source video and ``num_frames`` is the
video's frame count, so a pair can be found in its source; only the segment's frames are decoded.
A segment that ends after its video is a :class:`SegmentError` (a reject row), with both in seconds.
A LeRobot episode is such a segment, with one action per frame of it (``frame_actions``): a pair's
``action`` is its frame ``t``'s, and an episode whose data rows do not match its segment's frame count
is a SegmentError too.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
from typing import Any, Literal

import numpy as np

from conla.data.config import DecodeConfig, PairsConfig
from conla.data.frames import encode_frame
from conla.data.video import DecodeError, OpenCVSource, local_video, open_source


class ShortClipError(ValueError):
    pass


class SegmentError(ValueError):
    """A manifest segment does not fit its video; the message gives both, in the segment's unit."""


def _seconds(x: float) -> str:
    """12 -> "12.0", 10.4 -> "10.4", 10.4104 -> "10.41" (at most 3 decimals)."""
    shown = f"{x:.3f}".rstrip("0")
    return shown + "0" if shown.endswith(".") else shown


def segment_frames(
    start: float | None, end: float | None, unit: str, num_frames: int, fps: float | None
) -> tuple[int, int]:
    """The frames ``[first, stop)`` of a segment ``[start, end)`` of a video of ``num_frames``.

    In seconds, frame i is at i / fps: the segment holds the frames with start <= i / fps < end,
    where a time within a 20th of a frame of a frame's time counts as that frame's (2.667 s at 12
    fps is frame 32: timestamps are written to the millisecond). A segment that ends (or, without an
    end, starts) after the video is a SegmentError.
    """
    if unit == "frames":
        first, stop = int(start or 0), num_frames if end is None else int(end)
        if stop > num_frames or first >= num_frames:
            shown = f"{first}-{'end' if end is None else stop}"
            what = "ends" if end is not None else "starts"
            raise SegmentError(f"segment {shown} frames {what} after the video's {num_frames} frames")
        return first, stop
    if not fps or fps <= 0:
        raise SegmentError(
            "the video gives no frame rate, so a segment in seconds cannot be placed; give it in frames "
            "(dataset.segment_unit=frames)"
        )
    eps = 0.05
    first = math.ceil((start or 0) * fps - eps)
    stop = num_frames if end is None else math.ceil(end * fps - eps)
    if stop > num_frames or first >= num_frames:
        shown = f"{_seconds(start or 0)}-{'end' if end is None else _seconds(end)}"
        what = "ends" if end is not None else "starts"
        raise SegmentError(
            f"segment {shown} s {what} after the video's {_seconds(num_frames / fps)} s "
            f"({num_frames} frames at {fps:g} fps)"
        )
    return first, stop


def segment_actions(frame_actions: list, first: int, n: int, num_frames: int) -> np.ndarray:
    """Per-frame actions of a segment ``[first, first + n)`` laid at their frames of the video (rows
    before ``first`` are NaN and never read); a SegmentError when their count is not ``n``."""
    if len(frame_actions) != n:
        raise SegmentError(
            f"the episode has {len(frame_actions)} frames in its data but its video segment holds {n}"
        )
    actions = np.full((num_frames, len(frame_actions[0])), np.nan)
    actions[first : first + n] = np.asarray(frame_actions, dtype=np.float64)
    return actions


def effective_interval(num_frames: int, interval: int, rule: str = "reject", min_interval: int = 1) -> int:
    """The interval to pair this clip at, or ShortClipError with the reason."""
    if num_frames > interval:
        return interval
    if rule == "shrink" and num_frames - 1 >= min_interval:
        return num_frames - 1
    need = interval + 1 if rule == "reject" else min_interval + 1
    raise ShortClipError(f"clip has {num_frames} frames, needs at least {need} for frame interval {interval}")


def stable_seed(*parts: object) -> int:
    digest = hashlib.blake2b("\x1f".join(map(str, parts)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


def pair_starts(
    num_frames: int,
    interval: int,
    per_clip: int | Literal["all"],
    sampling: str = "uniform",
    seed: int = 0,
) -> list[int]:
    """Start indices ``t`` (unique, sorted) with ``t + interval < num_frames``.

    "all": every such start (``num_frames - interval`` of them); a number: uniform, evenly spaced
    from the first to the last valid start, or random, a seeded sample.
    """
    last = num_frames - 1 - interval
    if last < 0:
        return []
    if per_clip == "all" or per_clip >= last + 1:
        return list(range(last + 1))
    if sampling == "random":
        rng = np.random.default_rng(seed)
        return sorted(int(t) for t in rng.choice(last + 1, size=per_clip, replace=False))
    if per_clip == 1:
        return [last // 2]
    return sorted({round(i * last / (per_clip - 1)) for i in range(per_clip)})


def clip_to_pairs(
    clip: dict[str, Any], dataset_format: str, pairs: PairsConfig, decode: DecodeConfig
) -> list[dict[str, Any]]:
    """Decode the frames one clip's pairs need and return the pair rows.

    Raises DecodeError / ShortClipError / ValueError with a precise reason; the caller turns it
    into a reject row.
    """
    kind = clip["kind"]
    with local_video(clip["path"]) if kind == "video" else contextlib.nullcontext(clip["path"]) as path:
        return _clip_to_pairs(clip, path, dataset_format, pairs, decode)


def _clip_to_pairs(
    clip: dict[str, Any], path: str, dataset_format: str, pairs: PairsConfig, decode: DecodeConfig
) -> list[dict[str, Any]]:
    """:func:`clip_to_pairs` with the clip's video at the local ``path``."""
    from conla.data.readers.bridge import load_actions

    kind = clip["kind"]
    segmented = clip.get("start") is not None or clip.get("end") is not None
    source = open_source(
        path, kind, decode.backend, decode.fallback, pairs.size, decode.max_pixels, not segmented
    )
    if source.num_frames == 0:
        raise DecodeError("the clip has no frames")
    first, stop = 0, source.num_frames
    if segmented:
        unit = clip.get("segment_unit") or "seconds"
        first, stop = segment_frames(clip.get("start"), clip.get("end"), unit, source.num_frames, source.fps)
    n = stop - first
    per_frame = None  # a LeRobot episode's actions, one per frame of its segment
    if clip.get("frame_actions") is not None:
        per_frame = segment_actions(clip["frame_actions"], first, n, source.num_frames)
    k = effective_interval(n, pairs.interval_for(dataset_format), pairs.short_clips, pairs.min_interval)
    local = pair_starts(n, k, pairs.per_clip, pairs.sampling, stable_seed(pairs.seed, clip["clip_id"]))
    starts = [first + t for t in local]
    actions = load_actions(clip["actions_path"], source.num_frames) if clip.get("actions_path") else per_frame
    row_action = clip.get("action")  # a manifest row's one action, for each of its pairs

    indices = sorted(set(starts) | {t + k for t in starts})
    try:
        frames = source.get(indices, pairs.size)
    except DecodeError as first:
        if not (decode.fallback and kind == "video" and not isinstance(source, OpenCVSource)):
            raise
        try:
            frames = OpenCVSource(path, exact_count=not segmented).get(indices, pairs.size)
        except DecodeError as second:
            raise DecodeError(f"{first}; OpenCV fallback: {second}") from None
    # Encode each frame once: with per_clip=all a frame can be in two pairs (as O_{t+k}, then as O_t).
    encoded = {
        i: encode_frame(f, pairs.frame_format, pairs.jpeg_quality)
        for i, f in zip(indices, frames, strict=True)
    }
    del frames

    rows = []
    for n, t in enumerate(starts):
        rows.append(
            {
                "clip_id": clip["clip_id"],
                "dataset": clip["dataset"],
                "source": clip["path"],
                "pair_index": n,
                "index_t": t,
                "index_tk": t + k,
                "interval": k,
                "num_frames": source.num_frames,
                "frame_t": encoded[t],
                "frame_tk": encoded[t + k],
                "height": pairs.size,
                "width": pairs.size,
                "encoding": pairs.frame_format,
                "class_id": clip["class_id"],
                "class_name": clip["class_name"],
                "instruction": clip["instruction"],
                "action": actions[t].tolist() if actions is not None else row_action,
                "motion_path": clip.get("motion_path"),
            }
        )
    return rows
