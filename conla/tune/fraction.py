"""Data-fraction subsets for the data-scaling study (the paper's Table 4), cut from one prepared folder.

A subset keeps the pairs of the clips that ``conla prepare dataset.fraction=f`` would keep: the same
hash (:func:`conla.data.prepare.in_fraction`) over the same clip ids with the prepare run's
``dataset.fraction_seed``, so 0.1 lies inside 0.5, and the pairs of a kept clip are the very pairs the
full run decoded. Nothing is decoded again: the Parquet rows are filtered and copied once into the
sweep's ``data/`` folder and reused by later runs. The class vocabulary of the full folder is kept
(counts recomputed), so class ids mean the same in every subset. The prepared folder and the sweep's
own folder, where the subsets go, may each be in an object store (``s3://...``).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.fs as pafs
import pyarrow.parquet as pq
import yaml

from conla import storage
from conla.config import ConfigError, read_yaml
from conla.data.prepare import in_fraction, write_classes
from conla.data.tables import pairs_path

MARKER = "subset.json"  # written last: a folder without it is incomplete and is rebuilt


def prepared_fraction(source: Path | str) -> tuple[float, int, int | None]:
    """(fraction, fraction_seed, max_clips) the prepare run of ``source`` used (1.0, 0, None if unknown)."""
    config = storage.join(source, "config.yaml")
    if storage.is_remote(source):
        data = yaml.safe_load(storage.read_text(config)) if storage.is_file(config) else {}
    else:
        data = read_yaml(config) if Path(config).is_file() else {}
    dataset = (data or {}).get("dataset") or {}
    return float(dataset.get("fraction", 1.0)), int(dataset.get("fraction_seed", 0)), dataset.get("max_clips")


def _pair_files(source: Path | str) -> list[str]:
    return storage.list_files(pairs_path(str(source)), ".parquet")


def _signature(source: Path | str) -> list[list[Any]]:
    """Name, size and modification time (whole seconds) of each pair file: a changed source rebuilds."""
    fs, _ = storage.resolve(source)
    infos = fs.get_file_info([storage.resolve(f)[1] for f in _pair_files(source)])
    return [
        [i.base_name, int(i.size), int(i.mtime.timestamp()) if i.mtime else 0]
        for i in infos
        if i.type == pafs.FileType.File
    ]


def subset_dir(root: Path | str, source: Path | str, fraction: float) -> str:
    return storage.join(root, f"{storage.name(source)}-fraction-{fraction:g}")


def fraction_subset(source: str | Path, fraction: float, root: str | Path) -> Path | str:
    """The prepared folder of ``fraction`` of ``source``'s clips: ``source`` itself at its own fraction,
    else ``root/<name>-fraction-<f>`` (built once, reused while ``source`` is unchanged). ``root`` may
    be in an object store: the subset is cut into a local folder and uploaded, its marker last."""
    source = str(source).rstrip("/") if storage.is_remote(source) else Path(source).resolve()
    have, seed, max_clips = prepared_fraction(source)
    if fraction > have + 1e-12:
        raise ConfigError(
            f"data.fraction={fraction:g}: {source} holds only the {have:g} subset; prepare a larger fraction "
            "(conla prepare dataset.fraction=1.0) and point data.dir at it"
        )
    if abs(fraction - have) < 1e-12:
        return source
    if max_clips is not None:
        raise ConfigError(
            f"data.fraction: {source} was prepared with dataset.max_clips={max_clips}, so its clips are not "
            "a hashed subset; prepare without max_clips for a data-fraction sweep"
        )
    remote = storage.is_remote(root)
    out = subset_dir(root if remote else Path(root).resolve(), source, fraction)
    wanted = {"source": str(source), "fraction": fraction, "fraction_seed": seed, "files": _signature(source)}
    marker = storage.join(out, MARKER)
    if storage.is_file(marker) and json.loads(storage.read_text(marker)).get("key") == wanted:
        return out if remote else Path(out)
    storage.delete(out)
    if remote:
        with tempfile.TemporaryDirectory(prefix="conla-subset-") as tmp:
            summary = _cut(source, fraction, seed, Path(tmp) / "subset")
            storage.upload_dir(Path(tmp) / "subset", out)
    else:
        summary = _cut(source, fraction, seed, Path(out))
    storage.write_whole(marker, json.dumps({"key": wanted, **summary}, indent=2).encode())  # last
    return out if remote else Path(out)


def _cut(source: Path | str, fraction: float, seed: int, out: Path) -> dict[str, Any]:
    """Write the subset's pairs, classes.json and summary.json into the local folder ``out``; its summary."""
    (out / "pairs").mkdir(parents=True)
    clip_ids: list[str] = []
    class_ids: list[int] = []
    for path in _pair_files(source):
        writer = None
        opened = storage.open_input(path) if storage.is_remote(path) else path
        for batch in pq.ParquetFile(opened).iter_batches(batch_size=512):
            ids = batch.column("clip_id").to_pylist()
            keep = pa.array([in_fraction(str(c), fraction, seed) for c in ids])
            kept = pa.Table.from_batches([batch]).filter(keep)
            if not kept.num_rows:
                continue
            if writer is None:
                writer = pq.ParquetWriter(out / "pairs" / storage.name(path), kept.schema)
            writer.write_table(kept)
            clip_ids += kept.column("clip_id").to_pylist()
            class_ids += pc.cast(kept.column("class_id"), pa.int64()).to_pylist()
        if writer is not None:
            writer.close()
    if not clip_ids:
        shutil.rmtree(out, ignore_errors=True)
        raise ConfigError(
            f"data.fraction={fraction:g} of {source} keeps no clip; use a larger fraction or more data"
        )
    classes_file = storage.join(source, "classes.json")
    full = json.loads(storage.read_text(classes_file)) if storage.exists(classes_file) else None
    if full:
        vocabulary = [c["name"] for c in sorted(full["classes"], key=lambda c: c["id"])]
        index = pa.table({"clip_id": clip_ids, "class_id": class_ids})
        write_classes(
            out, vocabulary, full.get("source", ""), index, full.get("dataset", storage.name(source))
        )
    summary = {
        "source": str(source),
        "fraction": fraction,
        "fraction_seed": seed,
        "clips_kept": len(set(clip_ids)),
        "pairs_written": len(clip_ids),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
