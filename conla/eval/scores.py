"""From one encoding pass to the numbers of the report: codebook, clustering, probes, reconstruction
and its baselines, and the counterfactual measure (:mod:`conla.eval.counterfactual`).

Each measurement that the data cannot support (one class, one clip, no recorded motion, no robot
actions) is reported as ``{"skipped": reason}`` instead of a number.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from conla.eval.config import ProbeConfig
from conla.eval.counterfactual import counterfactual_scores
from conla.eval.data import PairTable
from conla.eval.encode import Encoded
from conla.eval.metrics import codebook_stats, codes_vs_classes, sequence_ids
from conla.eval.motion import agreement
from conla.eval.probes import ProbeError, group_split, logistic_probe, one_hot, ridge_probe


def _probe(kind: str, x, y, groups, strata, cfg: ProbeConfig) -> dict[str, Any]:
    try:
        train, test = group_split(groups, strata, cfg.test_fraction, cfg.seed)
        if kind == "class":
            return logistic_probe(x, y, train, test, l2=cfg.l2, epochs=cfg.epochs)
        return ridge_probe(x, y, train, test, l2=cfg.ridge)
    except ProbeError as err:
        return {"skipped": str(err)}


def probe_scores(enc: Encoded, pairs: PairTable, codebook_size: int, cfg: ProbeConfig) -> dict[str, Any]:
    """The linear probes: the class from Z_a, Z_v and the codes; the true motion and action from the codes."""
    codes = one_hot(enc.codes, codebook_size)
    out: dict[str, Any] = {}
    lab = np.flatnonzero(pairs.class_id >= 0)
    classes, clips = pairs.class_id[lab], pairs.clip_id[lab]
    if len(np.unique(classes)) < 2:
        reason = {"skipped": "fewer than 2 action classes among the evaluated pairs"}
        out.update(class_from_z_a=reason, class_from_z_v=reason, class_from_codes=reason)
    else:
        out["class_from_z_a"] = _probe("class", enc.z_a[lab], classes, clips, classes, cfg)
        out["class_from_z_v"] = (
            _probe("class", enc.z_v[lab], classes, clips, classes, cfg)
            if enc.z_v is not None
            else {"skipped": "the model has no Z_v (disentangle is off, the LAPA variant)"}
        )
        out["class_from_codes"] = _probe("class", codes[lab], classes, clips, classes, cfg)
    known = np.array([i for i, m in enumerate(enc.motions) if m is not None], dtype=np.int64)
    if len(known) == 0:
        reason = {"skipped": "no pair has a recorded motion (motion_path); only the synthetic sample has one"}
        out.update(direction_from_codes=reason, motion_from_codes=reason)
    else:
        directions = np.array([enc.motions[i].direction for i in known])
        clips = pairs.clip_id[known]
        out["direction_from_codes"] = (
            _probe("class", codes[known], directions, clips, directions, cfg)
            if len(np.unique(directions)) > 1
            else {"skipped": "a single recorded direction"}
        )
        vectors = np.array([enc.motions[i].vector() for i in known])
        out["motion_from_codes"] = _probe("ridge", codes[known], vectors, clips, directions, cfg)
    acted = np.array([i for i, a in enumerate(pairs.action) if a is not None], dtype=np.int64)
    if len(acted) == 0:
        out["action_from_codes"] = {"skipped": "no pair has a robot action (Bridge data has them)"}
    else:
        actions = np.array([pairs.action[i] for i in acted], dtype=np.float64)
        strata = pairs.class_id[acted] if (pairs.class_id[acted] >= 0).all() else None
        out["action_from_codes"] = _probe("ridge", codes[acted], actions, pairs.clip_id[acted], strata, cfg)
    return out


def _chance_agreement(a: np.ndarray, b: np.ndarray) -> float:
    """The agreement of independent draws from the row distributions of ``a`` and ``b`` (N, T):
    the sum over distinct rows r of p_a(r) * p_b(r)."""
    ids = sequence_ids(np.concatenate([a, b]))
    size = ids.max() + 1
    return float(
        (np.bincount(ids[: len(a)], minlength=size) / len(a))
        @ (np.bincount(ids[len(a) :], minlength=size) / len(b))
    )


def reverse_code_agreement(codes: np.ndarray, reverse: np.ndarray) -> dict[str, Any]:
    """How often the code of (O_{t+k}, O_t) equals that of (O_t, O_{t+k}), whole and per token, and the
    agreement two independent codes with these marginals would have (``*_chance``).

    A latent of the motion should change when the motion is played backwards; one of the scene, or a
    collapsed codebook, does not. It needs no labels, so it can be measured on any video.
    """
    codes, reverse = np.asarray(codes), np.asarray(reverse)
    if len(codes) == 0:
        return {"n": 0, "sequence": None, "per_token": [], "sequence_chance": None, "per_token_chance": []}

    return {
        "n": len(codes),
        "sequence": float((codes == reverse).all(1).mean()),
        "per_token": (codes == reverse).mean(0).tolist(),
        "sequence_chance": _chance_agreement(codes, reverse),
        "per_token_chance": [
            _chance_agreement(codes[:, [p]], reverse[:, [p]]) for p in range(codes.shape[1])
        ],
    }


def reconstruction_scores(enc: Encoded) -> dict[str, Any]:
    known = sorted(enc.located_true)
    truth = [enc.motions[i].direction for i in known]
    return {
        "mse": float(enc.mse.mean()),
        "shuffled_latent_mse": float(enc.shuffled_mse.mean()),
        "copy_mse": float(enc.copy_mse.mean()),
        "copy_light_mse": float(enc.copy_light_mse.mean()),
        "mean_colour_mse": float(enc.mean_colour_mse.mean()),
        "reverse_code_agreement": reverse_code_agreement(enc.codes, enc.reverse_codes),
        # The measurement itself, on the true next frames: how far the direction metrics can be trusted.
        "locator": agreement([enc.located_true[i] for i in known], truth),
        # Does the model's own reconstruction move the object the recorded way?
        "direction": agreement([enc.located_recon[i] for i in known], truth),
    }


def all_scores(enc: Encoded, pairs: PairTable, codebook_size: int, cfg: ProbeConfig) -> dict[str, Any]:
    lab = pairs.class_id >= 0
    clustering = (
        codes_vs_classes(enc.codes[lab], pairs.class_id[lab], seed=cfg.seed)
        if len(np.unique(pairs.class_id[lab])) > 1
        else {"skipped": "fewer than 2 action classes among the evaluated pairs"}
    )
    return {
        "codebook": codebook_stats(enc.codes, codebook_size),
        "clustering": clustering,
        "probes": probe_scores(enc, pairs, codebook_size, cfg),
        "reconstruction": reconstruction_scores(enc),
        "counterfactual": counterfactual_scores(enc, pairs),
    }


def numeric_leaves(data: dict[str, Any], prefix: str = "") -> dict[str, float]:
    """``{"a": {"b": 0.5, "c": [1]}}`` -> ``{"a/b": 0.5}``: the numbers of a nested dict, for MLflow."""
    out: dict[str, float] = {}
    for key, value in data.items():
        name = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, dict):
            out.update(numeric_leaves(value, name))
        elif isinstance(value, bool):
            continue
        elif isinstance(value, int | float) and np.isfinite(value):
            out[name] = float(value)
    return out
