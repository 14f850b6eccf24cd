"""Linear probes: how linearly decodable a quantity is from an embedding, on clips the probe never saw.

The split is by clip (two pairs of one clip share a scene, so a random row split would let the probe
recognise the scene instead of the action), stratified by the clip's label where given, and
deterministic from the seed. Features are standardised with the training rows' statistics
(scikit-learn's ``StandardScaler`` fit on the training rows).

- :func:`logistic_probe`: multinomial logistic regression (scikit-learn, L2 penalty, lbfgs: convex and
  deterministic without a seed); test accuracy next to ``chance``, the accuracy of always answering the
  training majority class.
- :func:`ridge_probe`: ridge regression (scikit-learn); test R^2 per target dimension and their mean
  over dimensions that vary (0 is what predicting the training mean gives).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.linear_model import LogisticRegression, Ridge
from sklearn.metrics import r2_score
from sklearn.pipeline import Pipeline, make_pipeline
from sklearn.preprocessing import StandardScaler


class ProbeError(ValueError):
    """Too little data for a probe (fewer than two clips, one class, ...); the message says which."""


def group_split(
    groups: np.ndarray, strata: np.ndarray | None = None, test_fraction: float = 0.3, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Row indices (train, test): whole groups go to one side, about ``test_fraction`` of each stratum's
    groups to the test side (a stratum with one group stays in training).

    Not scikit-learn's group splitters: ``GroupShuffleSplit`` does not stratify, and
    ``StratifiedGroupKFold`` balances folds greedily without promising every stratum of two or more
    groups a place on both sides, which the class probes need."""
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


def _rows(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).reshape(len(x), -1)


def fit_logistic(x: np.ndarray, y: np.ndarray, *, l2: float, epochs: int) -> Pipeline:
    """Standardise, then multinomial logistic regression (L2 penalty, lbfgs) of the int labels ``y``.

    ``l2`` weighs the squared weights against the mean cross-entropy: the fit minimises
    ``mean CE + l2 * |W|^2`` (the bias is not penalised; ``l2 = 0``: no penalty). scikit-learn
    minimises ``C * sum CE + |W|^2 / 2``, the same objective with ``C = 1 / (2 * l2 * n)``; with two
    classes it fits one weight vector w for the softmax's ``(w / 2, -w / 2)``, so ``C = 1 / (l2 * n)``.
    ``epochs`` is the lbfgs iteration budget (``max_iter``): each iteration takes one full-batch
    gradient, as each of the gradient steps this budget used to count."""
    n, classes = len(x), len(np.unique(y))
    c = np.inf if l2 == 0 else 1.0 / ((2 if classes > 2 else 1) * l2 * n)
    model = make_pipeline(StandardScaler(), LogisticRegression(C=c, max_iter=epochs))
    with warnings.catch_warnings():
        # Stopping at the configured budget is the intended behaviour, not a fault to report.
        warnings.simplefilter("ignore", ConvergenceWarning)
        return model.fit(_rows(x), y)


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
    feats = _rows(x)
    pred = fit_logistic(feats[train], y_ids[train], l2=l2, epochs=epochs).predict(feats)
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
    """Ridge regression of ``y`` (N,) or (N, D) from standardised ``x`` (``l2`` is scikit-learn's
    ``alpha``: ``|y - Xw|^2 + l2 * |w|^2``, the intercept not penalised); test R^2 per dimension and
    their mean."""
    if len(train) < 2 or len(test) == 0:
        raise ProbeError("the probe needs at least 2 training rows and 1 test row")
    x = _rows(x)
    y = np.asarray(y, dtype=np.float64).reshape(len(x), -1)
    model = make_pipeline(StandardScaler(), Ridge(alpha=l2)).fit(x[train], y[train])
    pred = model.predict(x[test]).reshape(len(test), -1)
    scores = r2_score(y[test], pred, multioutput="raw_values")
    varies = ((y[test] - y[test].mean(0)) ** 2).sum(0) > 1e-12  # R^2 of a constant target is undefined
    r2 = [float(v) if ok else None for v, ok in zip(scores, varies, strict=True)]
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
