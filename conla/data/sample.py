"""Synthetic sample data in the real SSv2 and BridgeData V2 layouts, with recorded ground-truth motion.

Each clip shows one object moved in one known direction (left, right, up, down, toward or away from
the camera) by a hand (SSv2) or a gripper (Bridge) among distractors: a textured background that drifts
and changes tint, a global illumination ramp with flicker, per-frame camera shake of a few pixels and
one or two distractor shapes with their own motion. Everything is drawn with numpy + cv2 and is
deterministic from ``seed``: same seed, byte-identical JPEGs, JSON and pickles (VP9 bytes may differ,
the drawn frames do not).

Layout written by :func:`generate_sample` under ``out``::

    README.md
    ssv2/labels.json                  {"Moving something up": "2", ...}   (template without brackets -> index)
    ssv2/train.json                   [{"id", "label", "template", "placeholders"}, ...]
    ssv2/videos/<id>.webm             VP9 WebM (default 48 frames, 12 fps, 160x120)
    ssv2/videos/<id>.motion.json      ground truth (below)
    ssv2/corrupt.json                 {id: kind} of the intentionally bad entries (corrupt > 0)
    bridge/<scene>/<task>/<date>/raw/traj_group0/traj<N>/
        images0/im_<t>.jpg  lang.txt  policy_out.pkl  obs_dict.pkl  agent_data.pkl  motion.json
    bridge/corrupt.json               {trajectory path relative to bridge/: kind}

Axis convention (``unit_vector``, Bridge ``state`` and ``actions`` xyz), camera-aligned:
x = image right, y = away from the camera (depth), z = up. So left = (-1, 0, 0), right = (1, 0, 0),
up = (0, 0, 1), down = (0, 0, -1), toward = (0, -1, 0), away = (0, 1, 0). Pixel quantities
(``object_xy``, ``hand_xy``, ``shake_xy``) are image coordinates: x right, y DOWN, in pixels.
``object_xy`` is the object centre in the scene before camera shake; where it appears in the frame is
``object_xy_image = object_xy + shake_xy``. ``object_scale`` is the object's size relative to its
size at scale 1 (``half_size_px``); toward grows it, away shrinks it, at a fixed image position.
``hand_xy`` is the palm centre (SSv2) or the gripper's wrist (Bridge), in scene pixels like
``object_xy``; ``illumination`` is the per-frame gain applied to the whole frame (the object's colour in
frame t is about ``illumination[t] * object.bgr``).

Bridge ``state`` is [x, y, z, roll, pitch, yaw, gripper] of the end effector, which holds the object.
With (u, v) = ``object_xy``: x = (u - W/2) * metres_per_px, z = (H/2 - v) * metres_per_px and
y = depth_m / object_scale (the camera distance, pinhole model); rpy is constant; gripper 1 = open,
0 = closed (open at the first and last step). ``actions[t]`` = [state[t+1, :6] - state[t, :6],
state[t+1, 6]]: xyz delta, rpy delta, gripper.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import re
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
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
# Real SSv2 templates, one per direction; our own small vocabulary indexed 0..5 in DIRECTIONS order.
SSV2_TEMPLATES = {
    "left": "Pushing [something] from right to left",
    "right": "Pushing [something] from left to right",
    "up": "Moving [something] up",
    "down": "Moving [something] down",
    "toward": "Moving [something] towards the camera",
    "away": "Moving [something] away from the camera",
}
BRIDGE_INSTRUCTIONS = {
    "left": ("move the {} to the left", "push the {} left", "slide the {} to the left side"),
    "right": ("push the {} to the right", "move the {} right", "slide the {} to the right side"),
    "up": ("lift the {} up", "raise the {}", "pick up the {}"),
    "down": ("put the {} down", "lower the {}", "place the {} down on the table"),
    "toward": ("pull the {} toward the camera", "bring the {} closer", "pull the {} back"),
    "away": ("push the {} forward", "push the {} away from the camera", "move the {} away"),
}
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
BRIDGE_SCENE = "synthetic_kitchen"
BRIDGE_DATE = "2026-01-01_00-00-00"
BRIDGE_EPOCH = 1767225600.0  # 2026-01-01T00:00:00Z
BRIDGE_FPS = 5
CORRUPT_KINDS = ("empty", "truncated", "not_video", "missing", "too_short")
TOO_SHORT_FRAMES = 10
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


class Scene:
    """One clip: every random choice is made in ``__init__``; ``frame(t)`` draws frame ``t``."""

    def __init__(
        self, rng: np.random.Generator, direction: str, size: tuple[int, int], frames: int, agent: str
    ) -> None:
        w, h = size
        self.w, self.h, self.n, self.direction, self.agent = w, h, frames, direction, agent
        self.margin = m = max(1, round(0.02 * max(w, h)))
        lin = np.linspace(0.0, 1.0, frames)
        progress = 0.5 * lin + 0.5 * lin * lin * (3 - 2 * lin)  # smooth, strictly increasing

        # The object and its trajectory (scene pixels, before shake).
        self.colour_name = str(rng.choice(list(COLOURS)))
        self.bgr = COLOURS[self.colour_name]
        self.shape = str(rng.choice(["rect", "circle"]))
        self.noun = str(rng.choice(NOUNS[self.shape]))
        s0 = 0.09 * min(w, h) * rng.uniform(0.9, 1.15)
        aspect = rng.uniform(1.0, 1.4) if self.shape == "rect" else 1.0
        self.half = (s0 * aspect, s0 / aspect) if rng.random() < 0.5 else (s0 / aspect, s0 * aspect)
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
        self.skin = tuple(int(c + rng.integers(-15, 16)) for c in (120, 160, 210))
        self.grey = int(rng.integers(50, 90))
        self.agent_xy = self._agent_positions()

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


def _directions(n: int, rng: np.random.Generator) -> list[str]:
    """Balanced: round-robin over DIRECTIONS, then shuffled."""
    dirs = [DIRECTIONS[i % len(DIRECTIONS)] for i in range(n)]
    return [dirs[i] for i in rng.permutation(n)]


def _write_json(path: Path, obj: Any, indent: int | None = 1) -> None:
    path.write_text(json.dumps(obj, indent=indent) + "\n")


def write_webm(path: Path, frames: list[np.ndarray], fps: int) -> None:
    """Write BGR frames as VP9 WebM (cv2 prints a harmless 'tag ... not supported' warning)."""
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"VP90"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"cv2 cannot write VP9 WebM to {path}")
    for f in frames:
        writer.write(f)
    writer.release()


def _ssv2_clip(
    videos: Path, i: int, kind: str | None, direction: str, seed: int, size, frames: int, fps: int
):
    """Write SSv2 clip ``i`` (good, or bad of the given ``kind``) and return its train.json entry."""
    n = TOO_SHORT_FRAMES if kind == "too_short" else frames
    scene = Scene(np.random.default_rng([seed, 1, i]), direction, size, n, "hand")
    clip_id = str(100000 + i)
    template = SSV2_TEMPLATES[direction]
    label = template.replace("[something]", scene.name).lower()
    path = videos / f"{clip_id}.webm"
    if kind in (None, "too_short", "truncated"):
        write_webm(path, [scene.frame(t) for t in range(n)], fps)
    if kind is None:
        _write_json(videos / f"{clip_id}.motion.json", scene.motion("ssv2", clip_id, fps))
    elif kind == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: int(0.3 * len(data))])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "not_video":
        path.write_text("this is a text file, not a video\n")
    return {"id": clip_id, "label": label, "template": template, "placeholders": [scene.name]}


def _ssv2(root: Path, clips: int, seed: int, corrupt: int, size, frames: int, fps: int, workers: int):
    videos = root / "videos"
    videos.mkdir(parents=True)
    labels = {SSV2_TEMPLATES[d].replace("[", "").replace("]", ""): str(i) for i, d in enumerate(DIRECTIONS)}
    _write_json(root / "labels.json", labels)
    dirs = _directions(clips, np.random.default_rng([seed, 1])) + [DIRECTIONS[k % 6] for k in range(corrupt)]
    kinds = [None] * clips + [CORRUPT_KINDS[k % len(CORRUPT_KINDS)] for k in range(corrupt)]
    # VP9 encoding dominates and cv2 releases the GIL while encoding, so clips are written in threads.
    with ThreadPoolExecutor(max(1, workers)) as pool:
        jobs = [
            pool.submit(_ssv2_clip, videos, i, kind, dirs[i], seed, size, frames, fps)
            for i, kind in enumerate(kinds)
        ]
        entries = [j.result() for j in jobs]
    _write_json(root / "train.json", entries)
    bad = {e["id"]: kind for e, kind in zip(entries, kinds, strict=True) if kind is not None}
    if corrupt:
        _write_json(root / "corrupt.json", bad)
    return {"root": str(root), "videos": clips, "entries": len(entries), "corrupt": len(bad)}


def task_folder(instruction: str) -> str:
    """'move the red block to the left' -> 'move_the_red_block_to_the_left'."""
    return re.sub(r"[^a-z0-9]+", "_", instruction.lower()).strip("_")


def _bridge(root: Path, clips: int, seed: int, corrupt: int, size, frames: int) -> dict[str, Any]:
    root.mkdir(parents=True)
    w, h = size
    mpp = 0.3 / w  # the frame spans 30 cm
    depth = 0.4  # camera distance of the object at scale 1
    dirs = _directions(clips, np.random.default_rng([seed, 2])) + (["left"] if corrupt else [])
    per_task: dict[str, int] = {}
    bad = {}
    for i, direction in enumerate(dirs):
        rng = np.random.default_rng([seed, 2, i])
        scene = Scene(rng, direction, size, frames, "gripper")
        instruction = str(rng.choice(BRIDGE_INSTRUCTIONS[direction])).format(
            scene.name.replace("box", "block")
        )
        task = task_folder(instruction)
        n = per_task[task] = per_task.get(task, -1) + 1
        rel = f"{BRIDGE_SCENE}/{task}/{BRIDGE_DATE}/raw/traj_group0/traj{n}"
        traj = root / rel
        (traj / "images0").mkdir(parents=True)
        for t in range(frames):
            cv2.imwrite(str(traj / "images0" / f"im_{t}.jpg"), scene.frame(t))
        (traj / "lang.txt").write_text(f"{instruction}\nconfidence: 1\n")

        state = np.zeros((frames, 7))
        state[:, 0] = (scene.x - w / 2) * mpp
        state[:, 1] = depth / scene.scale
        state[:, 2] = (h / 2 - scene.y) * mpp
        state[:, 3:6] = rng.uniform(-0.05, 0.05, 3)
        state[:, 6] = 0.0
        state[[0, -1], 6] = 1.0
        actions = [
            {"actions": np.concatenate([state[t + 1, :6] - state[t, :6], state[t + 1, 6:]])}
            for t in range(frames - 1)
        ]
        obs = {
            "state": state,
            "full_state": state.copy(),
            "time_stamp": [BRIDGE_EPOCH + i * 60.0 + t / BRIDGE_FPS for t in range(frames)],
        }
        for name, obj in (("obs_dict", obs), ("agent_data", {"traj_ok": True}), ("policy_out", actions)):
            with open(traj / f"{name}.pkl", "wb") as f:
                pickle.dump(obj, f, protocol=4)
        motion = scene.motion("bridge", rel, BRIDGE_FPS)
        motion.update(
            {
                "instruction": instruction,
                "metres_per_px": mpp,
                "depth_m": depth,
                "actions": "xyz delta (m, axes above), rpy delta (rad), gripper (1 open, 0 closed)",
            }
        )
        _write_json(traj / "motion.json", motion)
        if i >= clips:
            (traj / "policy_out.pkl").unlink()
            bad[rel] = "missing_policy_out"
    if corrupt:
        _write_json(root / "corrupt.json", bad)
    return {"root": str(root), "trajectories": len(dirs), "corrupt": len(bad)}


README = """# Synthetic ConLA sample data

