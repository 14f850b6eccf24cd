"""BridgeData V2 raw layout: ``<scene>/<task>/<date>/raw/traj_group*/traj*/`` with
``images0/im_<t>.jpg``, ``lang.txt`` (instruction on the first line) and ``policy_out.pkl`` (a list of
T-1 dicts whose ``actions`` are 7-D: xyz delta, rpy delta, gripper).

The root may be a local folder or an object-store URI (``s3://...``). Locally the folders are walked
with pathlib; in a store the files under the root are listed once and the trajectories, their camera
folders and their ``lang.txt`` / ``motion.json`` are found in that listing, and every file (a frame,
``policy_out.pkl``, ``lang.txt``) is then read through :mod:`conla.storage`."""

from __future__ import annotations

import io
import pickle
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from conla import storage
from conla.data.clips import Clip, Reject
from conla.data.readers.ssv2 import DatasetError
from conla.data.tables import ACTION_DIMS

_FRAME = re.compile(r"^im_(\d+)\.jpg$")


class _NumpyUnpickler(pickle.Unpickler):
    """Unpickle plain containers and numpy arrays only: a data file must not run code on load."""

    _ALLOWED = {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("collections", "OrderedDict"),
    }

    def find_class(self, module: str, name: str):
        if (module, name) in self._ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(
            f"refusing to load {module}.{name} (only numpy arrays and containers are allowed)"
        )


def load_pickle(path: str | Path):
    data = storage.read_bytes(path)
    return _NumpyUnpickler(io.BytesIO(data)).load()


def frame_files(images_dir: str | Path) -> list[Path] | list[str]:
    """``im_<t>.jpg`` files of a trajectory sorted by t (paths, or URIs for a folder in an object
    store); ValueError when indices have gaps."""
    if storage.is_remote(images_dir):
        names = {n: storage.join(images_dir, n) for n in storage.list_names(images_dir)}
    else:
        images_dir = Path(images_dir)
        names = {path.name: path for path in images_dir.iterdir()}
    found = {}
    for name, path in names.items():
        match = _FRAME.match(name)
        if match:
            found[int(match.group(1))] = path
    if not found:
        raise ValueError(f"no im_<t>.jpg frames in {images_dir}")
    missing = sorted(set(range(max(found) + 1)) - set(found))
    if missing:
        raise ValueError(f"frames missing in {images_dir}: im_{missing[0]}.jpg ({len(missing)} missing)")
    return [found[t] for t in range(len(found))]


def load_actions(path: str | Path, num_frames: int | None = None) -> np.ndarray:
    """The trajectory's actions as float64[T-1, ACTION_DIMS]; ValueError with the reason when malformed."""
    name = storage.name(path)
    if not storage.is_file(path):
        raise ValueError(f"{name} not found")
    try:
        steps = load_pickle(path)
    except storage.StoreUnavailable:
        raise
    except Exception as err:  # pickle raises many types for a corrupt file
        raise ValueError(f"{name} cannot be read: {err}") from None
    try:
        actions = np.asarray([np.asarray(step["actions"], dtype=np.float64) for step in steps])
    except (TypeError, KeyError, ValueError):
        raise ValueError(f"{name} must be a list of dicts with {ACTION_DIMS}-D 'actions'") from None
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIMS:
        raise ValueError(f"{name}: actions have shape {actions.shape}, expected (T-1, {ACTION_DIMS})")
    if num_frames is not None and len(actions) != num_frames - 1:
        raise ValueError(
            f"{name} has {len(actions)} actions for {num_frames} frames (expected {num_frames - 1})"
        )
    if not np.isfinite(actions).all():
        raise ValueError(f"{name}: actions contain NaN or infinity")
    return actions


def read_instruction(traj: Path | str) -> str:
    """The first line of ``lang.txt`` (the rest holds e.g. ``confidence: 1``)."""
    text = storage.read_bytes(storage.join(traj, "lang.txt")).decode(
        "utf-8"
    )  # UnicodeDecodeError handled by the caller
    return text.splitlines()[0].strip() if text.strip() else ""


