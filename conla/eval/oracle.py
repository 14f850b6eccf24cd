"""What the error of copying ``O_t`` is made of, in the synthetic sample's scenes.

Each row renders ``O_{t+k}`` again with some of the scene's changes between ``t`` and ``t+k`` undone
(set back to their value at ``t``) and reports the MSE of ``O_t`` against it, at the model's image
size: the error a predictor would still make if it knew exactly the changes undone and copied the
rest. Undoing everything gives 0; undoing nothing is the copy baseline. The factors:

- ``motion``: the object's position and scale and the agent's (hand or gripper) position;
- ``gain``, ``tint``: the illumination ramp and flicker, the colour tint;
- ``shake``, ``drift``: the camera shake and the background's drift;
- ``distractors``: the distractors' positions.

It reads the generator (:class:`conla.data.scene.Scene`), not a trained model: it says which targets
on reconstruction need which changes in the latent action.

    python -m conla.eval.oracle [--scenes 120] [--size 64] [--seed 99]
"""

from __future__ import annotations

import argparse
import copy
from collections.abc import Sequence

import cv2
import numpy as np

from conla.data.scene import DIRECTIONS, Scene

FACTORS = ("motion", "gain", "tint", "shake", "drift", "distractors")
# The rows of docs/ablation.md: each a set of factors undone.
ROWS: tuple[tuple[str, ...], ...] = (
    (),
    ("motion",),
    ("distractors",),
    ("gain", "tint"),
    ("motion", "gain", "tint"),
    ("motion", "gain", "tint", "drift"),
    ("motion", "gain", "tint", "distractors"),
    ("motion", "gain", "tint", "drift", "distractors"),
    ("gain", "tint", "shake", "drift", "distractors"),
    FACTORS,
)


def undo(scene: Scene, t: int, tk: int, factors: Sequence[str]) -> Scene:
    """A copy of ``scene`` whose frame ``tk`` has the ``factors`` of frame ``t``."""
    unknown = sorted(set(factors) - set(FACTORS))
    if unknown:
        raise ValueError(f"unknown factors {unknown}; known: {', '.join(FACTORS)}")
    s = copy.deepcopy(scene)
    if "motion" in factors:
        for name in ("x", "y", "scale", "agent_xy"):
            getattr(s, name)[tk] = getattr(scene, name)[t]
    if "gain" in factors:
        s.gain[tk] = scene.gain[t]
    if "tint" in factors:
        s.tint[tk] = scene.tint[t]
    if "shake" in factors:
        s.shake[tk] = scene.shake[t]
    if "drift" in factors:
        s.bg_off[tk] = scene.bg_off[t]
    if "distractors" in factors:
        for d, d0 in zip(s.distractors, scene.distractors, strict=True):
            d["x"][tk], d["y"][tk] = d0["x"][t], d0["y"][t]
    return s


def _image(frame: np.ndarray, size: int) -> np.ndarray:
    """A rendered BGR frame as prepare stores it (INTER_AREA to ``size``), float in [0, 1]."""
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32) / 255


def copy_error_budget(
    scenes: int = 120,
    size: int = 64,
    seed: int = 99,
    interval: int = 30,
    frames: int = 48,
    native: tuple[int, int] = (160, 120),
    rows: Sequence[Sequence[str]] = ROWS,
) -> dict[str, float]:
    """Mean MSE of ``O_t`` against ``O_{t+k}`` with each row's factors undone, over ``scenes`` hand
    scenes of the SSv2 sample's size and length (one pair each, directions in turn, a random start)."""
    if frames <= interval:
        raise ValueError(f"frames ({frames}) must exceed the interval ({interval})")
    errors: dict[str, list[float]] = {"+".join(r) or "nothing (copy O_t)": [] for r in rows}
    errors["per-image mean colour of O_t+k"] = []
    for i in range(scenes):
        rng = np.random.default_rng([seed, i])
        scene = Scene(rng, DIRECTIONS[i % len(DIRECTIONS)], native, frames, "hand")
        t = int(rng.integers(0, frames - interval))
        tk = t + interval
        o_t, o_tk = _image(scene.frame(t), size), _image(scene.frame(tk), size)
        for row in rows:
            undone = _image(undo(scene, t, tk, row).frame(tk), size)
            errors["+".join(row) or "nothing (copy O_t)"].append(float(((o_t - undone) ** 2).mean()))
        mean = o_tk.mean((0, 1), keepdims=True)
        errors["per-image mean colour of O_t+k"].append(float(((o_tk - mean) ** 2).mean()))
    return {k: float(np.mean(v)) for k, v in errors.items()}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=120)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=99)
    args = parser.parse_args(argv)
    budget = copy_error_budget(args.scenes, args.size, args.seed)
    copy_mse = budget["nothing (copy O_t)"]
    print("| undone | MSE of O_t against O_t+k | share of copying |\n|---|---|---|")
    for name, value in budget.items():
        print(f"| {name} | {value:.4f} | {value / copy_mse:.2f} |")


if __name__ == "__main__":
    main()
