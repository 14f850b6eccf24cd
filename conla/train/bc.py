"""Training the behaviour-cloning reference (:mod:`conla.models.bc`) on a prepared robot dataset:
one process, plain PyTorch, the same held-out trajectories as stage 3 with the same ``data.seed``
and ``data.val_fraction`` (:func:`conla.train.policy_data.split_clips`), and the same offline
measures (action L1 of the six deltas against predicting the training median, gripper accuracy)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from conla.config import UserError
from conla.data.frames import random_shift
from conla.data.tables import ACTION_COLUMN, pairs_path
from conla.models.bc import BCNet, BCNetConfig, BCPolicy, frames_to_tensor
from conla.train.policy_data import load_rows, split_clips


def _subset(rows: dict[str, Any], keep: np.ndarray) -> dict[str, Any]:
    return {k: np.asarray(v)[keep] for k, v in rows.items() if k != "instruction"}


def _offline(policy: BCPolicy, rows: dict[str, np.ndarray], median: np.ndarray) -> dict[str, Any]:
    predicted = np.concatenate(
        [policy.predict_actions(rows["frame"][i : i + 256]) for i in range(0, len(rows["frame"]), 256)]
    )
    actions = rows["target"].astype(np.float64)
    return {
        "rows": len(actions),
        "clips": len(set(rows["clip_id"])),
        "l1": float(np.abs(predicted[:, :-1] - actions[:, :-1]).mean()),
        "l1_median": float(np.abs(median[None, :-1] - actions[:, :-1]).mean()),
        "gripper_accuracy": float((predicted[:, -1] == (actions[:, -1] > 0.5)).mean()),
    }


def train_bc(
    data_dir: str | Path,
    out: str | Path,
    *,
    steps: int = 3000,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    val_fraction: float = 0.2,
    image_size: int = 64,
    shift: int = 4,
    max_rows: int = 100_000,
    echo=print,
) -> dict[str, Any]:
    """Train on ``<data_dir>/pairs`` (each row's ``frame_t`` and its action) and write the export to
    ``out``; returns the offline evaluation of the training rows and the held-out trajectories. Each
    training frame is shifted by up to ``shift`` pixels (edge-padded, a random crop), the usual
    augmentation of behaviour cloning from pixels; 0 turns it off."""
    path = pairs_path(data_dir)
    started = time.perf_counter()
    rows = load_rows(path, None, set(), ACTION_COLUMN, max_rows)
    if rows["target"].ndim != 2 or rows["target"].shape[1] < 2:
        raise UserError(f"{path}: the rows carry no robot actions to clone ({ACTION_COLUMN})")
    val_clips = split_clips(rows["clip_id"], val_fraction, seed)
    is_val = np.isin(np.asarray(rows["clip_id"]), sorted(val_clips))
    train, val = _subset(rows, ~is_val), _subset(rows, is_val)

    actions = train["target"].astype(np.float64)
    mean, std = actions[:, :-1].mean(0), actions[:, :-1].std(0) + 1e-6
    median = np.median(actions, axis=0)
    torch.manual_seed(seed)
    net = BCNet(BCNetConfig(image_size=image_size, action_dim=actions.shape[1]))
    x = frames_to_tensor(train["frame"], image_size)
    deltas = torch.from_numpy((actions[:, :-1] - mean) / std).float()
    gripper = torch.from_numpy((actions[:, -1] > 0.5).astype(np.float32))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    gen = torch.Generator().manual_seed(seed)
    net.train()
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(x), (batch_size,), generator=gen)
        out_ = net(random_shift(x[idx], shift, gen))
        loss = F.mse_loss(out_[:, :-1], deltas[idx]) + F.binary_cross_entropy_with_logits(
            out_[:, -1], gripper[idx]
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % max(1, steps // 10) == 0 or step == steps:
            echo(f"bc step {step}/{steps}: loss {loss.item():.4f}")
    policy = BCPolicy(net, mean, std)
    report = {"train": _offline(policy, train, median)}
    if len(val["target"]):
        report["val"] = _offline(policy, val, median)
    report["seconds"] = round(time.perf_counter() - started, 1)
    settings = {
        "steps": steps,
        "batch_size": batch_size,
        "lr": lr,
        "seed": seed,
        "val_fraction": val_fraction,
    }
    policy.save(out, {"trained": settings, "evaluation": report, "data": str(path)})
    return report
