"""The latent-transplant test of the paper's Fig. 5: a latent action taken from one pair, decoded on the
first frame of other scenes. A latent that encodes the motion moves the other scene's object the same
way; one that encodes the source's future frame (shortcut learning) paints the source scene instead.

Sources: one pair from each of the ``n`` largest classes (seeded; pairs with a recorded motion
preferred). Targets: pairs from ``n`` other clips, one per clip, none from a source clip. Where both
the source's motion and the target's object are known (:mod:`conla.eval.motion`), each transplanted
prediction gets the direction the target's object moved, compared with the source's direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conla.eval.data import PairTable
from conla.eval.motion import TrueMotion, agreement, measured_direction


@dataclass
class TransplantResult:
    sources: list[int]  # positions in the pair table
    targets: list[int]
    predictions: np.ndarray  # (S, T, H, W, 3) uint8: source latent s decoded on target t's O_t
    outcomes: list[list[str | None]]  # measured direction per (s, t); None where it cannot be measured
    summary: dict  # agreement with the source directions, and the chance levels


def choose_sources(pairs: PairTable, motions: list[TrueMotion | None], n: int, seed: int) -> list[int]:
    rng = np.random.default_rng(seed)
    labelled = pairs.class_id >= 0
    if not labelled.any():  # no classes: any n pairs
        return sorted(rng.permutation(len(pairs))[:n].tolist())
    ids, counts = np.unique(pairs.class_id[labelled], return_counts=True)
    order = sorted(zip(ids.tolist(), counts.tolist(), strict=True), key=lambda ic: (-ic[1], ic[0]))
    chosen = []
    for cls, _ in order[:n]:
        members = np.flatnonzero(pairs.class_id == cls)
        known = [int(m) for m in members if motions[m] is not None]
        chosen.append(int(rng.choice(known if known else members)))
    return chosen


def choose_targets(
    pairs: PairTable, motions: list[TrueMotion | None], sources: list[int], n: int, seed: int
) -> list[int]:
    rng = np.random.default_rng([seed, 1])
    taken = {pairs.clip_id[s] for s in sources}
    by_clip: dict[str, list[int]] = {}
    for i in rng.permutation(len(pairs)).tolist():
        if pairs.clip_id[i] not in taken and i not in sources:
            by_clip.setdefault(str(pairs.clip_id[i]), []).append(i)
    if not by_clip:  # a single clip: other pairs of it
        rest = [i for i in range(len(pairs)) if i not in sources]
        return rest[:n]
    # One pair per clip, clips with a recorded motion first (in the shuffled order).
    firsts = [members[0] for members in by_clip.values()]
    firsts.sort(key=lambda i: motions[i] is None)
    return firsts[:n]


def transplant(model, source_o_t, source_o_tk, target_o_t):
    """(S, T, 3, H, W) predictions: the quantized latent of source pair s decoded on target frame t."""
    import torch

    with torch.no_grad():
        quantized = model.quantize(model.encode(source_o_t, source_o_tk).z_a).quantized  # (S, tokens, D)
        t = target_o_t.shape[0]
        return torch.stack([model.decode(target_o_t, q[None].expand(t, *q.shape)) for q in quantized])


def run_transplant(
    model, frames: dict[int, tuple[np.ndarray, np.ndarray]], motions, sources, targets, device
) -> TransplantResult:
    """Transplant every source latent onto every target and measure the motion each prediction shows."""
    from conla.data.frames import frames_to_tensor, tensor_to_frames

    src_t = frames_to_tensor(np.stack([frames[s][0] for s in sources]), device)
    src_tk = frames_to_tensor(np.stack([frames[s][1] for s in sources]), device)
    tgt_t = np.stack([frames[t][0] for t in targets])
    preds = transplant(model, src_t, src_tk, frames_to_tensor(tgt_t, device))
    preds8 = np.stack([tensor_to_frames(p) for p in preds])
    outcomes: list[list[str | None]] = []
    measured, wanted, own = [], [], []
    for i, s in enumerate(sources):
        row: list[str | None] = []
        for j, t in enumerate(targets):
            if motions[s] is None or motions[t] is None:
                row.append(None)
                continue
            seen = measured_direction(tgt_t[j], preds8[i, j], motions[t])
            row.append(seen)
            measured.append(seen)
            wanted.append(motions[s].direction)
            own.append(motions[t].direction)
        outcomes.append(row)
    summary = agreement(measured, wanted)
    # Where source and target move differently: how often the prediction follows the target's own
    # motion instead (its scene gives it away, e.g. the side the hand is on): the latent was ignored.
    differ = [m == o for m, w, o in zip(measured, wanted, own, strict=True) if w != o]
    summary["follows_target_motion"] = float(np.mean(differ)) if differ else None
    summary["sources"], summary["targets"] = len(sources), len(targets)
    return TransplantResult(sources, targets, preds8, outcomes, summary)
