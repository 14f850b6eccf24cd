"""A manifest over any folder of videos: a CSV, JSON-lines or Parquet file with columns ``path`` and
``instruction``, and optionally ``label`` (a class name), ``clip_id``, ``start`` / ``end`` and
``action``. Relative paths are resolved against ``root`` (default: the manifest's folder). Rows
without a label are labeled by the spaCy pipeline from their instruction.

Segments: a row with ``start`` and/or ``end`` (in ``segment_unit``, seconds or frames) is the clip of
the frames ``[start, end)`` of its video (no start: from the first frame; no end: to the video's
end), so one long video (Ego4D, EPIC-Kitchens narrations) gives a clip per row. Its default clip id
is the path without suffix and the segment (``videos/kitchen@12s-15.5s``). ``action`` is 7 floats
(a list, or a JSON string of one, as a CSV holds it), given to every pair of the clip as the pairs
table's ``action``. ``columns`` maps our column names to the manifest's own.

A row that cannot be read (bad UTF-8, a JSON line that does not parse, a segment that is not two
non-negative numbers with start before end, a malformed action) becomes a reject row naming the
manifest file and row; the other rows are kept. Whether a segment fits its video is checked when the
video is opened (:func:`conla.data.pairs.segment_frames`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping
from pathlib import Path

import pyarrow as pa

from conla import storage
from conla.data.clips import Clip, Reject
from conla.data.readers.ssv2 import DatasetError, as_location
from conla.data.tables import ACTION_DIMS


def read_table(path: Path | str) -> pa.Table:
    suffix = Path(str(path)).suffix.lower()
    source = storage.open_input(path) if storage.is_remote(path) else path
    try:
        if suffix == ".csv":
            import pyarrow.csv as pcsv

            return pcsv.read_csv(source, convert_options=pcsv.ConvertOptions(strings_can_be_null=False))
        if suffix == ".parquet":
            import pyarrow.parquet as pq

            return pq.read_table(source)
    except (pa.ArrowInvalid, OSError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: manifest cannot be read ({err})") from None
    raise DatasetError(f"{path}: manifest must be .csv, .jsonl or .parquet, got {suffix or 'no extension'!r}")


def read_json_lines(path: Path | str) -> list[tuple[int, dict | str]]:
    """``(line number, row)`` per non-blank line, or ``(line number, reason)`` for a line that is not
    UTF-8 or not a JSON object (pyarrow would refuse the whole file, or fail later on one string)."""
    try:
        data = storage.read_bytes(path)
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


def read_rows(path: Path | str) -> tuple[set[str] | None, list[tuple[int, dict | str]]]:
    """The manifest's columns (None when no row could be read) and its numbered rows."""
    suffix = Path(str(path)).suffix.lower()
    if suffix in (".jsonl", ".json"):
        rows = read_json_lines(path)
        dicts = [row for _, row in rows if isinstance(row, dict)]
        return ({k for row in dicts for k in row} if dicts else None), rows
    table = read_table(path)
    # Row numbers count the CSV header line, so they match what an editor shows.
    start = 2 if suffix == ".csv" else 1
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


