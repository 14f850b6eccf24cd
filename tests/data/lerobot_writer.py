"""Writes a small LeRobot dataset with the ``lerobot`` package's own writer (``LeRobotDataset.create``,
``add_frame``, ``save_episode``, ``finalize``: the v3.0 layout, AV1 videos through PyAV's libsvtav1).

lerobot 0.4.4 (the last release for Python 3.11) pins torch < 2.11, datasets < 5 and
huggingface-hub < 0.36, which the project's own pins exclude, so it lives in its own venv,
``.venv-lerobot`` (``make lerobot-writer``), and the tests run this file there as a subprocess:
``.venv-lerobot/bin/python tests/data/lerobot_writer.py SPEC.json``.

SPEC.json: a spec, or a list of them (written in one process), each ``{"root", "fps", "size",
"video_file_mb" (optional: below an episode's size, every episode gets its own video file),
"episodes": [{"task", "frames"}], "action_dims"}``. Frame ``i`` of
episode ``e`` is :func:`frame_image` (``e`` sets the left half's grey level, ``i`` the position of a
bar on the right), so a reader's frames can be matched back to their episode and index; action
``i`` of episode ``e`` is :func:`frame_action`.

This module imports nothing of lerobot at import time, so the tests can use :func:`frame_image`.
"""

from __future__ import annotations

import json
import sys
import types

import numpy as np

CAMERA = "observation.images.front"


def frame_image(episode: int, index: int, size: int) -> np.ndarray:
    """The left half's grey level is the episode; on the right, a vertical bar's place is ``index % 4``
    and a horizontal bar's ``index // 4`` (distinct for 4 * size / 4 frames, 32 at 32 px)."""
    img = np.zeros((size, size, 3), np.uint8)
    img[:, : size // 2] = 30 + (50 * episode) % 200
    x = size // 2 + 4 * (index % 4)
    y = (4 * (index // 4)) % size
    img[:, x : x + 3, 1:] = 255
    img[y : y + 3, size // 2 :, 0] = 255
    return img


def frame_action(episode: int, index: int, dims: int = 7) -> np.ndarray:
    return (episode + index / 100.0 + np.arange(dims) / 1000.0).astype(np.float32)


def without_torchvision() -> None:
    """lerobot.datasets imports torchvision at module level for its readers (``transforms.ToTensor``,
    ``torchvision.io.VideoReader``); writing never calls it. PyPI's torchvision does not load beside
    the torch 2.13.0 CPU wheel ("RuntimeError: operator torchvision::nms does not exist"), so an
    empty module stands in for it, put in place after ``datasets`` has looked for the real one (and,
    as it is not installed, does not use it)."""
    import datasets  # noqa: F401

    vision = types.ModuleType("torchvision")
    vision.transforms = types.ModuleType("torchvision.transforms")
    sys.modules["torchvision"] = vision
    sys.modules["torchvision.transforms"] = vision.transforms


def write(spec: dict) -> None:
    without_torchvision()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    size, dims = spec["size"], spec.get("action_dims", 7)
    ds = LeRobotDataset.create(
        repo_id="local/conla-test",
        fps=spec["fps"],
        root=spec["root"],
        robot_type="widowx",
        features={
            CAMERA: {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channels"]},
            "action": {"dtype": "float32", "shape": (dims,), "names": None},
            "observation.state": {"dtype": "float32", "shape": (dims,), "names": None},
        },
        use_videos=True,
        image_writer_threads=0,
    )
    if spec.get("video_file_mb"):
        ds.meta.update_chunk_settings(video_files_size_in_mb=spec["video_file_mb"])
    for e, episode in enumerate(spec["episodes"]):
        for i in range(episode["frames"]):
            ds.add_frame(
                {
                    CAMERA: frame_image(e, i, size),
                    "action": frame_action(e, i, dims),
                    "observation.state": np.zeros(dims, np.float32),
                    "task": episode["task"],
                }
            )
        ds.save_episode()
    ds.finalize()


# `make lerobot-sample`: a few short episodes of Bridge-like instructions, for
# configs/local/prepare_lerobot.yaml.
SAMPLE_TASKS = (
    "push the red block to the left",
    "move the cup to the right",
    "put the spoon on the towel",
    "push the red block to the left",
    "move the cup to the right",
    "put the spoon on the towel",
)


def sample_spec(root: str) -> dict:
    episodes = [{"task": t, "frames": 20 + 3 * i} for i, t in enumerate(SAMPLE_TASKS)]
    return {"root": root, "fps": 10, "size": 64, "episodes": episodes}


if __name__ == "__main__":
    if sys.argv[1] == "--sample":
        write(sample_spec(sys.argv[2]))
    else:
        with open(sys.argv[1], encoding="utf-8") as f:
            specs = json.load(f)
        for spec in specs if isinstance(specs, list) else [specs]:  # one import of lerobot for all
            write(spec)
