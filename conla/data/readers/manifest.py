"""A manifest over any folder of videos: a CSV, JSON-lines or Parquet file with columns ``path`` and
``instruction``, and optionally ``label`` (a class name) and ``clip_id``. Relative paths are resolved
against ``root`` (default: the manifest's folder). Rows without a label are labeled by the spaCy
pipeline from their instruction."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa

from conla.data.clips import Clip, Reject
from conla.data.readers.ssv2 import DatasetError


def read_table(path: Path) -> pa.Table:
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            import pyarrow.csv as pcsv

            return pcsv.read_csv(path, convert_options=pcsv.ConvertOptions(strings_can_be_null=False))
        if suffix in (".jsonl", ".json"):
            import pyarrow.json as pjson

            return pjson.read_json(path)
        if suffix == ".parquet":
            import pyarrow.parquet as pq

            return pq.read_table(path)
    except (pa.ArrowInvalid, OSError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: manifest cannot be read ({err})") from None
    raise DatasetError(f"{path}: manifest must be .csv, .jsonl or .parquet, got {suffix or 'no extension'!r}")


class ManifestReader:
    format = "manifest"

    def __init__(self, manifest: str | Path, root: str | Path | None = None, name: str = "manifest"):
        self.manifest = Path(manifest)
        self.root = Path(root) if root else self.manifest.parent
        self.name = name

    def read(self) -> Iterator[Clip | Reject]:
        if not self.manifest.is_file():
            raise DatasetError(f"{self.manifest}: manifest file not found")
        table = read_table(self.manifest)
        missing = {"path", "instruction"} - set(table.column_names)
        if missing:
            raise DatasetError(
                f"{self.manifest}: manifest lacks column(s) {', '.join(sorted(missing))} "
                f"(has {', '.join(table.column_names) or 'none'}; needs path, instruction and optionally label)"
            )
        seen: set[str] = set()
        for i, row in enumerate(table.to_pylist()):
            raw_path = row.get("path")
            if not isinstance(raw_path, str) or not raw_path.strip():
                yield Reject(f"{self.manifest}:{i + 1}", self.name, "read", "row has an empty path")
                continue
            path = Path(raw_path)
            if not path.is_absolute():
                path = self.root / path
            clip_id = str(row.get("clip_id") or Path(raw_path).with_suffix("").as_posix())
            if clip_id in seen:
                yield Reject(
                    str(path), self.name, "read", f"duplicate clip id {clip_id!r} in the manifest", clip_id
                )
                continue
            seen.add(clip_id)
            if not path.is_file():
                yield Reject(str(path), self.name, "read", "video file not found", clip_id)
                continue
            label = row.get("label")
            label = str(label).strip() if label is not None and str(label).strip() else None
            instruction = row.get("instruction")
            yield Clip(
                clip_id=clip_id,
                dataset=self.name,
                path=str(path),
                instruction="" if instruction is None else str(instruction),
                class_name=label,
            )
