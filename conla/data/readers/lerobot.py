"""LeRobot datasets, the v3.0 layout that the ``lerobot`` package writes:

- ``meta/info.json``: ``codebase_version`` ("v3.0"), ``fps``, ``features`` (each camera a feature of
  dtype ``video``, named ``observation.images.<camera>``; ``action`` with its shape), and the
  ``data_path`` / ``video_path`` templates;
- ``meta/episodes/chunk-*/file-*.parquet``: one row per episode, with its ``tasks`` (the instruction),
  ``length``, ``data/chunk_index`` / ``data/file_index`` and, per camera,
  ``videos/<camera>/chunk_index`` / ``file_index`` / ``from_timestamp`` / ``to_timestamp``;
- ``data/chunk-*/file-*.parquet``: one row per frame (``episode_index``, ``frame_index``, ``action``);
- ``videos/<camera>/chunk-*/file-*.mp4``: many episodes one after another (AV1 by default).

An episode is a clip of the ``dataset.camera`` video: the frames in ``[from_timestamp,
to_timestamp)`` (a segment in seconds, placed by :func:`conla.data.pairs.segment_frames`), with the
episode's first task as its instruction (labeled by the spaCy labeler) and, where ``action`` is
7-D, the action of each frame, so each pair carries the action taken at its ``index_t`` as Bridge's
do. Other action shapes are left out (the pairs' ``action`` is null).

A missing video or data file is a reject row for the episodes that use it, and so is an episode
row whose timestamps are not ``0 <= from < to`` or whose frames are missing from its data file; an
episode whose timestamps run past its video, whose video does not decode, or whose data rows are
more or fewer than its video segment's frames becomes one when it is decoded.
v2.1 datasets (one Parquet file and one video per episode, ``meta/episodes.jsonl``) are refused
with the way to convert them.

The root may be a local folder or an object-store URI (``s3://...``): the JSON and the Parquet
tables are then read through :mod:`conla.storage`'s filesystem, and each episode's video is read
whole by its decode task and spilled to a temporary local file for decoding, as SSv2 videos are.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from conla import storage
from conla.data.clips import Clip, Reject
from conla.data.readers.ssv2 import DatasetError
from conla.data.tables import ACTION_DIMS

CAMERA_PREFIX = "observation.images."
_EPISODE_TABLE = re.compile(r"^chunk-[^/]*/file-[^/]*\.parquet$")  # meta/episodes/<this>


def _read_table(path: Path | str, columns: list[str]) -> pa.Table:
    fs, inner = storage.resolve(path)  # a local path or an object in a store
    return pq.read_table(inner, columns=columns, filesystem=fs)


def _read_schema(path: Path | str) -> pa.Schema:
    fs, inner = storage.resolve(path)
    return pq.read_schema(inner, filesystem=fs)


def read_info(root: Path | str) -> dict[str, Any]:
    path = storage.join(root, "meta", "info.json")
    try:
        info = json.loads(storage.read_bytes(path).decode("utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{path}: not found (a LeRobot dataset folder has meta/info.json)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(info, dict):
        raise DatasetError(f"{path}: must be a JSON object")
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise DatasetError(
            f"{path}: codebase_version {version or 'missing'!r}; conla reads the v3.0 layout. Convert a "
            "v2.1 dataset with lerobot's `python -m lerobot.datasets.v30.convert_dataset_v21_to_v30`"
        )
    for key in ("fps", "features", "data_path", "video_path"):
        if key not in info:
            raise DatasetError(f"{path}: lacks {key!r}")
    return info


def pick_camera(info: dict[str, Any], camera: str | None, where: Path | str) -> str:
    """The video feature ``camera`` names (``front`` or ``observation.images.front``); with no camera,
    the dataset's only one."""
    videos = sorted(
        k for k, v in info["features"].items() if isinstance(v, dict) and v.get("dtype") == "video"
    )
    if not videos:
        raise DatasetError(f"{where}: the dataset has no video features (image-only datasets are not read)")
    if camera is None:
        if len(videos) > 1:
            raise DatasetError(
                f"{where}: the dataset has {len(videos)} cameras; pick one with dataset.camera ({', '.join(videos)})"
            )
        return videos[0]
    for key in (camera, CAMERA_PREFIX + camera):
        if key in videos:
            return key
    raise DatasetError(f"{where}: dataset.camera={camera!r} is not one of its cameras ({', '.join(videos)})")


