"""How much of the motion the first frame gives away, on scenes of the sample generator rendered in
memory (no video encoding), as drawn or altered to hide a cue: the checks of docs/ablation.md,
"What in O_t gives the motion away".

    python tools/first_frame_cues.py --variant study    # the study's scenes: 48 frames, k = 30
    python tools/first_frame_cues.py --variant pull     # half of the hands pull instead of push
    python tools/first_frame_cues.py --variant long     # 96-frame scenes, pairs among the first 66 frames
    python tools/first_frame_cues.py --variant hidden   # the generator's hide_cues (conla generate-sample --hide-cues)

Trains the probe of :mod:`conla.eval.static_cues` (O_t only) on 720 scenes x 4 pairs (seed 11) and
scores it on 240 scenes x 2 pairs (seed 12), one line per epoch. The ``pull`` scenes change the
generator's drawn values after the fact (a check of a design); ``hidden`` is the generator's own
``hide_cues`` option (:class:`conla.data.scene.Scene`).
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


def _pull(scene: Scene, rng: np.random.Generator) -> None:
    """Half of the hands on the leading side, fingers towards the object (for toward/away: above it
    instead of below)."""
    if rng.random() < 0.5:
        scene.push = -scene.push
        scene.agent_xy = scene._agent_positions()


def render(variant: str, scenes: int, pairs: int, seed: int, size: int = 64) -> ProbeData:
    frames = 96 if variant == "long" else 48
    xs, ys, moves = [], [], []
    for i in range(scenes):
        rng = np.random.default_rng([seed, i])
        d = i % len(DIRECTIONS)
        s = Scene(rng, DIRECTIONS[d], (160, 120), frames, "hand", hide_cues=variant == "hidden")
        if variant == "pull":
            _pull(s, rng)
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
