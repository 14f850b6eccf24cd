"""How much of a pair's motion its first frame gives away: a probe that sees ``O_t`` only.

A small CNN (with x, y coordinate channels, so absolute positions count) is trained on the ``O_t`` of
one prepared dataset to predict the pair's class and the object's move between ``t`` and ``t+k`` (the
displacement in x and y as a share of the frame, and the log of the scale ratio, from the sample's
``motion.json`` ground truth). It is then scored on another prepared dataset: class accuracy (per
counterfactual role where the clips have one: ``other_motion`` is the same scene with another motion,
so a probe that only recognised the scene would fail there) and R^2 of each motion target.

A latent action that carries only what this probe already reads from ``O_t`` adds nothing a decoder
conditioned on ``O_t`` needs; docs/ablation.md uses it to explain why the contrastive variants'
decoders ignore their latent on the synthetic sample. It reads prepared pairs and the generator's
ground truth, not a trained latent action model.

    python -m conla.eval.static_cues TRAIN_DIR EVAL_DIR [--epochs 3] [--seed 0] [--max-pairs 4000]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from conla.eval.data import iter_frames, read_pairs

TARGETS = ("dx", "dy", "log_scale")
ROLES = ("base", "other_motion", "other_scene")


@dataclass
class ProbeData:
    frames: torch.Tensor  # (N, 3, H, W) float in [0, 1], O_t only
    class_id: torch.Tensor  # (N,) int64
    motion: torch.Tensor  # (N, 3): dx, dy (shares of the frame), log scale ratio
    role: np.ndarray  # counterfactual role, "" where the clip has none


def _motion_of(meta: dict, t: int, tk: int) -> list[float]:
    a, b = meta["object_xy"][t], meta["object_xy"][tk]
    scale = meta["object_scale"][tk] / meta["object_scale"][t]
    return [(b[0] - a[0]) / meta["width"], (b[1] - a[1]) / meta["height"], float(np.log(scale))]


def load(data_dir: str, max_pairs: int, seed: int) -> ProbeData:
    """``O_t``, class and ground-truth object move of (a seeded subset of) a prepared dataset."""
    pairs = read_pairs(data_dir, max_pairs, seed)
    if len(pairs) == 0:
        raise ValueError(f"{data_dir}: no pairs")
    if (pairs.class_id < 0).any():
        raise ValueError(f"{data_dir}: some pairs have no class; the probe needs classes")
    missing = [p for p in pairs.motion_path if not p]
    if missing:
        raise ValueError(
            f"{data_dir}: {len(missing)} pairs have no motion.json (the synthetic sample has them)"
        )
    metas: dict[str, dict] = {}
    motion, role = [], []
    for path, t, tk in zip(pairs.motion_path, pairs.index_t, pairs.index_tk, strict=True):
        if path not in metas:
            with open(path) as f:
                metas[path] = json.load(f)
        motion.append(_motion_of(metas[path], int(t), int(tk)))
        role.append(str(metas[path].get("role", "")))
    frames = np.empty((len(pairs),), dtype=object)
    for pos, o_t, _ in iter_frames(data_dir, pairs, batch_size=256):
        for p, f in zip(pos, o_t, strict=True):
            frames[p] = f
    x = torch.from_numpy(np.stack(list(frames))).permute(0, 3, 1, 2).float() / 255
    return ProbeData(x, torch.from_numpy(pairs.class_id), torch.tensor(motion), np.array(role))


class _Coords(nn.Module):
    """Appends x and y coordinate channels in [-1, 1]."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        yy, xx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        return torch.cat([x, xx.expand(b, 1, h, w), yy.expand(b, 1, h, w)], 1)


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1),
        nn.BatchNorm2d(cout),
        nn.GELU(),
        nn.Conv2d(cout, cout, 3, stride=2, padding=1),
        nn.BatchNorm2d(cout),
        nn.GELU(),
    )


