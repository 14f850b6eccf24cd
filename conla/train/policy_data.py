"""Stages 2 and 3's input: the latents table (stage 2) or the pairs table with actions (stage 3) as
rows of the current frame, the instruction and the target tokens, split into training and held-out
clips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from conla.config import ConfigError
from conla.data.frames import decode_column, decode_frame
from conla.data.pairs import stable_seed
from conla.data.tables import (
    ACTION_COLUMN,
    LATENT_COLUMN,
    POLICY_COLUMNS,
    latents_path,
    pairs_path,
    parquet_files,
)
from conla.train.policy_config import Stage2Config


def target_column(stage: int) -> str:
    return LATENT_COLUMN if stage == 2 else ACTION_COLUMN


def table_path(cfg: Stage2Config) -> Path | str:
    """Stage 2: ``<data.dir>/latents``; stage 3: ``<data.dir>/pairs``; a ConfigError otherwise."""
    return latents_path(cfg.data.dir) if cfg.STAGE == 2 else pairs_path(cfg.data.dir)


def split_clips(clip_ids: list[str], val_fraction: float, seed: int) -> set[str]:
    """The held-out clips: a stable hash of the clip id, so the split never depends on row order."""
    clips = sorted(set(clip_ids))
    if val_fraction <= 0:
        return set()
    # The clips with the lowest hashes: exactly round(fraction x clips), at least one.
    count = max(1, round(val_fraction * len(clips)))
    val = set(sorted(clips, key=lambda c: stable_seed("val", seed, c))[:count])
    if len(val) >= len(clips):
        raise ConfigError(
            f"data.val_fraction={val_fraction} leaves {len(clips) - len(val)} training and {len(val)} held-out clips "
            f"of {len(clips)}; use more clips or another val_fraction (0 turns evaluation off)"
        )
    return val


def policy_batch(
    batch: dict[str, np.ndarray], stage: int, val_clips: list[str], edges
) -> dict[str, np.ndarray]:
    """Ray Data UDF: rows of held-out clips dropped, ``frame_t`` decoded, targets as int64 tokens."""
    from conla.models.actions import ActionBins

    keep = ~np.isin(batch["clip_id"].astype(str), np.asarray(val_clips, dtype=str))
    idx = np.flatnonzero(keep)
    if stage == 2:
        targets = [np.asarray(batch[LATENT_COLUMN][i], dtype=np.int64) for i in idx]
        width = len(batch[LATENT_COLUMN][0])
    else:
        actions = (
            np.stack([np.asarray(batch[ACTION_COLUMN][i], dtype=np.float64) for i in idx])
            if len(idx)
            else None
        )
        targets = list(ActionBins(np.asarray(edges)).encode(actions)) if actions is not None else []
        width = len(edges) + 1
    return {
        "frame": decode_column(batch, "frame_t", idx),
        "instruction": np.asarray([str(batch["instruction"][i]) for i in idx], dtype=object),
        "target": np.stack(targets) if targets else np.zeros((0, width), np.int64),
    }


def policy_dataset(path: Path | str, stage: int, val_clips: set[str], edges):
    from conla.data.tables import quiet, read_parquet_blocks

    ds = read_parquet_blocks(str(path), columns=[*POLICY_COLUMNS, target_column(stage)])
    ds = ds.map_batches(
        policy_batch,
        fn_kwargs={"stage": stage, "val_clips": sorted(val_clips), "edges": edges},
        batch_format="numpy",
        batch_size=64,
    )
    return quiet(ds)


def load_rows(
    path: Path | str, clips: set[str] | None, exclude: set[str], target: str, limit: int
) -> dict[str, np.ndarray]:
    """Decoded frames, instructions and targets of the rows whose clip is in ``clips`` (all when None)
    and not in ``exclude``, at most ``limit``."""
    frames, instructions, targets, ids = [], [], [], []
    for f in parquet_files(path):
        table = pq.read_table(f, columns=[*POLICY_COLUMNS, target]).to_pylist()
        for row in table:
            clip = str(row["clip_id"])
            if (clips is not None and clip not in clips) or clip in exclude:
                continue
            frames.append(
                decode_frame(row["frame_t"], row["encoding"], int(row["height"]), int(row["width"]))
            )
            instructions.append(row["instruction"])
            targets.append(row[target])
            ids.append(clip)
            if len(frames) >= limit:
                break
        if len(frames) >= limit:
            break
    return {
        "frame": np.stack(frames),
        "instruction": instructions,
        "target": np.asarray(targets),
        "clip_id": ids,
    }
