"""Codebook and clustering metrics of latent action codes: numpy and scikit-learn, no model.

- Codebook usage: the fraction of the K codes that occur; perplexity ``exp(H)`` of the code
  histogram (1 = one code for everything, K = all codes equally often), the same definition as the
  quantizer's training-time ``codebook/perplexity`` but over the whole evaluated set.
- Clustering against action classes: each distinct token sequence (or each code at one position) is a
  cluster. NMI is scikit-learn's (the mutual information over the arithmetic mean of the two
  entropies); purity is the share of pairs whose cluster's majority class is their class.
  Both grow with the number of clusters on small sets (singleton clusters are pure and "explain" any
  labelling), so :func:`cluster_scores` also reports them with the classes shuffled, the level a code
  that knows nothing reaches on the same set, and NMI adjusted for that chance level.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
from sklearn.metrics import normalized_mutual_info_score
from sklearn.metrics.cluster import contingency_matrix


def _as_ids(labels: np.ndarray) -> np.ndarray:
    """Any hashable labels (ints, strings, rows of a 2-D array) -> dense int ids 0..n-1."""
    labels = np.asarray(labels)
    if labels.ndim == 2:
        labels = sequence_ids(labels)
    return np.unique(labels, return_inverse=True)[1].reshape(-1)


def sequence_ids(tokens: np.ndarray) -> np.ndarray:
    """(N, T) token ids -> (N,) ids of the distinct rows (one cluster per latent action sequence)."""
    tokens = np.asarray(tokens)
    return np.unique(tokens, axis=0, return_inverse=True)[1].reshape(-1)


def contingency(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Counts table (clusters of ``a`` x clusters of ``b``)."""
    return contingency_matrix(_as_ids(a), _as_ids(b))


def entropy(counts: np.ndarray) -> float:
    """Entropy in nats of a histogram."""
    counts = np.asarray(counts, dtype=float).reshape(-1)
    total = counts.sum()
    if total <= 0:
        return 0.0
    p = counts[counts > 0] / total
    return float(-(p * np.log(p)).sum())


def nmi(clusters: np.ndarray, classes: np.ndarray) -> float:
    """Normalized mutual information in [0, 1]; 1 when one labelling determines the other."""
    if len(clusters) == 0:
        raise ValueError("nmi: no labels")
    score = normalized_mutual_info_score(_as_ids(classes), _as_ids(clusters))
    return float(np.clip(score, 0.0, 1.0))  # the division can land a rounding error above 1


def purity(clusters: np.ndarray, classes: np.ndarray) -> float:
    """Share of items whose cluster's most common class is their own class."""
    if len(clusters) == 0:
        raise ValueError("purity: no labels")
    table = contingency(clusters, classes)
    return float(table.max(1).sum() / table.sum())


def cluster_scores(clusters: np.ndarray, classes: np.ndarray, shuffles: int = 10, seed: int = 0) -> dict:
    """NMI and purity of ``clusters`` against ``classes``, the same with the classes shuffled (the level
    codes that know nothing reach with these cluster sizes), and ``nmi_adjusted`` =
    (NMI - shuffled) / (1 - shuffled): 0 at chance, 1 when the codes equal the classes (a Monte-Carlo
    estimate of the adjusted mutual information, since shuffling leaves both entropies unchanged)."""
    if shuffles < 1:
        raise ValueError(f"shuffles: must be >= 1, got {shuffles}")
    rng = np.random.default_rng(seed)
    classes = np.asarray(classes)
    shuffled = [rng.permutation(classes) for _ in range(shuffles)]
    score = nmi(clusters, classes)
    floor = float(np.mean([nmi(clusters, s) for s in shuffled]))
    return {
        "nmi": score,
        "purity": purity(clusters, classes),
        "nmi_shuffled": floor,
        "purity_shuffled": float(np.mean([purity(clusters, s) for s in shuffled])),
        "nmi_adjusted": float((score - floor) / (1 - floor)) if floor < 1 else 0.0,
        "clusters": int(len(np.unique(_as_ids(clusters)))),
        "classes": int(len(np.unique(classes))),
    }


def codes_vs_classes(tokens: np.ndarray, classes: np.ndarray, seed: int = 0) -> dict[str, dict]:
    """:func:`cluster_scores` for the whole token sequence and for each token position."""
    tokens = np.asarray(tokens)
    out = {"sequence": cluster_scores(sequence_ids(tokens), classes, seed=seed)}
    for p in range(tokens.shape[1]):
        out[f"position_{p}"] = cluster_scores(tokens[:, p], classes, seed=seed)
    return out


def codebook_stats(tokens: np.ndarray, codebook_size: int) -> dict[str, Any]:
    """Usage and perplexity of the codes, pooled over positions and per position; distinct sequences."""
    tokens = np.asarray(tokens)
    if tokens.ndim != 2 or len(tokens) == 0:
        raise ValueError(f"codebook_stats: expected (N, T) token ids with N > 0, got shape {tokens.shape}")
    if tokens.min() < 0 or tokens.max() >= codebook_size:
        raise ValueError(f"codebook_stats: token ids outside 0..{codebook_size - 1}")
    pooled = np.bincount(tokens.reshape(-1), minlength=codebook_size)
    per_position = [np.bincount(tokens[:, p], minlength=codebook_size) for p in range(tokens.shape[1])]
    sequences = Counter(tuple(int(v) for v in row) for row in tokens)
    return {
        "usage": float((pooled > 0).mean()),
        "perplexity": float(np.exp(entropy(pooled))),
        "codebook_size": int(codebook_size),
        "per_position": {
            "counts": [c.tolist() for c in per_position],
            "usage": [float((c > 0).mean()) for c in per_position],
            "perplexity": [float(np.exp(entropy(c))) for c in per_position],
        },
        "distinct_sequences": len(sequences),
        "sequence_perplexity": float(np.exp(entropy(np.array(list(sequences.values()))))),
        "top_sequences": [[list(s), n] for s, n in sequences.most_common(10)],
    }