def probe_net(size: int, classes: int) -> nn.Module:
    """Four stride-2 blocks, then two linear layers to ``classes`` logits and the 3 motion targets."""
    cells = (size // 16) ** 2
    return nn.Sequential(
        _Coords(),
        _block(5, 32),
        _block(32, 64),
        _block(64, 64),
        _block(64, 64),
        nn.Flatten(),
        nn.Linear(64 * cells, 128),
        nn.GELU(),
        nn.Linear(128, classes + len(TARGETS)),
    )


def score(net: nn.Module, data: ProbeData, classes: int, mean: torch.Tensor, std: torch.Tensor) -> dict:
    """Class accuracy (overall and per role present) and R^2 of each motion target."""
    net.eval()
    with torch.no_grad():
        out = torch.cat([net(data.frames[i : i + 256]) for i in range(0, len(data.frames), 256)])
    hit = (out[:, :classes].argmax(1) == data.class_id).float()
    pred = out[:, classes:] * std + mean
    resid = ((pred - data.motion) ** 2).sum(0)
    total = ((data.motion - data.motion.mean(0)) ** 2).sum(0).clamp_min(1e-12)
    result = {"pairs": len(hit), "class_accuracy": float(hit.mean())}
    for r in ROLES:
        mask = torch.from_numpy(data.role == r)
        if mask.any():
            result[f"class_accuracy.{r}"] = float(hit[mask].mean())
    for name, r2 in zip(TARGETS, (1 - resid / total).tolist(), strict=True):
        result[f"r2.{name}"] = r2
    return result


def fit(
    train: ProbeData, held: ProbeData, epochs: int = 3, batch_size: int = 64, lr: float = 1e-3
) -> list[dict]:
    """Train the probe on ``train``'s ``O_t`` (torch's generator as seeded by the caller) and score
    it on ``held`` after every epoch."""
    size = train.frames.shape[-1]
    if train.frames.shape[-2:] != held.frames.shape[-2:] or size % 16:
        raise ValueError(
            f"frames must be square, a multiple of 16 and the same size in both datasets: "
            f"{tuple(train.frames.shape[-2:])} and {tuple(held.frames.shape[-2:])}"
        )
    classes = int(max(train.class_id.max(), held.class_id.max())) + 1
    mean, std = train.motion.mean(0), train.motion.std(0).clamp_min(1e-6)
    net = probe_net(size, classes)
    opt = torch.optim.AdamW(net.parameters(), lr, weight_decay=1e-4)
    history = []
    for epoch in range(1, epochs + 1):
        net.train()
        order = torch.randperm(len(train.frames))
        for i in range(0, len(order), batch_size):
            j = order[i : i + batch_size]
            out = net(train.frames[j])
            loss = nn.functional.cross_entropy(out[:, :classes], train.class_id[j]) + nn.functional.mse_loss(
                out[:, classes:], (train.motion[j] - mean) / std
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
        history.append({"epoch": epoch, **score(net, held, classes, mean, std)})
    return history


def run(train_dir: str, eval_dir: str, epochs: int = 3, seed: int = 0, max_pairs: int = 4000) -> list[dict]:
    """Train the probe on ``train_dir``'s ``O_t`` and score it on ``eval_dir`` after every epoch."""
    torch.manual_seed(seed)
    return fit(load(train_dir, max_pairs, seed), load(eval_dir, max_pairs, seed), epochs)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("train_dir", help="a prepared dataset (conla prepare) to train the probe on")
    parser.add_argument("eval_dir", help="a prepared dataset to score it on (held-out clips)")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-pairs", type=int, default=4000)
    args = parser.parse_args(argv)
    history = run(args.train_dir, args.eval_dir, args.epochs, args.seed, args.max_pairs)
    roles = [r for r in ROLES if f"class_accuracy.{r}" in history[-1]]
    head = ["epoch", "class accuracy", *(f"class, {r}" for r in roles), *(f"R^2 {t}" for t in TARGETS)]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for h in history:
        cells = [
            h["class_accuracy"],
            *(h[f"class_accuracy.{r}"] for r in roles),
            *(h[f"r2.{t}"] for t in TARGETS),
        ]
        print(f"| {h['epoch']} | " + " | ".join(f"{v:.3f}" for v in cells) + " |")


if __name__ == "__main__":
    main()
