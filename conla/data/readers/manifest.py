"""A manifest over any folder of videos: a CSV, JSON-lines or Parquet file with columns ``path`` and
``instruction``, and optionally ``label`` (a class name) and ``clip_id``. Relative paths are resolved
against ``root`` (default: the manifest's folder). Rows without a label are labeled by the spaCy
pipeline from their instruction. A row that cannot be read (bad UTF-8, a JSON line that does not
parse) becomes a reject row; the other rows are kept."""

from __future__ import annotations

import json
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
        if suffix == ".parquet":
            import pyarrow.parquet as pq

            return pq.read_table(path)
    except (pa.ArrowInvalid, OSError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: manifest cannot be read ({err})") from None
    raise DatasetError(f"{path}: manifest must be .csv, .jsonl or .parquet, got {suffix or 'no extension'!r}")


def read_json_lines(path: Path) -> list[tuple[int, dict | str]]:
    """``(line number, row)`` per non-blank line, or ``(line number, reason)`` for a line that is not
    UTF-8 or not a JSON object (pyarrow would refuse the whole file, or fail later on one string)."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise DatasetError(f"{path}: manifest cannot be read ({err})") from None
    rows: list[tuple[int, dict | str]] = []
    for n, line in enumerate(data.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line.decode("utf-8"))
        except UnicodeDecodeError as err:
            rows.append((n, f"line {n} is not valid UTF-8 ({err.reason} at byte {err.start})"))
            continue
        except json.JSONDecodeError as err:
            rows.append((n, f"line {n} is not valid JSON ({err.msg})"))
            continue
        rows.append((n, row if isinstance(row, dict) else f"line {n} is not a JSON object"))
    return rows


def read_rows(path: Path) -> tuple[set[str] | None, list[tuple[int, dict | str]]]:
    """The manifest's columns (None when no row could be read) and its numbered rows."""
    if path.suffix.lower() in (".jsonl", ".json"):
        rows = read_json_lines(path)
        dicts = [row for _, row in rows if isinstance(row, dict)]
        return ({k for row in dicts for k in row} if dicts else None), rows
    table = read_table(path)
    # Row numbers count the CSV header line, so they match what an editor shows.
    start = 2 if path.suffix.lower() == ".csv" else 1
    return set(table.column_names), list(enumerate(table.to_pylist(), start))


def text(value: object, column: str) -> str | None:
    """A cell as text. pyarrow reads a CSV column holding any invalid UTF-8 as bytes, for every row."""
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, bytes):
        try:
            return value.decode("utf-8")
        except UnicodeDecodeError as err:
            raise ValueError(f"{column} is not valid UTF-8 ({err.reason} at byte {err.start})") from None
    return str(value)


class ManifestReader:
    format = "manifest"

    def __init__(self, manifest: str | Path, root: str | Path | None = None, name: str = "manifest"):
        self.manifest = Path(manifest)
        self.root = Path(root) if root else self.manifest.parent
        self.name = name

    def read(self) -> Iterator[Clip | Reject]:
        if not self.manifest.is_file():
            raise DatasetError(f"{self.manifest}: manifest file not found")
        columns, rows = read_rows(self.manifest)
        missing = {"path", "instruction"} - columns if columns is not None else set()
        if missing:
            raise DatasetError(
                f"{self.manifest}: manifest lacks column(s) {', '.join(sorted(missing))} "
                f"(has {', '.join(sorted(columns)) or 'none'}; needs path, instruction and optionally label)"
            )
        seen: set[str] = set()
        for i, row in rows:
            where = f"{self.manifest}:{i}"
            if isinstance(row, str):
                yield Reject(where, self.name, "read", row)
                continue
            try:
                raw_path = text(row.get("path"), "path")
            except ValueError as err:
                yield Reject(where, self.name, "read", f"row {i}: {err}")
                continue
            if not raw_path or not raw_path.strip():
                yield Reject(where, self.name, "read", "row has an empty path")
                continue
            path = Path(raw_path)
            if not path.is_absolute():
                path = self.root / path
            try:
                clip_id = text(row.get("clip_id"), "clip_id") or Path(raw_path).with_suffix("").as_posix()
            except ValueError as err:
                yield Reject(str(path), self.name, "read", f"row {i}: {err}")
                continue
            if clip_id in seen:
                yield Reject(
                    str(path), self.name, "read", f"duplicate clip id {clip_id!r} in the manifest", clip_id
                )
                continue
            seen.add(clip_id)
            if not path.is_file():
                yield Reject(str(path), self.name, "read", "video file not found", clip_id)
                continue
            try:
                label = text(row.get("label"), "label")
                instruction = text(row.get("instruction"), "instruction")
            except ValueError as err:
                yield Reject(str(path), self.name, "read", f"row {i}: {err}", clip_id)
                continue
            label = label.strip() if label is not None and label.strip() else None
            yield Clip(
                clip_id=clip_id,
                dataset=self.name,
                path=str(path),
                instruction="" if instruction is None else instruction,
                class_name=label,
            )
