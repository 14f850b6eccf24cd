"""BridgeData V2 raw layout: ``<scene>/<task>/<date>/raw/traj_group*/traj*/`` with
``images0/im_<t>.jpg``, ``lang.txt`` (instruction on the first line) and ``policy_out.pkl`` (a list of
T-1 dicts whose ``actions`` are 7-D: xyz delta, rpy delta, gripper)."""

from __future__ import annotations

import io
import pickle
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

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
    data = Path(path).read_bytes()
    return _NumpyUnpickler(io.BytesIO(data)).load()


def frame_files(images_dir: str | Path) -> list[Path]:
    """``im_<t>.jpg`` files of a trajectory sorted by t; ValueError when indices have gaps."""
    images_dir = Path(images_dir)
    found = {}
    for path in images_dir.iterdir():
        match = _FRAME.match(path.name)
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
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path.name} not found")
    try:
        steps = load_pickle(path)
    except Exception as err:  # pickle raises many types for a corrupt file
        raise ValueError(f"{path.name} cannot be read: {err}") from None
    try:
        actions = np.asarray([np.asarray(step["actions"], dtype=np.float64) for step in steps])
    except (TypeError, KeyError, ValueError):
        raise ValueError(f"{path.name} must be a list of dicts with {ACTION_DIMS}-D 'actions'") from None
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIMS:
        raise ValueError(f"{path.name}: actions have shape {actions.shape}, expected (T-1, {ACTION_DIMS})")
    if num_frames is not None and len(actions) != num_frames - 1:
        raise ValueError(
            f"{path.name} has {len(actions)} actions for {num_frames} frames (expected {num_frames - 1})"
        )
    if not np.isfinite(actions).all():
        raise ValueError(f"{path.name}: actions contain NaN or infinity")
    return actions


def read_instruction(traj: Path) -> str:
    """The first line of ``lang.txt`` (the rest holds e.g. ``confidence: 1``)."""
    text = (traj / "lang.txt").read_bytes().decode("utf-8")  # UnicodeDecodeError handled by the caller
    return text.splitlines()[0].strip() if text.strip() else ""


class BridgeReader:
    format = "bridge"

    def __init__(self, root: str | Path, camera: str = "images0", name: str = "bridge"):
        self.root = Path(root)
        self.camera = camera
        self.name = name

    def trajectories(self) -> list[Path]:
        if not self.root.is_dir():
            what = (
                "is a file, not the Bridge root folder"
                if self.root.exists()
                else "Bridge root folder not found"
            )
            raise DatasetError(f"{self.root}: {what}")
        trajs = [t for group in self.root.rglob("traj_group*") if group.is_dir() for t in group.glob("traj*")]
        return sorted(t for t in trajs if t.is_dir())

    def read(self) -> Iterator[Clip | Reject]:
        for traj in self.trajectories():
            clip_id = traj.relative_to(self.root).as_posix()
            images = traj / self.camera
            if not images.is_dir():
                yield Reject(
                    str(images), self.name, "read", f"camera folder {self.camera}/ not found", clip_id
                )
                continue
            if not (traj / "lang.txt").is_file():
                yield Reject(
                    str(traj / "lang.txt"), self.name, "read", "lang.txt not found (no instruction)", clip_id
                )
                continue
            try:
                instruction = read_instruction(traj)
            except UnicodeDecodeError as err:
                yield Reject(
                    str(traj / "lang.txt"),
                    self.name,
                    "read",
                    f"lang.txt is not valid UTF-8 ({err.reason} at byte {err.start})",
                    clip_id,
                )
                continue
            motion = traj / "motion.json"
            yield Clip(
                clip_id=clip_id,
                dataset=self.name,
                path=str(images),
                kind="frames",
                instruction=instruction,
                actions_path=str(traj / "policy_out.pkl"),
                motion_path=str(motion) if motion.is_file() else None,
            )
