"""Something-Something-V2: a folder of ``<id>.webm``, the labels JSON (template -> index) and a split
JSON (entries with ``id``, ``label``, ``template``, ``placeholders``). Class id = template index;
instruction = the filled-in label text."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from conla import storage
from conla.config import UserError
from conla.data.clips import Clip, Reject


class DatasetError(UserError):
    """A dataset file is unusable as a whole (not one bad entry): the message names the file."""


def read_json(path: Path | str, what: str) -> Any:
    """A JSON file (local or in an object store), or DatasetError naming the file and saying what
    is wrong with it."""
    try:
        return json.loads(storage.read_text(path))
    except FileNotFoundError:
        raise DatasetError(f"{path}: {what} JSON not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: {what} JSON is not valid JSON ({err})") from None


def load_labels(path: str | Path) -> dict[str, int]:
    """Read the labels JSON ``{template: "index"}`` and check the indices are 0..n-1, each once."""
    path = as_location(path)
    raw = read_json(path, "labels")
    if not isinstance(raw, dict) or not raw:
        raise DatasetError(f"{path}: labels JSON must be a non-empty object {{template: index}}")
    labels: dict[str, int] = {}
    for template, index in raw.items():
        try:
            labels[normalize_template(template)] = int(index)
        except (TypeError, ValueError):
            raise DatasetError(f"{path}: template {template!r} has a non-integer index {index!r}") from None
    indices = sorted(labels.values())
    if indices != list(range(len(indices))):
        raise DatasetError(f"{path}: indices must be 0..{len(indices) - 1}, each used once")
    return labels


def normalize_template(template: str) -> str:
    """``"Pushing [something] from left to right"`` -> ``"Pushing something from left to right"``."""
    return " ".join(template.replace("[", "").replace("]", "").split())


def fill_template(template: str, placeholders: list[str]) -> str:
    """Fill each ``[something]`` with the next placeholder (the SSv2 ``label`` text, lowercased)."""
    out, rest = [], template
    for value in placeholders:
        head, sep, tail = rest.partition("[")
        if not sep:
            break
        out.append(head + str(value))
        rest = tail.partition("]")[2]
    return ("".join(out) + rest).lower()


def class_of(entry: dict[str, Any], labels: dict[str, int]) -> tuple[int, str]:
    """The (class id, template) of an annotation entry, or KeyError when the template is unknown."""
    template = normalize_template(str(entry["template"]))
    return labels[template], template


def load_annotations(path: str | Path) -> list[Any]:
    path = as_location(path)
    entries = read_json(path, "annotations")
    if not isinstance(entries, list):
        raise DatasetError(f"{path}: annotations must be a JSON list of entries with id, label, template")
    return entries


def as_location(path: str | Path) -> Path | str:
    """A local path as a Path; an object-store URI as it is."""
    return str(path) if storage.is_remote(path) else Path(path)


class SSv2Reader:
    format = "ssv2"

    def __init__(self, root: str | Path, labels: str | Path, annotations: str | Path, name: str = "ssv2"):
        self.root = as_location(root)
        self.labels_path = as_location(labels)
        self.annotations_path = as_location(annotations)
        self.name = name

    def read(self) -> Iterator[Clip | Reject]:
        labels = load_labels(self.labels_path)
        entries = load_annotations(self.annotations_path)
        if not storage.is_dir(self.root):
            raise DatasetError(f"{self.root}: SSv2 video folder not found")
        # One directory listing instead of a stat per entry (SSv2 has 220k clips).
        present = set(storage.list_names(self.root))
        unmatched = 0
        for i, entry in enumerate(entries):
            where = f"{self.annotations_path}[{i}]"
            if not isinstance(entry, dict) or "id" not in entry or "template" not in entry:
                yield Reject(where, self.name, "read", "annotation entry lacks 'id' or 'template'")
                continue
            clip_id = str(entry["id"])
            video = storage.join(self.root, f"{clip_id}.webm")
            try:
                class_id, template = class_of(entry, labels)
            except KeyError:
                unmatched += 1
                reason = f"template {entry['template']!r} is not in the labels JSON {self.labels_path} (labels and annotations do not match)"
                yield Reject(str(video), self.name, "read", reason, clip_id)
                continue
            if f"{clip_id}.webm" not in present:
                yield Reject(str(video), self.name, "read", "video file not found", clip_id)
                continue
            placeholders = entry.get("placeholders") or []
            instruction = entry.get("label") or fill_template(str(entry["template"]), list(placeholders))
            motion = f"{clip_id}.motion.json"
            yield Clip(
                clip_id=clip_id,
                dataset=self.name,
                path=video,
                instruction=str(instruction),
                class_id=class_id,
                class_name=template,
                motion_path=storage.join(self.root, motion) if motion in present else None,
            )
        self.unmatched = unmatched

    def class_names(self) -> list[str]:
        """The dataset's class vocabulary: templates in index order."""
        labels = load_labels(self.labels_path)
        return [t for t, _ in sorted(labels.items(), key=lambda kv: kv[1])]
