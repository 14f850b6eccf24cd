"""How much of the motion the first frame gives away, on scenes of the sample generator rendered in
memory (no video encoding), as drawn or altered to hide a cue: the checks of docs/ablation.md,
"What in O_t gives the motion away".

    python tools/first_frame_cues.py --variant study    # the study's scenes: 48 frames, k = 30
    python tools/first_frame_cues.py --variant pull     # half of the hands pull instead of push
    python tools/first_frame_cues.py --variant long     # 96-frame scenes, pairs among the first 66 frames
    python tools/first_frame_cues.py --variant hidden   # random path centre (span 0.2), sizes x0.7-1.6, pull

Trains the probe of :mod:`conla.eval.static_cues` (O_t only) on 720 scenes x 4 pairs (seed 11) and
scores it on 240 scenes x 2 pairs (seed 12), one line per epoch. The altered scenes change the
generator's drawn values after the fact; they are a check of a design, not a generator option.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch

from conla.data.scene import DIRECTIONS, Scene
from conla.eval.static_cues import ProbeData, fit

VARIANTS = ("study", "pull", "long", "hidden")
K = 30


def _pull(scene: Scene, rng: np.random.Generator, lateral_only: bool) -> None:
    """Half of the hands (of the lateral moves only, or of every move) on the leading side, fingers
    towards the object (for toward/away: above it instead of below)."""
    if (not lateral_only or scene.direction in ("left", "right", "up", "down")) and rng.random() < 0.5:
        scene.push = -scene.push
        scene.agent_xy = scene._agent_positions()


def _hide(scene: Scene, rng: np.random.Generator, span: float = 0.2) -> None:
    """Paths of ``span`` of the frame centred at random, base sizes x0.7-1.6, then :func:`_pull`."""
    w, h = scene.w, scene.h
    lin = np.linspace(0.0, 1.0, scene.n)
    progress = 0.5 * lin + 0.5 * lin * lin * (3 - 2 * lin)  # the generator's
    sign = -1.0 if scene.direction in ("left", "up", "away") else 1.0
    k = rng.uniform(0.7, 1.6)
    scene.half = (scene.half[0] * k, scene.half[1] * k)
    edge = 0.08 + span / 2
    if scene.direction in ("left", "right"):
        scene.x = w * rng.uniform(edge, 1 - edge) + sign * span * w * (progress - 0.5)
    elif scene.direction in ("up", "down"):
        scene.y = h * rng.uniform(edge, 1 - edge) + sign * span * h * (progress - 0.5)
    else:
        scene.x = scene.x - w / 2 + w * rng.uniform(0.3, 0.7)
        scene.y = scene.y - h / 2 + h * rng.uniform(0.3, 0.7)
    _pull(scene, rng, lateral_only=True)


def render(variant: str, scenes: int, pairs: int, seed: int, size: int = 64) -> ProbeData:
    frames = 96 if variant == "long" else 48
    xs, ys, moves = [], [], []
    for i in range(scenes):
        rng = np.random.default_rng([seed, i])
        d = i % len(DIRECTIONS)
        s = Scene(rng, DIRECTIONS[d], (160, 120), frames, "hand")
        if variant == "pull":
            _pull(s, rng, lateral_only=False)
        elif variant == "hidden":
            _hide(s, rng)
        for _ in range(pairs):
            t = int(rng.integers(0, frames - K))
            tk = t + K
            xs.append(cv2.resize(s.frame(t), (size, size), interpolation=cv2.INTER_AREA))
            ys.append(d)
            moves.append(
                [(s.x[tk] - s.x[t]) / s.w, (s.y[tk] - s.y[t]) / s.h, np.log(s.scale[tk] / s.scale[t])]
            )
    x = torch.from_numpy(np.stack(xs)).permute(0, 3, 1, 2).float() / 255
    return ProbeData(x, torch.tensor(ys), torch.tensor(moves, dtype=torch.float32), np.array([""] * len(ys)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", choices=VARIANTS, default="study")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0, help="the probe's initialisation and batch order")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    train, held = render(args.variant, 720, 4, 11), render(args.variant, 240, 2, 12)
    for s in fit(train, held, args.epochs):
        print(
            f"{args.variant} epoch {s['epoch']}: class accuracy {s['class_accuracy']:.3f}, R^2 x {s['r2.dx']:.3f}, "
            f"y {s['r2.dy']:.3f}, log scale {s['r2.log_scale']:.3f}"
        )


if __name__ == "__main__":
    main()