def read_episodes(root: Path | str, camera: str) -> list[dict[str, Any]]:
    if storage.is_remote(root):
        folder = storage.join(root, "meta", "episodes")
        files = [
            f
            for f in storage.list_files(folder, ".parquet", recursive=True)
            if _EPISODE_TABLE.match(f[len(folder) + 1 :])
        ]
    else:
        folder = Path(root) / "meta" / "episodes"
        files = sorted(folder.glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetError(f"{folder}: no chunk-*/file-*.parquet episode tables")
    wanted = [
        "episode_index",
        "tasks",
        "data/chunk_index",
        "data/file_index",
        *(f"videos/{camera}/{k}" for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")),
    ]
    rows: list[dict[str, Any]] = []
    for path in files:
        try:
            names = _read_schema(path).names
            missing = [c for c in wanted if c not in names]
            if missing:
                raise DatasetError(f"{path}: episode table lacks column(s) {', '.join(missing)}")
            rows.extend(_read_table(path, wanted).to_pylist())
        except (pa.ArrowInvalid, OSError) as err:
            raise DatasetError(f"{path}: episode table cannot be read ({err})") from None
    return sorted(rows, key=lambda r: r["episode_index"])


def frame_actions(table: pa.Table, episode: int) -> list[list[float]] | str:
    """The episode's 7-D actions in frame order, or the reason they are unusable."""
    rows = table.filter(pc.equal(table["episode_index"], episode)).sort_by("frame_index")
    actions = rows["action"].to_pylist()
    if not actions:
        return f"no frames of episode {episode} in its data file"
    if rows["frame_index"].to_pylist() != list(range(len(actions))):
        return f"episode {episode}'s frame_index values in its data file are not 0..{len(actions) - 1}"
    if any(a is None or len(a) != ACTION_DIMS or not all(math.isfinite(x) for x in a) for a in actions):
        return f"episode {episode} has a missing, non-{ACTION_DIMS}-D or non-finite action"
    return [[float(x) for x in a] for a in actions]


class LeRobotReader:
    format = "lerobot"

    def __init__(self, root: str | Path, camera: str | None = None, name: str = "lerobot"):
        self.remote = storage.is_remote(root)
        self.root = str(root).rstrip("/") if self.remote else Path(root)
        self.camera = camera
        self.name = name

    def _path(self, relative: str) -> Path | str:
        return storage.join(self.root, relative) if self.remote else self.root / relative

    def read(self) -> Iterator[Clip | Reject]:
        if not (storage.is_dir(self.root) if self.remote else self.root.is_dir()):
            raise DatasetError(f"{self.root}: LeRobot dataset folder not found")
        info = read_info(self.root)
        camera = pick_camera(info, self.camera, self._path("meta/info.json"))
        action = info["features"].get("action") or {}
        with_actions = list(action.get("shape") or []) == [ACTION_DIMS]
        tables: dict[str, pa.Table | str] = {}
        videos: dict[str, bool] = {}  # a video file holds many episodes: looked for once
        for ep in read_episodes(self.root, camera):
            index = int(ep["episode_index"])
            clip_id = f"episode_{index:06d}"
            video = self._path(
                info["video_path"].format(
                    video_key=camera,
                    chunk_index=ep[f"videos/{camera}/chunk_index"],
                    file_index=ep[f"videos/{camera}/file_index"],
                )
            )
            start, end = (ep[f"videos/{camera}/{k}"] for k in ("from_timestamp", "to_timestamp"))
            if start is None or end is None or not 0 <= start < end:
                reason = f"episode row's {camera} timestamps are not 0 <= from < to ({start}, {end})"
                yield Reject(str(video), self.name, "read", reason, clip_id)
                continue
            if str(video) not in videos:
                videos[str(video)] = storage.is_file(video)
            if not videos[str(video)]:
                yield Reject(str(video), self.name, "read", "video file not found", clip_id)
                continue
            actions = None
            if with_actions:
                data = self._path(
                    info["data_path"].format(
                        chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"]
                    )
                )
                if str(data) not in tables:
                    tables[str(data)] = self.data_table(data)
                table = tables[str(data)]
                actions = table if isinstance(table, str) else frame_actions(table, index)
                if isinstance(actions, str):
                    yield Reject(str(data), self.name, "read", actions, clip_id)
                    continue
            tasks = ep.get("tasks") or []
            yield Clip(
                clip_id=clip_id,
                dataset=self.name,
                path=str(video),
                instruction=str(tasks[0]) if tasks else "",
                start=float(start),
                end=float(end),
                segment_unit="seconds",
                frame_actions=actions,
            )

    @staticmethod
    def data_table(path: Path | str) -> pa.Table | str:
        if not storage.is_file(path):
            return "data file not found"
        try:
            return _read_table(path, ["episode_index", "frame_index", "action"])
        except (pa.ArrowInvalid, OSError) as err:
            if storage.is_transient(err):  # the store, not the file: the job fails, no reject
                raise storage.unavailable(path, err) from None
            return f"data file cannot be read ({err})"
