"""The true motion of a sample pair, and the motion an image pair shows, measured by locating the object.

The synthetic sample (:mod:`conla.data.sample`) records each clip's ground truth in a ``motion.json``
(the pairs' ``motion_path``): the direction, the object's colour, its centre in image pixels per frame
(``object_xy_image``) and its scale per frame. Prepared frames are the video frames resized to an exact
square, so a recorded position maps to the prepared frame by ``size / width`` and ``size / height``.

Locating the object (the choice the transplant test rests on): pixels whose colour, divided by the
frame's illumination gain, lies within :data:`COLOUR_TOLERANCE` (RGB distance on 0-255) of the object's
recorded colour, and their centroid and count. The object colours are saturated and differ from the
muted backgrounds, the skin-coloured hand, the grey gripper and the distractors' colours, so the mask
is the object. Both frames of a pair are thresholded with the gain at ``t`` (the gain of a predicted
frame is unknown). On the sample's own frames (64 px) this puts the centroid within about 1 px of the
recorded centre, and :func:`classify_motion` recovers the recorded direction of every SSv2-layout pair
(k = 30) and of 97% of Bridge-layout pairs (k = 5, small motions); ``reconstruction.locator`` in the
report measures it again on the evaluated data. The tolerance is looser than the true frames need
(60 gives 100% / 99%) because an MSE-trained decoder blurs the object into the background: on a
briefly trained debug model, 80 found the object in twice as many reconstructions as 60, and every
direction it then reported was right (the misses are ``lost``, not wrong directions).

:func:`classify_motion` turns (before, after) into a direction: the translation of the centroid in
units of the object's size, ``|d| / sqrt(area)``, against the change of its linear size,
``sqrt(area ratio) - 1`` (toward the camera grows the object, away shrinks it, at a fixed position);
the scale change wins when it is larger than a third of the translation (:data:`SCALE_WEIGHT`).
Below :data:`STILL` on both it is ``still``; an object not found in the second frame is ``lost``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from conla import storage
from conla.data.scene import DIRECTIONS

COLOUR_TOLERANCE = 80.0
SCALE_WEIGHT = 3.0
STILL = 0.1  # object sizes (translation) and 1/SCALE_WEIGHT of it in relative size change
MIN_PIXELS = 3
OUTCOMES = (*DIRECTIONS, "still", "lost")


@dataclass(frozen=True)
class Blob:
    """Where the object is in one frame: centroid (x, y) in pixels and area in pixels."""

    x: float
    y: float
    area: int


@dataclass(frozen=True)
class TrueMotion:
    """The recorded motion of one pair, in prepared-frame pixels."""

    direction: str
    dx: float
    dy: float
    scale_ratio: float  # object size at t+k / at t
    rgb: tuple[float, float, float]  # the object's colour
    gain: float  # illumination gain at t

    def vector(self) -> list[float]:
        """The regression target of the motion probe: (dx, dy, log scale ratio)."""
        return [self.dx, self.dy, math.log(self.scale_ratio)]


@lru_cache(maxsize=4096)
def read_motion(path: str) -> dict[str, Any] | None:
    """The parsed ``motion.json`` at ``path``, a local path or an object-store URI (cached: a clip's
    pairs share one), None when it is missing or unreadable (a store that keeps refusing raises
    :class:`conla.storage.StoreUnavailable`)."""
    try:
        return json.loads(storage.read_text(path))
    except (OSError, ValueError):
        return None


def true_motion(motion_path: str | None, index_t: int, index_tk: int, size: int) -> TrueMotion | None:
    """The recorded motion between frames ``index_t`` and ``index_tk`` at prepared size ``size``, or None
    when the pair has no (readable) ``motion.json``."""
    if not motion_path:
        return None
    m = read_motion(str(motion_path))
    if m is None or "object_xy_image" not in m:
        return None
    xy = m["object_xy_image"]
    if not (0 <= index_t < len(xy) and 0 <= index_tk < len(xy)):
        return None
    sx, sy = size / m["width"], size / m["height"]
    scale = m["object_scale"]
    bgr = m["object"]["bgr"]
    return TrueMotion(
        direction=m["direction"],
        dx=(xy[index_tk][0] - xy[index_t][0]) * sx,
        dy=(xy[index_tk][1] - xy[index_t][1]) * sy,
        scale_ratio=scale[index_tk] / scale[index_t],
        rgb=(float(bgr[2]), float(bgr[1]), float(bgr[0])),
        gain=float(m["illumination"][index_t]),
    )


def locate(frame: np.ndarray, rgb: tuple[float, float, float], gain: float = 1.0) -> Blob | None:
    """The object of colour ``rgb`` in ``frame`` (H, W, 3) uint8 RGB, or (3, H, W) float in [0, 1]."""
    f = np.asarray(frame, dtype=np.float64)
    if f.ndim == 3 and f.shape[0] == 3 and f.shape[-1] != 3:
        f = f.transpose(1, 2, 0)
    if np.issubdtype(np.asarray(frame).dtype, np.floating):
        f = f * 255.0
    mask = np.linalg.norm(f / max(gain, 1e-6) - np.asarray(rgb), axis=-1) < COLOUR_TOLERANCE
    area = int(mask.sum())
    if area < MIN_PIXELS:
        return None
    yy, xx = np.nonzero(mask)
    return Blob(float(xx.mean()), float(yy.mean()), area)


def classify_motion(before: Blob | None, after: Blob | None) -> str:
    """One of :data:`OUTCOMES`: the direction the object moved from ``before`` to ``after``."""
    if before is None or after is None or after.area < max(MIN_PIXELS, 0.2 * before.area):
        return "lost"
    dx, dy = after.x - before.x, after.y - before.y
    translation = math.hypot(dx, dy) / math.sqrt(before.area)
    growth = math.sqrt(after.area / before.area) - 1.0
    if translation < STILL and SCALE_WEIGHT * abs(growth) < STILL:
        return "still"
    if SCALE_WEIGHT * abs(growth) > translation:
        return "toward" if growth > 0 else "away"
    if abs(dx) >= abs(dy):
        return "right" if dx > 0 else "left"
    return "down" if dy > 0 else "up"


def measured_direction(o_t: np.ndarray, o_next: np.ndarray, motion: TrueMotion) -> str:
    """The direction the object of ``motion``'s scene moves from ``o_t`` to ``o_next``."""
    return classify_motion(locate(o_t, motion.rgb, motion.gain), locate(o_next, motion.rgb, motion.gain))


def agreement(predicted: list[str], truth: list[str]) -> dict[str, Any]:
    """How often ``predicted`` equals ``truth``, and the chance levels: 1 / number of directions, and
    the agreement two independent labellings with these marginals would have."""
    n = len(truth)
    if n == 0:
        return {"n": 0, "accuracy": None, "chance_uniform": None, "chance_marginal": None}
    pred, true = np.asarray(predicted), np.asarray(truth)
    marginal = sum((pred == d).mean() * (true == d).mean() for d in set(truth))
    return {
        "n": n,
        "accuracy": float((pred == true).mean()),
        "chance_uniform": 1.0 / len(DIRECTIONS),
        "chance_marginal": float(marginal),
        "lost": float((pred == "lost").mean()),
        "still": float((pred == "still").mean()),
    }
