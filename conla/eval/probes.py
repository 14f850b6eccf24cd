"""Linear probes: how linearly decodable a quantity is from an embedding, on clips the probe never saw.

The split is by clip (two pairs of one clip share a scene, so a random row split would let the probe
recognise the scene instead of the action), stratified by the clip's label where given, and
deterministic from the seed. Features are standardised with the training rows' statistics.

- :func:`logistic_probe`: multinomial logistic regression (numpy, full-batch accelerated gradient
  descent from zero, L2 penalty: deterministic without a seed); test accuracy next to ``chance``, the
  accuracy of always answering the training majority class.
- :func:`ridge_probe`: ridge regression (closed form, numpy); test R^2 per target dimension and their
  mean over dimensions that vary (0 is what predicting the training mean gives).
"""

from __future__ import annotations

from typing import Any

import numpy as np


class ProbeError(ValueError):
    """Too little data for a probe (fewer than two clips, one class, ...); the message says which."""


def group_split(
    groups: np.ndarray, strata: np.ndarray | None = None, test_fraction: float = 0.3, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Row indices (train, test): whole groups go to one side, about ``test_fraction`` of each stratum's
    groups to the test side (a stratum with one group stays in training)."""
    groups = np.asarray(groups).astype(str)
    names = np.unique(groups)  # sorted: the split does not depend on row order
    if len(names) < 2:
        raise ProbeError(f"a split by clip needs at least 2 clips, got {len(names)}")
    if strata is None:
        label = {g: "" for g in names}
    else:
        strata = np.asarray(strata).astype(str)
        label = {}
        for g in names:
            values, counts = np.unique(strata[groups == g], return_counts=True)
            label[g] = values[counts.argmax()]
    rng = np.random.default_rng(seed)
    test: set[str] = set()
    for s in sorted(set(label.values())):
        members = [g for g in names if label[g] == s]
        if len(members) < 2:
            continue
        k = int(np.clip(round(test_fraction * len(members)), 1, len(members) - 1))
        test.update(rng.permutation(members)[:k].tolist())
    if not test:  # every stratum had a single group: split the groups themselves
        k = int(np.clip(round(test_fraction * len(names)), 1, len(names) - 1))
        test.update(rng.permutation(names)[:k].tolist())
    is_test = np.isin(groups, sorted(test))
    return np.flatnonzero(~is_test), np.flatnonzero(is_test)


def _standardise(x: np.ndarray, train: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    mean = x[train].mean(0)
    std = x[train].std(0)
    return (x - mean) / np.where(std > 1e-8, std, 1.0)


def _lipschitz(a: np.ndarray, iters: int = 30) -> float:
    """Largest eigenvalue of ``a.T @ a`` (power iteration from a fixed start: deterministic)."""
    v = np.ones(a.shape[1], dtype=a.dtype) / np.sqrt(a.shape[1])
    value = 0.0
    for _ in range(iters):
        w = a.T @ (a @ v)
        value = float(np.linalg.norm(w))
        if value == 0.0:
            return 0.0
        v = w / value
    return value


def fit_softmax(a: np.ndarray, y: np.ndarray, classes: int, *, l2: float, epochs: int) -> np.ndarray:
    """Multinomial logistic regression weights (features + 1 bias row, classes) by Nesterov-accelerated
    gradient descent from zero, with step 1 / L (L bounds the curvature of the mean cross-entropy,
    whose softmax Hessian is at most 1/2 per direction, plus the penalty). Convex, deterministic."""
    n = len(a)
    ab = np.hstack([a, np.ones((n, 1), dtype=a.dtype)])
    target = np.zeros((n, classes), dtype=a.dtype)
    target[np.arange(n), y] = 1.0
    penalty = np.ones((ab.shape[1], 1), dtype=a.dtype)
    penalty[-1] = 0.0  # no penalty on the bias
    step = 1.0 / (1.1 * 0.5 * _lipschitz(ab) / n + 2 * l2 + 1e-12)
    w = v = np.zeros((ab.shape[1], classes), dtype=a.dtype)
    t = 1.0
    for _ in range(epochs):
        logits = ab @ v
        logits -= logits.max(1, keepdims=True)
        p = np.exp(logits)
        p /= p.sum(1, keepdims=True)
        grad = ab.T @ (p - target) / n + 2 * l2 * penalty * v
        w_next = v - step * grad
        t_next = (1 + np.sqrt(1 + 4 * t * t)) / 2
        v = w_next + ((t - 1) / t_next) * (w_next - w)
        w, t = w_next, t_next
    return w


def logistic_probe(
    x: np.ndarray,
    y: np.ndarray,
    train: np.ndarray,
    test: np.ndarray,
    *,
    l2: float = 1e-3,
    epochs: int = 300,
) -> dict[str, Any]:
    """Fit on ``train`` rows, score on ``test`` rows; labels may be any hashable values."""
    if len(train) == 0 or len(test) == 0:
        raise ProbeError("the probe needs rows on both sides of the split")
    classes, y_ids = np.unique(np.asarray(y).astype(str), return_inverse=True)
    y_ids = y_ids.reshape(-1)
    if len(np.unique(y_ids[train])) < 2:
        raise ProbeError("the training rows hold a single class; nothing to discriminate")
    feats = _standardise(x, train).astype(np.float32)
    if feats.shape[1] > len(train):
        # The penalised weights lie in the span of the training rows (representer theorem), so fitting
        # in that basis gives the same predictions with at most n_train features instead of T * width.
        _, sv, vt = np.linalg.svd(feats[train], full_matrices=False)
        feats = feats @ vt[sv > 1e-6 * sv[0]].T
    w = fit_softmax(feats[train], y_ids[train], len(classes), l2=l2, epochs=epochs)
    pred = (np.hstack([feats, np.ones((len(feats), 1), np.float32)]) @ w).argmax(1)
    majority = np.bincount(y_ids[train]).argmax()
    return {
        "train_accuracy": float((pred[train] == y_ids[train]).mean()),
        "test_accuracy": float((pred[test] == y_ids[test]).mean()),
        "chance": float((y_ids[test] == majority).mean()),
        "n_train": int(len(train)),
        "n_test": int(len(test)),
        "classes": int(len(classes)),
    }


def ridge_probe(
    x: np.ndarray, y: np.ndarray, train: np.ndarray, test: np.ndarray, *, l2: float = 1.0
) -> dict[str, Any]:
    """Ridge regression of ``y`` (N,) or (N, D) from ``x``; test R^2 per dimension and their mean."""
    if len(train) < 2 or len(test) == 0:
        raise ProbeError("the probe needs at least 2 training rows and 1 test row")
    feats = _standardise(x, train)
    y = np.asarray(y, dtype=np.float64).reshape(len(feats), -1)
    y_mean = y[train].mean(0)
    a, t = feats[train], y[train] - y_mean
    if a.shape[1] <= a.shape[0]:
        w = np.linalg.solve(a.T @ a + l2 * np.eye(a.shape[1]), a.T @ t)
    else:  # dual form: fewer rows than features
        w = a.T @ np.linalg.solve(a @ a.T + l2 * np.eye(a.shape[0]), t)
    pred = feats[test] @ w + y_mean
    resid = ((y[test] - pred) ** 2).sum(0)
    total = ((y[test] - y[test].mean(0)) ** 2).sum(0)
    r2 = [float(1 - r / s) if s > 1e-12 else None for r, s in zip(resid, total, strict=True)]
    valid = [v for v in r2 if v is not None]
    return {
        "test_r2": float(np.mean(valid)) if valid else None,
        "test_r2_per_dim": r2,
        "n_train": int(len(train)),
        "n_test": int(len(test)),
    }


def one_hot(tokens: np.ndarray, codebook_size: int) -> np.ndarray:
    """(N, T) code ids -> (N, T * K) one-hot features. A linear function of the quantized latent is a
    linear function of these (the quantized vector is an affine map of the chosen code), so a probe
    on them measures what the quantized latent holds linearly."""
    tokens = np.asarray(tokens)
    out = np.zeros((len(tokens), tokens.shape[1], codebook_size), dtype=np.float32)
    np.put_along_axis(out, tokens[..., None], 1.0, axis=2)
    return out.reshape(len(tokens), -1)
