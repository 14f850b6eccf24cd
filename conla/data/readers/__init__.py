"""Dataset readers. Each yields :class:`~conla.data.clips.Clip` records (with a stable id, source,
instruction and class when known) and :class:`~conla.data.clips.Reject` records for inputs it had to
skip. Readers only list and check metadata; decoding happens later, in parallel."""

from __future__ import annotations

from conla.data.clips import Clip, Reject
from conla.data.config import DatasetConfig
from conla.data.readers.bridge import BridgeReader
from conla.data.readers.lerobot import LeRobotReader
from conla.data.readers.manifest import ManifestReader
from conla.data.readers.ssv2 import SSv2Reader

Record = Clip | Reject


def make_reader(cfg: DatasetConfig) -> SSv2Reader | BridgeReader | ManifestReader | LeRobotReader:
    """The one place a dataset format name becomes a reader."""
    name = cfg.dataset_name
    if cfg.format == "ssv2":
        return SSv2Reader(cfg.root, cfg.labels or "", cfg.annotations or "", name=name)
    if cfg.format == "bridge":
        return BridgeReader(cfg.root, camera=cfg.camera or "images0", name=name)
    if cfg.format == "lerobot":
        return LeRobotReader(cfg.root, camera=cfg.camera, name=name)
    return ManifestReader(
        cfg.manifest or "",
        root=cfg.root or None,
        name=name,
        segment_unit=cfg.segment_unit,
        columns=cfg.columns,
    )


__all__ = ["BridgeReader", "LeRobotReader", "ManifestReader", "Record", "SSv2Reader", "make_reader"]
