"""The pictures of ``conla evaluate``, written as PNG files (matplotlib, Agg backend).

- ``tsne.png``: 2-D t-SNE (scikit-learn, after PCA to 50 dimensions) of the latent action embeddings
  ``Z_a`` (and of ``Z_v`` beside it), one colour per action class (the paper's Fig. 6); PCA alone for
  fewer than 5 points, and the title says so.
- ``transplant.png``: the Fig. 5 grid: each row a source pair's latent, decoded on each target's O_t.
- ``reconstruction.png``: rows of (O_t | O_{t+k} | prediction), as the training-time grids.
- ``codebook.png``: code histograms per token position; ``codes_by_class.png``: for each position, the
  share of each class's pairs that get each code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sklearn.decomposition import PCA
from sklearn.manifold import TSNE
from threadpoolctl import threadpool_limits

MAX_LEGEND_CLASSES = 20


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _short(name: str | None, n: int = 40) -> str:
    name = name or "?"
    return name if len(name) <= n else name[: n - 1] + "…"


def stratified_subset(classes: np.ndarray, per_class: int, max_points: int, seed: int) -> np.ndarray:
    """Up to ``per_class`` random rows of each class (the paper: 100 clips per category), at most
    ``max_points`` in all, sorted."""
    rng = np.random.default_rng(seed)
    picks = [rng.permutation(np.flatnonzero(classes == c))[:per_class] for c in np.unique(classes)]
    rows = np.concatenate(picks) if picks else np.zeros(0, np.int64)
    if len(rows) > max_points:
        rows = rng.choice(rows, size=max_points, replace=False)
    return np.sort(rows)


def pca(x: np.ndarray, dims: int) -> np.ndarray:
    """(N, dims) principal component scores; zero columns beyond the N or F components there are."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:  # no spread to decompose (scikit-learn would divide by N - 1 = 0)
        return np.zeros((len(x), dims))
    # The full SVD: scikit-learn's "auto" picks a randomized solver for large inputs, unseeded here.
    out = PCA(n_components=min(dims, *x.shape), svd_solver="full").fit_transform(x)
    if out.shape[1] < dims:
        out = np.pad(out, ((0, 0), (0, dims - out.shape[1])))
    return out


def embed_2d(x: np.ndarray, perplexity: float = 30.0, seed: int = 0) -> tuple[np.ndarray, str]:
    """(N, 2) coordinates and the method used: t-SNE (after PCA to 50 dimensions) or PCA."""
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    if len(x) < 5:
        return pca(x, 2), "PCA (fewer than 5 points)"
    reduced = pca(x, min(50, x.shape[1], len(x)))
    p = float(min(perplexity, max(2.0, (len(x) - 1) / 3)))
    # One thread: on a busy machine the OpenMP threads of the Barnes-Hut gradient spin against each
    # other (96 points took 20 s with 2 threads on 2 shared cores, 0.4 s with 1; 2000 points 18 s).
    with threadpool_limits(1):
        xy = TSNE(n_components=2, perplexity=p, init="pca", random_state=seed).fit_transform(reduced)
    return xy, f"t-SNE (perplexity {p:.0f})"


def _class_colours(classes: np.ndarray) -> dict[int, tuple]:
    plt = _plt()
    ids, counts = np.unique(classes, return_counts=True)
    top = [int(c) for _, c in sorted(zip(-counts, ids, strict=True))][:MAX_LEGEND_CLASSES]
    cmap = plt.get_cmap("tab20" if len(top) > 10 else "tab10")
    return {c: cmap(i % cmap.N) for i, c in enumerate(top)}


