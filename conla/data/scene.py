"""The synthetic scenes of the sample data: a hand (SSv2) or a gripper (Bridge) moving an object in one
known direction among distractors, drawn with numpy + cv2, deterministic from the generator it is given.
:func:`conla.data.sample.generate_sample` writes these scenes into the real dataset layouts; the axis
convention of the recorded motion is in that module's docstring.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

DIRECTIONS = ("left", "right", "up", "down", "toward", "away")
UNIT_VECTORS = {
    "left": (-1.0, 0.0, 0.0),
    "right": (1.0, 0.0, 0.0),
    "up": (0.0, 0.0, 1.0),
    "down": (0.0, 0.0, -1.0),
    "toward": (0.0, -1.0, 0.0),
    "away": (0.0, 1.0, 0.0),
}
AXES = "x = image right, y = away from the camera (depth), z = up; pixel coordinates: x right, y down"

# Saturated object colours (BGR), far from the muted backgrounds and from skin; distractors use the others.
COLOURS = {
    "red": (40, 40, 210),
    "green": (50, 170, 40),
    "blue": (200, 80, 30),
    "yellow": (30, 210, 230),
    "purple": (170, 30, 160),
    "cyan": (210, 200, 30),
}
NOUNS = {"rect": ("box", "block", "book"), "circle": ("ball", "cup", "lid")}

_SHIFT = 4  # cv2 sub-pixel drawing: coordinates in 1/16 px
_F = 1 << _SHIFT


def _pt(x: float, y: float) -> tuple[int, int]:
    return (round(x * _F), round(y * _F))


def _r(values: Any, nd: int = 3) -> Any:
    """Round floats (also in nested lists and arrays) for compact, deterministic JSON."""
    if isinstance(values, np.ndarray):
        values = values.tolist()
    if isinstance(values, (list, tuple)):
        return [_r(v, nd) for v in values]
    return round(float(values), nd)


# The motion.json keys that each half of a scene's random choices decides alone (``hand_xy`` and
# ``object_xy_image`` depend on both: the hand touches the object's edge, the shake moves the image).
SCENE_FIELDS = ("object", "background", "illumination", "shake_xy", "distractors")
MOTION_FIELDS = ("direction", "unit_vector", "displacement_px", "scale_ratio", "object_xy", "object_scale")


class Scene:
    """One clip: every random choice is made in ``__init__``; ``frame(t)`` draws frame ``t``.

    The choices come in two halves, each from its own generator, so that one half can be held while the
    other changes (the counterfactual sets of :mod:`conla.data.counterfactual`):

    - the scene, from ``rng``: the object's colour, shape and size, the skin (hand) or grey (gripper),
      the background texture, tint and drift, the illumination, the camera shake, the distractors and
      their motion;
    - the motion, from ``motion_rng`` (with ``direction``): the object's start offsets, the span of the
      move (the growth for toward / away) and the hand tremor.

    Without ``motion_rng`` both halves come from ``rng``, in the order the sample has always drawn
    them (the object, the motion, the rest of the scene), so :func:`conla.data.sample.generate_sample`
    writes the same clips as before the split.

    ``hide_cues`` draws scenes whose first frame does not tell the motion (docs/ablation.md, "What in
    O_t gives the motion away"). By default every path is centred on the frame, so where the object
    starts says which way it goes, and toward / away start at another size. With ``hide_cues`` (each
    draw after the default ones): the object's base size is scaled by 0.7-1.6 (scene), each path of
    0.2 of the frame is centred at random where it fits (motion; toward / away: the centre anywhere in
    the middle 40 %), and half of the left / right / up / down hands pull the object from its leading
    side instead of pushing it (motion; :attr:`pulls`).

    ``constant_light`` holds the illumination gain at 1 in every frame (no ramp, no flicker), with every
    other draw unchanged: a diagnosis of what the latent codes follow (docs/ablation.md, "What the 4
    codes hold"), not a change of the study's data.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        direction: str,
        size: tuple[int, int],
        frames: int,
        agent: str,
        motion_rng: np.random.Generator | None = None,
        hide_cues: bool = False,
        constant_light: bool = False,
    ) -> None:
        w, h = size
        self.w, self.h, self.n, self.direction, self.agent = w, h, frames, direction, agent
        self.hide_cues, self.pulls, self.constant_light = hide_cues, False, constant_light
        self.margin = max(1, round(0.02 * max(w, h)))
        self._draw_object(rng)
        self._draw_motion(rng if motion_rng is None else motion_rng)
        self._draw_surroundings(rng)
        self.agent_xy = self._agent_positions()

    def _draw_object(self, rng: np.random.Generator) -> None:
        """Scene: the moved object's colour, shape and size."""
        w, h = self.w, self.h
        self.colour_name = str(rng.choice(list(COLOURS)))
        self.bgr = COLOURS[self.colour_name]
        self.shape = str(rng.choice(["rect", "circle"]))
        self.noun = str(rng.choice(NOUNS[self.shape]))
        self.s0 = s0 = 0.09 * min(w, h) * rng.uniform(0.9, 1.15)
        aspect = rng.uniform(1.0, 1.4) if self.shape == "rect" else 1.0
        self.half = (s0 * aspect, s0 / aspect) if rng.random() < 0.5 else (s0 / aspect, s0 * aspect)
        if self.hide_cues:
            k = rng.uniform(0.7, 1.6)
            self.half = (self.half[0] * k, self.half[1] * k)

    def _draw_motion(self, rng: np.random.Generator) -> None:
        """Motion: the object's trajectory in scene pixels (before shake) and scale, and the push."""
        w, h, frames, direction = self.w, self.h, self.n, self.direction
        lin = np.linspace(0.0, 1.0, frames)
        progress = 0.5 * lin + 0.5 * lin * lin * (3 - 2 * lin)  # smooth, strictly increasing
        x = np.full(frames, w * rng.uniform(0.42, 0.58))
        y = np.full(frames, h * rng.uniform(0.42, 0.58))
        scale = np.ones(frames)
        span = rng.uniform(0.35, 0.45)
        sign = -1.0 if direction in ("left", "up", "away") else 1.0
        if direction in ("left", "right"):
            x = w / 2 + w * rng.uniform(-0.04, 0.04) + sign * span * w * (progress - 0.5)
        elif direction in ("up", "down"):
            y = h / 2 + h * rng.uniform(-0.04, 0.04) + sign * span * h * (progress - 0.5)
        big = rng.uniform(1.6, 1.9)
        if direction == "toward":
            scale = 1.0 + (big - 1.0) * progress
        elif direction == "away":
            scale = big - (big - 1.0) * progress

        # Small hand tremor on the axes that do not carry the motion (the motion axis stays monotonic).
        def tremor() -> np.ndarray:
            return np.cumsum(rng.normal(0.0, 0.12, frames)).clip(-1.5, 1.5)

        if direction not in ("left", "right"):
            x = x + tremor()
        if direction not in ("up", "down"):
            y = y + tremor()
        self.x, self.y, self.scale = x, y, scale

        # The agent touches the object on the side opposite to the push (toward/away: holds it from below).
        push = {"left": (-1, 0), "right": (1, 0), "up": (0, -1), "down": (0, 1)}.get(direction, (0, -1))
        self.push = np.array(push, dtype=float)
        if self.hide_cues:
            self._hide_start(rng, progress, sign)

    def _hide_start(
        self, rng: np.random.Generator, progress: np.ndarray, sign: float, span: float = 0.2
    ) -> None:
        """Motion, with ``hide_cues``: a path of ``span`` of the frame centred at random, and a pull (the
        hand on the leading side, fingers towards the object) for half of the lateral and vertical moves."""
        w, h, direction = self.w, self.h, self.direction
        edge = 0.08 + span / 2
        if direction in ("left", "right"):
            self.x = w * rng.uniform(edge, 1 - edge) + sign * span * w * (progress - 0.5)
        elif direction in ("up", "down"):
            self.y = h * rng.uniform(edge, 1 - edge) + sign * span * h * (progress - 0.5)
        else:
            self.x = self.x - w / 2 + w * rng.uniform(0.3, 0.7)
            self.y = self.y - h / 2 + h * rng.uniform(0.3, 0.7)
        if direction in ("left", "right", "up", "down") and rng.random() < 0.5:
            self.push, self.pulls = -self.push, True

    def _draw_surroundings(self, rng: np.random.Generator) -> None:
        """Scene: the agent's colour, the background, illumination, camera shake and the distractors."""
        w, h, frames, m, s0 = self.w, self.h, self.n, self.margin, self.s0
        lin = np.linspace(0.0, 1.0, frames)
        self.skin = tuple(int(c + rng.integers(-15, 16)) for c in (120, 160, 210))
        self.grey = int(rng.integers(50, 90))

        # Background texture on a canvas large enough for shake and drift.
        drift_speed = rng.uniform(0.1, 0.35)
        angle = rng.uniform(0, 2 * math.pi)
        self.drift = (drift_speed * math.cos(angle), drift_speed * math.sin(angle))
        pad = math.ceil(drift_speed * (frames - 1)) + 1
        self.bg_kind = str(rng.choice(["noise", "stripes", "checker"]))
        self.bg = self._texture(rng, h + 2 * m + pad, w + 2 * m + pad)
        self.bg_off = [
            (
                round(pad / 2 + self.drift[0] * (t - (frames - 1) / 2)),
                round(pad / 2 + self.drift[1] * (t - (frames - 1) / 2)),
            )
            for t in range(frames)
        ]
        tint0, tint1 = rng.uniform(-15, 15, 3), rng.uniform(-15, 15, 3)
        self.tint = [np.round(tint0 + (tint1 - tint0) * f).astype(np.int16) for f in lin]

        # Illumination ramp + flicker, and camera shake.
        g0, g1 = rng.uniform(0.8, 1.2, 2)
        flicker, period, phase = rng.uniform(0.0, 0.04), rng.uniform(3, 8), rng.uniform(0, 2 * math.pi)
        t_idx = np.arange(frames)
        self.gain = g0 + (g1 - g0) * lin + flicker * np.sin(2 * math.pi * t_idx / period + phase)
        if self.constant_light:  # drawn all the same, so every other draw of the scene is unchanged
            self.gain = np.ones(frames)
        self.shake = rng.integers(-m, m + 1, (frames, 2))

        # One or two distractor shapes of other colours, bouncing around on their own.
        others = [c for c in COLOURS if c != self.colour_name]
        self.distractors = []
        for _ in range(int(rng.integers(1, 3))):
            d_shape = str(rng.choice(["rect", "circle", "triangle"]))
            radius = s0 * rng.uniform(0.5, 0.9)
            speed, ang = rng.uniform(0.4, 1.5), rng.uniform(0, 2 * math.pi)
            px = _bounce(rng.uniform(0, w) + speed * math.cos(ang) * t_idx, radius, w - radius)
            py = _bounce(rng.uniform(0, h) + speed * math.sin(ang) * t_idx, radius, h - radius)
            colour = COLOURS[str(rng.choice(others))]
            self.distractors.append({"shape": d_shape, "bgr": colour, "r": radius, "x": px, "y": py})

    @property
    def name(self) -> str:
        return f"{self.colour_name} {self.noun}"

    def _extent(self, t: int) -> float:
        """Distance from the object centre to its edge along the push axis."""
        return (abs(self.push[0]) * self.half[0] + abs(self.push[1]) * self.half[1]) * self.scale[t]

    def _agent_positions(self) -> np.ndarray:
        s0 = max(self.half)
        out = []
        for t in range(self.n):
            c = np.array([self.x[t], self.y[t]])
            sc = self.scale[t]
            if self.agent == "hand":  # palm centre behind the fingertips that touch the object's edge
                out.append(c - self.push * (self._extent(t) + (0.8 + 0.6) * s0 * sc))
            else:  # gripper wrist above the object
                out.append(c - np.array([0.0, self.half[1] * sc + 0.5 * s0 * sc]))
        return np.array(out)

    def _texture(self, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
        base = rng.uniform(90, 170) + rng.uniform(-12, 12, 3)  # muted: little chroma
        amp = rng.uniform(18, 32)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        if self.bg_kind == "noise":
            grid = (h // 10 + 2, w // 10 + 2)
            small = rng.uniform(-1, 1, (*grid, 1)) + 0.3 * rng.uniform(-1, 1, (*grid, 3))
            small = small.astype(np.float32)
            tex = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        elif self.bg_kind == "stripes":
            th, period = rng.uniform(0, math.pi), rng.uniform(8, 20)
            wave = np.sin(2 * math.pi * (xx * math.cos(th) + yy * math.sin(th)) / period)
            tex = wave[..., None] * rng.uniform(0.4, 1.0, 3).astype(np.float32)
        else:
            cell = int(rng.integers(8, 17))
            check = (((xx // cell) + (yy // cell)) % 2) * 2 - 1
            tex = cv2.GaussianBlur(check, (3, 3), 0)[..., None] * rng.uniform(0.4, 1.0, 3).astype(np.float32)
        return np.clip(base + amp * tex, 0, 255).astype(np.uint8)

    def frame(self, t: int) -> np.ndarray:
        """Frame ``t`` as a BGR uint8 image of shape (h, w, 3)."""
        m, w, h = self.margin, self.w, self.h
        ox, oy = self.bg_off[t]
        canvas = self.bg[oy : oy + h + 2 * m, ox : ox + w + 2 * m].astype(np.int16) + self.tint[t]
        canvas = np.ascontiguousarray(np.clip(canvas, 0, 255).astype(np.uint8))
        for d in self.distractors:
            _draw_shape(canvas, d["shape"], d["x"][t] + m, d["y"][t] + m, (d["r"], d["r"]), d["bgr"])
        cx, cy = self.x[t] + m, self.y[t] + m
        ax, ay = self.agent_xy[t] + m
        if self.agent == "hand":
            self._draw_hand(canvas, t, ax, ay)
        else:
            self._draw_gripper(canvas, t, cx, cy, ax, ay)
        sc = self.scale[t]
        _draw_shape(canvas, self.shape, cx, cy, (self.half[0] * sc, self.half[1] * sc), self.bgr)
        sx, sy = self.shake[t]
        crop = np.ascontiguousarray(canvas[m - sy : m - sy + h, m - sx : m - sx + w])
        return cv2.convertScaleAbs(crop, alpha=float(self.gain[t]))

    def _draw_hand(self, img: np.ndarray, t: int, ax: float, ay: float) -> None:
        s = max(self.half) * self.scale[t]
        d = self.push
        perp = np.array([-d[1], d[0]])
        ang = math.degrees(math.atan2(d[1], d[0]))
        darker = tuple(int(c * 0.85) for c in self.skin)
        arm_end = np.array([ax, ay]) - d * 6 * s
        cv2.line(img, _pt(ax, ay), _pt(*arm_end), darker, max(1, round(1.3 * s)), cv2.LINE_AA, _SHIFT)
        cv2.ellipse(img, _pt(ax, ay), _pt(0.7 * s, 0.8 * s), ang, 0, 360, self.skin, -1, cv2.LINE_AA, _SHIFT)
        for k in (-1.5, -0.5, 0.5, 1.5):  # four fingers reaching the object's edge
            f = np.array([ax, ay]) + d * (0.6 + 0.4) * s + perp * k * 0.38 * s
            cv2.ellipse(
                img, _pt(*f), _pt(0.45 * s, 0.17 * s), ang, 0, 360, self.skin, -1, cv2.LINE_AA, _SHIFT
            )
        thumb = np.array([ax, ay]) + d * 0.2 * s + perp * 0.85 * s
        cv2.ellipse(
            img, _pt(*thumb), _pt(0.35 * s, 0.17 * s), ang + 40, 0, 360, darker, -1, cv2.LINE_AA, _SHIFT
        )

    def _draw_gripper(self, img: np.ndarray, t: int, cx: float, cy: float, ax: float, ay: float) -> None:
        sc = self.scale[t]
        s = max(self.half) * sc
        g = self.grey
        opened = 0.35 * s if t in (0, self.n - 1) else 0.0
        cv2.line(
            img, _pt(ax, ay), _pt(ax, -10.0), (g, g, g + 10), max(1, round(0.6 * s)), cv2.LINE_AA, _SHIFT
        )
        top = ay - 0.2 * s
        cv2.rectangle(
            img,
            _pt(cx - 1.4 * s - opened, top),
            _pt(cx + 1.4 * s + opened, ay + 0.2 * s),
            (g + 30, g + 30, g + 40),
            -1,
            cv2.LINE_AA,
            _SHIFT,
        )
        for side in (-1, 1):
            fx = cx + side * (self.half[0] * sc + 0.15 * s + opened)
            cv2.rectangle(
                img,
                _pt(fx - 0.15 * s, ay),
                _pt(fx + 0.15 * s, cy + 0.3 * s),
                (g, g, g),
                -1,
                cv2.LINE_AA,
                _SHIFT,
            )

    def motion(self, dataset: str, clip_id: str, fps: int) -> dict[str, Any]:
        """The ground truth as a JSON-ready dict (see the module docstring for the conventions)."""
        xy = np.stack([self.x, self.y], axis=1)
        return {
            "dataset": dataset,
            "id": clip_id,
            "direction": self.direction,
            **({"cues": "hidden", "hand": "pull" if self.pulls else "push"} if self.hide_cues else {}),
            **({"light": "constant"} if self.constant_light else {}),
            "unit_vector": list(UNIT_VECTORS[self.direction]),
            "axes": AXES,
            "fps": fps,
            "width": self.w,
            "height": self.h,
            "frames": self.n,
            "agent": self.agent,
            "object": {
                "name": self.name,
                "colour": self.colour_name,
                "bgr": list(self.bgr),
                "shape": self.shape,
                "half_size_px": _r(self.half),
            },
            "displacement_px": _r(xy[-1] - xy[0]),
            "scale_ratio": _r(self.scale[-1] / self.scale[0], 4),
            "object_xy": _r(xy.tolist(), 2),
            "object_xy_image": _r((xy + self.shake).tolist(), 2),
            "object_scale": _r(self.scale.tolist(), 4),
            "hand_xy": _r(self.agent_xy.tolist(), 2),
            "shake_xy": self.shake.tolist(),
            "illumination": _r(self.gain.tolist(), 4),
            "background": {"kind": self.bg_kind, "drift_px_per_frame": _r(self.drift)},
            "distractors": [
                {
                    "shape": d["shape"],
                    "bgr": list(d["bgr"]),
                    "xy": _r(np.stack([d["x"], d["y"]], 1).tolist(), 2),
                }
                for d in self.distractors
            ],
        }


def _bounce(pos: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Reflect a free 1-D path into [lo, hi]."""
    span = max(hi - lo, 1e-6)
    p = np.mod(pos - lo, 2 * span)
    return lo + np.where(p > span, 2 * span - p, p)


def _draw_shape(img: np.ndarray, shape: str, x: float, y: float, half: tuple[float, float], bgr) -> None:
    hx, hy = half
    if shape == "rect":
        cv2.rectangle(img, _pt(x - hx, y - hy), _pt(x + hx, y + hy), bgr, -1, cv2.LINE_AA, _SHIFT)
    elif shape == "circle":
        cv2.circle(img, _pt(x, y), round(hx * _F), bgr, -1, cv2.LINE_AA, _SHIFT)
    else:
        pts = np.array([_pt(x, y - hy), _pt(x - hx, y + hy), _pt(x + hx, y + hy)], dtype=np.int32)
        cv2.fillConvexPoly(img, pts, bgr, cv2.LINE_AA, _SHIFT)


def balanced_directions(n: int, rng: np.random.Generator) -> list[str]:
    """Balanced: round-robin over DIRECTIONS, then shuffled."""
    dirs = [DIRECTIONS[i % len(DIRECTIONS)] for i in range(n)]
    return [dirs[i] for i in rng.permutation(n)]
