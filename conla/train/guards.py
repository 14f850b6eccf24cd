"""Guards of the training loops: a NaN or infinite loss stops training before the optimizer step
(so the weights and the last checkpoint stay good), and the driver turns it into one clear message."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from conla.config import UserError

MARK = "non-finite loss"


class NonFiniteLoss(RuntimeError):
    """Raised on a worker when a loss term is NaN or infinite (before backward and the optimizer step)."""


class TrainingStopped(UserError):
    """Training stopped on a guard; the message says where and what was kept."""


def check_finite(terms: dict[str, Any], step: int) -> None:
    """Raise NonFiniteLoss when any term is NaN or infinite; ``step`` is the step being computed."""
    import torch

    flat = [
        v.detach().float().reshape(-1)[:1] if torch.is_tensor(v) else torch.tensor([float(v)])
        for v in terms.values()
    ]
    device = flat[0].device
    if bool(torch.isfinite(torch.cat([t.to(device) for t in flat])).all()):  # one device sync a step
        return
    values = {k: float(t) for k, t in zip(terms, flat, strict=True)}
    if any(not math.isfinite(v) for v in values.values()):
        shown = ", ".join(f"{k}={v}" for k, v in values.items())
        raise NonFiniteLoss(
            f"{MARK} at step {step} ({shown}); the step was not applied. Lower optim.lr, check "
            "the data, or resume from the last checkpoint with another seed"
        )


def last_checkpoint(out: Path | str) -> tuple[int, str] | None:
    """(step, folder) of the newest complete checkpoint under ``out/ray`` (one with state.json);
    ``out``: a folder or an object-store URI."""
    from conla import storage

    states = [f for f in storage.walk_files(storage.join(out, "ray")) if storage.name(f) == "state.json"]
    found = [(json.loads(storage.read_text(f))["step"], storage.parent(f)) for f in states]
    return max(found) if found else None


def fit(trainer, out: Path | str, stage: str):
    """``trainer.fit()``, with a guard's failure on any worker turned into TrainingStopped."""
    from ray.train.v2.api.exceptions import WorkerGroupError

    try:
        return trainer.fit()
    except WorkerGroupError as err:
        messages = [str(e) for e in err.worker_failures.values()]
        guard = next((m for m in messages if MARK in m), None)
        if guard is None:
            raise
        line = next(line for line in guard.splitlines() if MARK in line)
        reason = line[line.index(MARK) :].rstrip(".")
        kept = last_checkpoint(out)
        where = (
            f"the last good checkpoint is step {kept[0]} in {kept[1]}"
            if kept
            else "no checkpoint was written yet"
        )
        raise TrainingStopped(f"{stage} stopped: {reason}; {where}") from None