Generated by `conla.data.sample.generate_sample(seed={seed})`: NOT real data. Each clip shows one object
moved in one known direction (left, right, up, down, toward, away from the camera) by a hand (ssv2/) or
a gripper (bridge/), among distractors (drifting, tinted background texture; illumination ramp and
flicker; camera shake; independently moving shapes). The ground truth of every clip is in its
`motion.json`; conventions are in the docstring of `conla/data/sample.py`.

- `ssv2/`: Something-Something v2 layout: `labels.json`, `train.json`, `videos/<id>.webm` (VP9),
  `videos/<id>.motion.json`; {ssv2_clips} clips of {frames} frames, {w}x{h} at {fps} fps.
- `bridge/`: BridgeData V2 raw layout:
  `{scene}/<task>/{date}/raw/traj_group0/traj<N>/` with `images0/im_<t>.jpg`, `lang.txt`,
  `policy_out.pkl`, `obs_dict.pkl`, `agent_data.pkl`, `motion.json`; {bridge_clips} trajectories of
  {bridge_frames} frames, {bw}x{bh}.
- `*/corrupt.json`: the entries that are bad on purpose ({corrupt} SSv2 entries, kinds cycling through
  {kinds}; one Bridge trajectory without `policy_out.pkl`).
"""


def _ssv2_isolated(root: Path, *args: Any) -> dict[str, Any]:
    """decord bundles its own FFmpeg/libvpx; once it is loaded, cv2's VP9 encoder fails in the same
    process ("ABI version mismatch"). Encode in a fresh interpreter then."""
    import subprocess

    code = (
        "import json, sys; from pathlib import Path; from conla.data.sample import _ssv2; "
        "a = json.loads(sys.argv[1]); print(json.dumps(_ssv2(Path(a[0]), *a[1:])))"
    )
    payload = json.dumps([str(root), *[list(a) if isinstance(a, tuple) else a for a in args]])
    done = subprocess.run([sys.executable, "-c", code, payload], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"writing the SSv2 sample failed: {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def generate_sample(
    out: str | Path,
    clips: int = 24,
    seed: int = 0,
    *,
    ssv2: bool = True,
    bridge: bool = True,
    corrupt: int = 0,
    video_size: tuple[int, int] = (160, 120),
    frames: int = 48,
    fps: int = 12,
    bridge_size: tuple[int, int] = (128, 128),
    bridge_frames: int = 24,
    workers: int | None = None,
) -> dict[str, Any]:
    """Write ``clips`` SSv2 clips and ``clips`` Bridge trajectories under ``out``, replacing earlier ones.

    Sizes are (width, height). ``corrupt > 0`` adds that many bad SSv2 entries and one bad Bridge
    trajectory, listed in ``<dataset>/corrupt.json``. ``workers`` threads encode the SSv2 videos
    (default: all cores; the output does not depend on it). Returns a summary with paths, counts, seconds.
    """
    workers = workers or os.cpu_count() or 1
    start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"out": str(out), "seed": seed}
    for name, wanted in (("ssv2", ssv2), ("bridge", bridge)):
        if wanted and (out / name).exists():
            shutil.rmtree(out / name)
        if wanted and name == "ssv2":
            args = (out / name, clips, seed, corrupt, video_size, frames, fps, workers)
            summary[name] = _ssv2_isolated(*args) if "decord" in sys.modules else _ssv2(*args)
        elif wanted:
            summary[name] = _bridge(out / name, clips, seed, corrupt, bridge_size, bridge_frames)
    (out / "README.md").write_text(
        README.format(
            seed=seed,
            ssv2_clips=clips if ssv2 else 0,
            frames=frames,
            w=video_size[0],
            h=video_size[1],
            fps=fps,
            scene=BRIDGE_SCENE,
            date=BRIDGE_DATE,
            bridge_clips=clips if bridge else 0,
            bridge_frames=bridge_frames,
            bw=bridge_size[0],
            bh=bridge_size[1],
            corrupt=corrupt,
            kinds=", ".join(CORRUPT_KINDS),
        )
    )
    summary["seconds"] = round(time.perf_counter() - start, 3)
    return summary
