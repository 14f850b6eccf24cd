"""The counterfactual measure: does an embedding follow a pair's motion or its scene?

The class probes ask whether an embedding *predicts* the class, and a static cue can answer that: in
the synthetic sample the hand starts on the side opposite to the push, so one frame already tells the
direction, and an embedding of the scene alone passes a class probe. A counterfactual set
(:mod:`conla.data.counterfactual`) varies the scene and the motion one at a time instead, and records
a ``scene_id`` and a ``motion_id`` in each clip's ``motion.json``. Two evaluated pairs taken at the same
frames (t, t+k) are then related in one of three ways:

- ``same_motion_other_scene``: the same motion draws (direction, span, start offsets, tremor) in
  another scene;
- ``same_scene_other_motion``: the same scene draws with a motion in another direction;
- ``other_scene_other_motion``: neither; the level of two unrelated pairs.

Pairs at different frames are not compared: the object is elsewhere along its path there, so even a
perfect motion embedding may differ. For each embedding (``Z_a``, ``Z_v``, the quantized latent) the
measure is the mean cosine similarity of each relation, and ``difference`` = same motion - same
scene: above 0 the embedding follows the motion (what ``Z_a`` should do), below 0 the scene (what
``Z_v`` should do). The static cue does not help here, since it belongs to the motion draws: a ``Z_v``
that encodes the hand's side comes out alike for same-motion pairs and so shows a positive
difference. For the codes it adds ``identical``, the share of pairs whose 4-token code is the same,
and ``token_agreement``, the share of equal tokens.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from conla.eval.data import PairTable
from conla.eval.encode import Encoded
from conla.eval.motion import read_motion

RELATIONS = ("same_motion_other_scene", "same_scene_other_motion", "other_scene_other_motion")


def pair_ids(motion_paths: list[str | None]) -> list[tuple[str, str, str] | None]:
    """(group, scene_id, motion_id) of each pair from its ``motion.json``, None where it has none."""
    out: list[tuple[str, str, str] | None] = []
    for path in motion_paths:
        m = read_motion(str(path)) if path else None
        if m is None or "scene_id" not in m or "motion_id" not in m:
            out.append(None)
        else:
            out.append((str(m.get("group", "")), str(m["scene_id"]), str(m["motion_id"])))
    return out


def relation_values(
    frames: np.ndarray,
    scene: np.ndarray,
    motion: np.ndarray,
    pairwise: Callable[[np.ndarray], np.ndarray],
) -> dict[str, np.ndarray]:
    """``pairwise(rows)`` (a rows x rows matrix) at every pair of rows i < j with equal ``frames``,
    split by the relation of their ``scene`` and ``motion`` ids."""
    out: dict[str, list[np.ndarray]] = {r: [] for r in RELATIONS}
    for key in np.unique(frames):
        rows = np.flatnonzero(frames == key)
        values = pairwise(rows)
        same_scene = scene[rows][:, None] == scene[rows][None]
        same_motion = motion[rows][:, None] == motion[rows][None]
        upper = np.triu(np.ones((len(rows), len(rows)), dtype=bool), 1)
        out["same_motion_other_scene"].append(values[upper & same_motion & ~same_scene])
        out["same_scene_other_motion"].append(values[upper & same_scene & ~same_motion])
        out["other_scene_other_motion"].append(values[upper & ~same_scene & ~same_motion])
    return {r: np.concatenate(v) if v else np.zeros(0) for r, v in out.items()}


def cosine_matrix(x: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """The pairwise cosine similarities of the rows of ``x`` (N, D), as :func:`relation_values` takes them."""
    x = np.asarray(x, dtype=np.float64)
    unit = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    return lambda rows: unit[rows] @ unit[rows].T


def _means(values: dict[str, np.ndarray]) -> dict[str, float | None]:
    return {r: float(v.mean()) if len(v) else None for r, v in values.items()}


def similarity_scores(
    x: np.ndarray, frames: np.ndarray, scene: np.ndarray, motion: np.ndarray
) -> dict[str, Any]:
    """Mean cosine similarity per relation, and ``difference`` = same motion - same scene."""
    out: dict[str, Any] = _means(relation_values(frames, scene, motion, cosine_matrix(x)))
    a, b = out["same_motion_other_scene"], out["same_scene_other_motion"]
    out["difference"] = None if a is None or b is None else a - b
    return out


def code_scores(
    codes: np.ndarray, quantized: np.ndarray, frames: np.ndarray, scene: np.ndarray, motion: np.ndarray
) -> dict[str, Any]:
    """:func:`similarity_scores` of the quantized vectors, and per relation the share of identical
    4-token codes (``identical``) and of equal tokens (``token_agreement``)."""
    codes = np.asarray(codes)

    def equal(rows: np.ndarray) -> np.ndarray:
        return codes[rows][:, None, :] == codes[rows][None, :, :]

    out = similarity_scores(quantized, frames, scene, motion)
    out["identical"] = _means(relation_values(frames, scene, motion, lambda rows: equal(rows).all(-1)))
    out["token_agreement"] = _means(relation_values(frames, scene, motion, lambda rows: equal(rows).mean(-1)))
    return out


def counterfactual_scores(enc: Encoded, pairs: PairTable) -> dict[str, Any]:
    """``metrics["counterfactual"]``: the measure on the evaluated pairs that carry scene and motion
    ids, or ``{"skipped": reason}``."""
    ids = pair_ids(pairs.motion_path)
    known = np.array([i for i, v in enumerate(ids) if v is not None], dtype=np.int64)
    if len(known) == 0:
        return {
            "skipped": "no evaluated pair has a scene_id / motion_id; a counterfactual set has them "
            "(conla generate-sample OUT --counterfactual GROUPS)"
        }
    group = np.array([ids[i][0] for i in known])
    scene = np.array([ids[i][1] for i in known])
    motion = np.array([ids[i][2] for i in known])
    frames = np.array([f"{pairs.index_t[i]}:{pairs.index_tk[i]}" for i in known])
    counts = {r: len(v) for r, v in relation_values(frames, scene, motion, _zeros).items()}
    if not counts["same_motion_other_scene"] or not counts["same_scene_other_motion"]:
        return {
            "skipped": "no two evaluated pairs at the same (t, t+k) share a motion, or a scene; prepare "
            "the set with pairs.sampling=uniform (every clip then gives the same starts)",
            "pairs": len(known),
        }
    return {
        "pairs": len(known),
        "groups": len(np.unique(group)),
        "n": counts,
        "z_a": similarity_scores(enc.z_a[known], frames, scene, motion),
        "z_v": (
            similarity_scores(enc.z_v[known], frames, scene, motion)
            if enc.z_v is not None
            else {"skipped": "the model has no Z_v (disentangle is off, the LAPA variant)"}
        ),
        "codes": code_scores(enc.codes[known], enc.z_q[known], frames, scene, motion),
    }


def _zeros(rows: np.ndarray) -> np.ndarray:
    return np.zeros((len(rows), len(rows)))