def number(value: object, column: str, unit: str) -> float | None:
    """A ``start`` / ``end`` cell as a number (None when empty); ValueError saying what is wrong."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    if isinstance(value, bool):
        raise ValueError(f"{column} {value!r} is not a number")
    try:
        x = float(value.strip() if isinstance(value, str) else value)  # a CSV column with text in it
    except (TypeError, ValueError):
        raise ValueError(f"{column} {value!r} is not a number") from None
    if not math.isfinite(x):
        raise ValueError(f"{column} {value!r} is not a finite number")
    if x < 0:
        raise ValueError(f"{column} {x:g} is negative")
    if unit == "frames" and x != int(x):
        raise ValueError(f"{column} {x:g} is not a whole frame index (dataset.segment_unit=frames)")
    return x


def segment(row: Mapping, unit: str) -> tuple[float | None, float | None]:
    start, end = number(row.get("start"), "start", unit), number(row.get("end"), "end", unit)
    if start is not None and end is not None and start >= end:
        raise ValueError(f"start {start:g} is not before end {end:g}")
    return start, end


def segment_id(base: str, start: float | None, end: float | None, unit: str) -> str:
    """``videos/kitchen`` + 12-15.5 s -> ``videos/kitchen@12s-15.5s`` (frames: ``@300f-420f``)."""
    if start is None and end is None:
        return base
    mark = "s" if unit == "seconds" else "f"
    first = f"{start or 0:g}{mark}"
    return f"{base}@{first}-{f'{end:g}{mark}' if end is not None else 'end'}"


def action(value: object) -> list[float] | None:
    """An ``action`` cell: 7 finite floats, a list or a JSON string of one (None when empty)."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    if isinstance(value, str | bytes):
        try:
            value = json.loads(value)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise ValueError(
                f"action {text_preview(value)} is not a JSON list of {ACTION_DIMS} numbers"
            ) from None
    try:
        values = [float(v) for v in value] if isinstance(value, list | tuple) else None
    except (TypeError, ValueError):
        values = None
    if values is None or any(isinstance(v, bool) for v in value):
        raise ValueError(f"action {text_preview(value)} is not a list of {ACTION_DIMS} numbers")
    if len(values) != ACTION_DIMS:
        raise ValueError(f"action has {len(values)} values, expected {ACTION_DIMS}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError("action contains NaN or infinity")
    return values


def text_preview(value: object) -> str:
    shown = repr(value)
    return shown if len(shown) <= 60 else shown[:57] + "..."


def rename(columns: set[str] | None, rows: list, mapping: Mapping[str, str], manifest: Path):
    """Rows under our column names: each mapped column of the file renamed to ours (the file's own
    column of our name, if any, is dropped). A DatasetError when the file lacks a mapped column."""
    if not mapping:
        return columns, rows
    if columns is not None:
        missing = sorted(theirs for theirs in mapping.values() if theirs not in columns)
        if missing:
            ours = next(o for o, t in mapping.items() if t == missing[0])
            raise DatasetError(
                f"{manifest}: dataset.columns.{ours}={missing[0]} names a column the manifest lacks "
                f"(has {', '.join(sorted(columns)) or 'none'})"
            )
        theirs = set(mapping.values())
        columns = {c for c in columns if c not in theirs and c not in mapping} | set(mapping)
    out = []
    for i, row in rows:
        if isinstance(row, dict):
            kept = {k: v for k, v in row.items() if k not in mapping}
            row = {**kept, **{o: row.get(t) for o, t in mapping.items()}}
        out.append((i, row))
    return columns, out


class ManifestReader:
    format = "manifest"

    def __init__(
        self,
        manifest: str | Path,
        root: str | Path | None = None,
        name: str = "manifest",
        segment_unit: str = "seconds",
        columns: Mapping[str, str] | None = None,
    ):
        # Local paths as Paths; object-store URIs (s3://...) as strings, read through conla.storage.
        self.manifest = as_location(manifest)
        self.root = as_location(root) if root else as_location(storage.parent(self.manifest))
        self.name = name
        self.segment_unit = segment_unit
        self.columns = dict(columns or {})

    def read(self) -> Iterator[Clip | Reject]:
        if not storage.is_file(self.manifest):
            raise DatasetError(f"{self.manifest}: manifest file not found")
        columns, rows = rename(*read_rows(self.manifest), self.columns, self.manifest)
        missing = {"path", "instruction"} - columns if columns is not None else set()
        if missing:
            mapped = " or map yours with dataset.columns.path=... / dataset.columns.instruction=..."
            raise DatasetError(
                f"{self.manifest}: manifest lacks column(s) {', '.join(sorted(missing))} "
                f"(has {', '.join(sorted(columns)) or 'none'}; needs path, instruction and optionally "
                f"label, clip_id, start, end, action{mapped})"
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
            if storage.is_remote(raw_path) or Path(raw_path).is_absolute():
                path = as_location(raw_path)
            else:
                path = as_location(storage.join(self.root, raw_path))
            try:
                start, end = segment(row, self.segment_unit)
            except ValueError as err:
                yield Reject(where, self.name, "read", f"row {i}: {err}")
                continue
            base = Path(raw_path).with_suffix("").as_posix()
            try:
                clip_id = text(row.get("clip_id"), "clip_id") or segment_id(
                    base, start, end, self.segment_unit
                )
            except ValueError as err:
                yield Reject(str(path), self.name, "read", f"row {i}: {err}")
                continue
            if clip_id in seen:
                yield Reject(
                    str(path), self.name, "read", f"duplicate clip id {clip_id!r} in the manifest", clip_id
                )
                continue
            seen.add(clip_id)
            if not storage.is_file(path):
                yield Reject(str(path), self.name, "read", "video file not found", clip_id)
                continue
            try:
                label = text(row.get("label"), "label")
                instruction = text(row.get("instruction"), "instruction")
            except ValueError as err:
                yield Reject(str(path), self.name, "read", f"row {i}: {err}", clip_id)
                continue
            try:
                robot_action = action(row.get("action"))
            except ValueError as err:
                yield Reject(where, self.name, "read", f"row {i}: {err}", clip_id)
                continue
            label = label.strip() if label is not None and label.strip() else None
            yield Clip(
                clip_id=clip_id,
                dataset=self.name,
                path=str(path),
                instruction="" if instruction is None else instruction,
                class_name=label,
                start=start,
                end=end,
                segment_unit=self.segment_unit,
                action=robot_action,
            )