def plot_tsne(
    panels: dict[str, np.ndarray],
    classes: np.ndarray,
    names: dict[int, str],
    path: Path,
    *,
    perplexity: float = 30.0,
    seed: int = 0,
) -> Path:
    """One scatter per embedding in ``panels`` ({"Z_a (action)": (N, F), ...}), coloured by class."""
    plt = _plt()
    colours = _class_colours(classes)
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels) + 2.4, 4.8), squeeze=False)
    for ax, (title, x) in zip(axes[0], panels.items(), strict=True):
        xy, method = embed_2d(x, perplexity, seed)
        other = ~np.isin(classes, list(colours))
        if other.any():
            ax.scatter(xy[other, 0], xy[other, 1], s=8, c="lightgrey", label="other classes")
        for c, colour in colours.items():
            sel = classes == c
            ax.scatter(xy[sel, 0], xy[sel, 1], s=12, color=colour, label=_short(names.get(c, str(c))))
        ax.set_title(f"{method} of {title}\n{len(x)} pairs", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_transplant(
    sources: list[tuple[np.ndarray, np.ndarray]],
    targets: list[np.ndarray],
    predictions: np.ndarray,
    source_labels: list[str],
    outcomes: list[list[str | None]],
    wanted: list[str | None],
    path: Path,
) -> Path:
    """Row 0: the targets' O_t. Row s: source s's (O_t, O_{t+k}), then its latent decoded on each target,
    labelled with the direction measured there (green: the source's direction, red: another). Drawn as
    one mosaic image with text on it (a subplot per cell is slow for large grids)."""
    plt = _plt()
    size = targets[0].shape[0]
    band, gap = max(12, size // 5), 2  # a label band above each row, white gaps between cells
    rows, cols = 1 + len(sources), 2 + len(targets)
    cell_w, cell_h = size + gap, size + band + gap
    mosaic = np.full((rows * cell_h, cols * cell_w, 3), 255, np.uint8)
    labels: list[tuple[int, int, str, str]] = []  # (x, y, text, colour)

    def put(r: int, c: int, image: np.ndarray, text: str = "", colour: str = "black") -> None:
        y, x = r * cell_h + band, c * cell_w
        mosaic[y : y + size, x : x + size] = image
        if text:
            labels.append((x + size // 2, y - 2, text, colour))

    for j, frame in enumerate(targets):
        put(0, 2 + j, frame, f"target {j}")
    labels += [
        (size // 2, band + size // 2, "source O_t", "black"),
        (cell_w + size // 2, band + size // 2, "source O_t+k", "black"),
    ]
    for i, (o_t, o_tk) in enumerate(sources):
        put(1 + i, 0, o_t)
        put(1 + i, 1, o_tk)
        # The source's label spans its two frames.
        labels.append((cell_w - gap // 2, (1 + i) * cell_h + band - 2, _short(source_labels[i], 34), "black"))
        for j in range(len(targets)):
            seen = outcomes[i][j]
            put(1 + i, 2 + j, predictions[i, j], seen or "", "green" if seen == wanted[i] else "red")
    scale = max(1.0, 96 / size)  # small frames are shown larger
    dpi = 100
    fig = plt.figure(figsize=(mosaic.shape[1] * scale / dpi, mosaic.shape[0] * scale / dpi + 0.3), dpi=dpi)
    ax = fig.add_axes((0, 0, 1, mosaic.shape[0] / (mosaic.shape[0] + 0.3 * dpi / scale)))
    ax.imshow(mosaic, interpolation="nearest")
    ax.axis("off")
    for x, y, text, colour in labels:
        ax.text(x, y, text, ha="center", va="bottom", fontsize=6.5, color=colour)
    fig.suptitle("latent transplant: each row's latent action decoded on every target", fontsize=9, y=0.995)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def save_reconstructions(o_t: np.ndarray, o_tk: np.ndarray, pred: np.ndarray, path: Path) -> Path:
    """uint8 (N, H, W, 3) frames -> rows of (O_t | O_{t+k} | prediction), the layout of the training
    grids (:func:`conla.data.frames.reconstruction_grid`), at the frames' own resolution."""
    import cv2

    from conla.data.frames import frames_to_tensor, reconstruction_grid

    grid = reconstruction_grid(*(frames_to_tensor(a, "cpu") for a in (o_t, o_tk, pred)), n=len(o_t))
    if not cv2.imwrite(str(path), grid[..., ::-1]):
        raise OSError(f"could not write {path}")
    return path


def plot_codebook(stats: dict, path: Path) -> Path:
    plt = _plt()
    counts = np.array(stats["per_position"]["counts"])
    fig, ax = plt.subplots(figsize=(6, 3))
    width = 0.8 / counts.shape[0]
    for p in range(counts.shape[0]):
        ax.bar(np.arange(counts.shape[1]) + p * width, counts[p], width=width, label=f"token {p}")
    ax.set_xlabel("code")
    ax.set_ylabel("pairs")
    ax.set_title(
        f"codebook usage {stats['usage']:.2f}, perplexity {stats['perplexity']:.2f} of {stats['codebook_size']}, "
        f"{stats['distinct_sequences']} sequences",
        fontsize=9,
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_codes_by_class(
    codes: np.ndarray, classes: np.ndarray, names: dict[int, str], codebook_size: int, path: Path
) -> Path:
    """Per position, a (class x code) heatmap of each class's share of pairs per code: a pure code has
    one bright cell per row, a code blind to the class has the same row everywhere."""
    plt = _plt()
    shown = list(_class_colours(classes))
    positions = codes.shape[1]
    fig, axes = plt.subplots(
        1, positions, figsize=(2.6 + 1.6 * positions, 1.0 + 0.28 * len(shown)), squeeze=False
    )
    for p, ax in enumerate(axes[0]):
        table = np.zeros((len(shown), codebook_size))
        for r, c in enumerate(shown):
            table[r] = np.bincount(codes[classes == c, p], minlength=codebook_size)
        table /= np.maximum(table.sum(1, keepdims=True), 1)
        ax.imshow(table, vmin=0, vmax=1, cmap="viridis", aspect="auto")
        ax.set_title(f"token {p}", fontsize=8)
        ax.set_xticks(range(codebook_size))
        ax.tick_params(labelsize=6)
        ax.set_yticks(range(len(shown)))
        ax.set_yticklabels([_short(names.get(c, str(c)), 40) for c in shown] if p == 0 else [])
    fig.suptitle("share of each class's pairs per code", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