class _Listing:
    """The files under a root in an object store, listed once: which folders and files there are."""

    def __init__(self, root: str):
        self.root = root.rstrip("/")
        self.files = {f[len(self.root) + 1 :] for f in storage.walk_files(self.root)}
        self.dirs = {
            "/".join(parts[:i]) for parts in (f.split("/") for f in self.files) for i in range(1, len(parts))
        }

    def trajectories(self) -> list[str]:
        """``.../traj_group*/traj*`` folders, relative to the root, sorted as pathlib sorts them."""
        found = []
        for d in self.dirs:
            parts = d.split("/")
            if len(parts) >= 2 and parts[-2].startswith("traj_group") and parts[-1].startswith("traj"):
                found.append(d)
        return sorted(found, key=lambda d: d.split("/"))


class BridgeReader:
    format = "bridge"

    def __init__(self, root: str | Path, camera: str = "images0", name: str = "bridge"):
        self.remote = storage.is_remote(root)
        self.root = str(root).rstrip("/") if self.remote else Path(root)
        self.camera = camera
        self.name = name

    def trajectories(self) -> list[Path]:
        if self.remote:
            raise TypeError("trajectories() lists a local root; read() lists one in an object store")
        if not self.root.is_dir():
            what = (
                "is a file, not the Bridge root folder"
                if self.root.exists()
                else "Bridge root folder not found"
            )
            raise DatasetError(f"{self.root}: {what}")
        trajs = [t for group in self.root.rglob("traj_group*") if group.is_dir() for t in group.glob("traj*")]
        return sorted(t for t in trajs if t.is_dir())

    def _entries(self) -> Iterator[tuple[str, str, bool, bool, bool]]:
        """(clip id, trajectory, has the camera folder, has lang.txt, has motion.json) per trajectory."""
        if not self.remote:
            for traj in self.trajectories():
                has = (
                    (traj / self.camera).is_dir(),
                    (traj / "lang.txt").is_file(),
                    (traj / "motion.json").is_file(),
                )
                yield (traj.relative_to(self.root).as_posix(), str(traj), *has)
            return
        if storage.is_file(self.root):
            raise DatasetError(f"{self.root}: is a file, not the Bridge root folder")
        listing = _Listing(self.root)
        if not listing.files:
            raise DatasetError(f"{self.root}: Bridge root folder not found")
        for rel in listing.trajectories():
            has = (
                f"{rel}/{self.camera}" in listing.dirs,
                f"{rel}/lang.txt" in listing.files,
                f"{rel}/motion.json" in listing.files,
            )
            yield (rel, storage.join(self.root, rel), *has)

    def read(self) -> Iterator[Clip | Reject]:
        for clip_id, traj, has_images, has_lang, has_motion in self._entries():
            images = storage.join(traj, self.camera)
            lang = storage.join(traj, "lang.txt")
            if not has_images:
                yield Reject(images, self.name, "read", f"camera folder {self.camera}/ not found", clip_id)
                continue
            if not has_lang:
                yield Reject(lang, self.name, "read", "lang.txt not found (no instruction)", clip_id)
                continue
            try:
                instruction = read_instruction(traj)
            except UnicodeDecodeError as err:
                yield Reject(
                    lang,
                    self.name,
                    "read",
                    f"lang.txt is not valid UTF-8 ({err.reason} at byte {err.start})",
                    clip_id,
                )
                continue
            except FileNotFoundError:  # gone from the store since it was listed
                yield Reject(lang, self.name, "read", "lang.txt not found (no instruction)", clip_id)
                continue
            yield Clip(
                clip_id=clip_id,
                dataset=self.name,
                path=images,
                kind="frames",
                instruction=instruction,
                actions_path=storage.join(traj, "policy_out.pkl"),
                motion_path=storage.join(traj, "motion.json") if has_motion else None,
            )
