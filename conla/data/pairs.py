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
"""

from __future__ import annotations

import hashlib
from typing import Any, Literal

import numpy as np

from conla.data.config import DecodeConfig, PairsConfig
from conla.data.frames import encode_frame
from conla.data.video import DecodeError, OpenCVSource, open_source


class ShortClipError(ValueError):
    pass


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
    from conla.data.readers.bridge import load_actions

    path, kind = clip["path"], clip["kind"]
    source = open_source(path, kind, decode.backend, decode.fallback, pairs.size, decode.max_pixels)
    if source.num_frames == 0:
        raise DecodeError("the clip has no frames")
    k = effective_interval(
        source.num_frames, pairs.interval_for(dataset_format), pairs.short_clips, pairs.min_interval
    )
    starts = pair_starts(
        source.num_frames, k, pairs.per_clip, pairs.sampling, stable_seed(pairs.seed, clip["clip_id"])
    )
    actions = load_actions(clip["actions_path"], source.num_frames) if clip.get("actions_path") else None

    indices = sorted(set(starts) | {t + k for t in starts})
    try:
        frames = source.get(indices, pairs.size)
    except DecodeError as first:
        if not (decode.fallback and kind == "video" and not isinstance(source, OpenCVSource)):
            raise
        try:
            frames = OpenCVSource(path).get(indices, pairs.size)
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
                "source": path,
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
                "action": None if actions is None else actions[t].tolist(),
                "motion_path": clip.get("motion_path"),
            }
        )
    return rows
