"""The evaluated pairs: a seeded subset of a prepared ``pairs/`` Parquet, read file by file.

The metadata columns (ids, classes, actions, motion paths) are read for every row first, without the
frames; only the selected rows' frames are then read and decoded, so the memory held is that of one
Parquet file plus ``max_pairs`` pairs of uint8 frames.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pyarrow.parquet as pq

from conla.data.frames import decode_frame
from conla.data.tables import EVAL_FRAME_COLUMNS, EVAL_META_COLUMNS, pairs_path, parquet_files


@dataclass
class PairTable:
    """Metadata of the selected pairs, in the order the frames come back (row i <-> frames i)."""

    clip_id: np.ndarray  # str
    index_t: np.ndarray
    index_tk: np.ndarray
    class_id: np.ndarray  # int, -1 where the pair has no class
    class_name: list[str | None]
    action: list[list[float] | None]
    motion_path: list[str | None]
    file: np.ndarray  # which Parquet file
    row: np.ndarray  # row within it
    total: int  # pairs in the dataset before selection

    def __len__(self) -> int:
        return len(self.clip_id)


def _column(table, name: str, n: int) -> list:
    return table.column(name).to_pylist() if name in table.column_names else [None] * n


def read_pairs(data_dir: str, max_pairs: int, seed: int) -> PairTable:
    """Every pair's metadata, reduced to a seeded random ``max_pairs`` subset when there are more."""
    files = parquet_files(pairs_path(data_dir))
    parts = []
    for i, f in enumerate(files):
        names = pq.ParquetFile(f).schema_arrow.names
        t = pq.read_table(f, columns=[c for c in EVAL_META_COLUMNS if c in names])
        parts.append((i, t))
    clip, it, itk, cid, cname, action, motion, file, row = ([] for _ in range(9))
    for i, t in parts:
        n = t.num_rows
        clip += [str(c) for c in _column(t, "clip_id", n)]
        it += _column(t, "index_t", n)
        itk += _column(t, "index_tk", n)
        cid += [-1 if c is None else int(c) for c in _column(t, "class_id", n)]
        cname += _column(t, "class_name", n)
        action += _column(t, "action", n)
        motion += _column(t, "motion_path", n)
        file += [i] * n
        row += list(range(n))
    total = len(clip)
    keep = np.arange(total)
    if total > max_pairs:
        keep = np.sort(np.random.default_rng(seed).choice(total, size=max_pairs, replace=False))

    def pick(values):
        return [values[k] for k in keep]

    return PairTable(
        clip_id=np.array(pick(clip), dtype=str),
        index_t=np.array([-1 if v is None else v for v in pick(it)], dtype=np.int64),
        index_tk=np.array([-1 if v is None else v for v in pick(itk)], dtype=np.int64),
        class_id=np.array(pick(cid), dtype=np.int64),
        class_name=pick(cname),
        action=pick(action),
        motion_path=pick(motion),
        file=np.array(pick(file), dtype=np.int64),
        row=np.array(pick(row), dtype=np.int64),
        total=total,
    )


def iter_frames(
    data_dir: str, pairs: PairTable, batch_size: int
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(positions in ``pairs``, O_t, O_{t+k}) batches of uint8 (B, H, W, 3) RGB frames, in ``pairs`` order."""
    files = parquet_files(pairs_path(data_dir))
    pending: list[tuple[int, np.ndarray, np.ndarray]] = []
    for i, f in enumerate(files):
        where = np.flatnonzero(pairs.file == i)
        if len(where) == 0:
            continue
        t = pq.read_table(f, columns=EVAL_FRAME_COLUMNS).take(pairs.row[where])
        cols = {c: t.column(c).to_pylist() for c in EVAL_FRAME_COLUMNS}
        for j, pos in enumerate(where):
            h, w, enc = int(cols["height"][j]), int(cols["width"][j]), cols["encoding"][j]
            pending.append(
                (
                    int(pos),
                    decode_frame(cols["frame_t"][j], enc, h, w),
                    decode_frame(cols["frame_tk"][j], enc, h, w),
                )
            )
            if len(pending) == batch_size:
                yield _stack(pending)
                pending = []
    if pending:
        yield _stack(pending)


def _stack(items: list[tuple[int, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (
        np.array([p for p, _, _ in items], dtype=np.int64),
        np.stack([a for _, a, _ in items]),
        np.stack([b for _, _, b in items]),
    )
