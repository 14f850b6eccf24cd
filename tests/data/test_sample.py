"""The synthetic sample: real SSv2/Bridge layouts, decodable files, motion that matches the pixels."""

from __future__ import annotations

import contextlib
import json
import math
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from conla.data.sample import DIRECTIONS, SSV2_TEMPLATES, generate_sample

decord = pytest.importorskip("decord")

SMALL = {"video_size": (96, 72), "frames": 32, "fps": 12, "bridge_size": (64, 64), "bridge_frames": 12}
CLIPS = 12  # two per direction
CORRUPT = 5  # one of each kind


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sample")
    summary = generate_sample(out, clips=CLIPS, seed=3, corrupt=CORRUPT, **SMALL)
    assert summary["ssv2"]["videos"] == CLIPS and summary["ssv2"]["corrupt"] == CORRUPT
    assert summary["bridge"]["trajectories"] == CLIPS + 1 and summary["bridge"]["corrupt"] == 1
    return out


def _ssv2_bad(out: Path) -> dict[str, str]:
    return json.loads((out / "ssv2" / "corrupt.json").read_text())


def _good_ssv2(out: Path) -> list[dict]:
    bad = _ssv2_bad(out)
    return [e for e in json.loads((out / "ssv2" / "train.json").read_text()) if e["id"] not in bad]


def _trajectories(out: Path) -> list[Path]:
    return sorted(p.parent for p in (out / "bridge").glob("*/*/*/raw/traj_group0/traj*/lang.txt"))


def _ssv2_frames(path: Path) -> np.ndarray:
    vr = decord.VideoReader(str(path), num_threads=1)
    return vr.get_batch(list(range(len(vr)))).asnumpy()[..., ::-1]  # RGB -> BGR


def _bridge_frames(traj: Path, n: int) -> list[np.ndarray]:
    return [cv2.imread(str(traj / "images0" / f"im_{t}.jpg")) for t in range(n)]


def _locate(frame: np.ndarray, bgr: list[int], gain: float) -> tuple[np.ndarray, int]:
    """Centre and area of the largest blob of the object's colour (scaled by the frame's illumination)."""
    target = np.minimum(255.0, gain * np.asarray(bgr, dtype=float))
    mask = (np.linalg.norm(frame.astype(float) - target, axis=2) < 40).astype(np.uint8)
    _, _, stats, centres = cv2.connectedComponentsWithStats(mask)
    assert len(stats) > 1, "object colour not found"
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return centres[k], int(stats[k, cv2.CC_STAT_AREA])


def _check_pixels(motion: dict, frames) -> None:
    """The drawn object is where motion.json says, and it moves/grows the way the direction says."""
    found = []
    for t in (0, motion["frames"] // 2, motion["frames"] - 1):
        centre, area = _locate(frames[t], motion["object"]["bgr"], motion["illumination"][t])
        assert np.linalg.norm(centre - np.array(motion["object_xy_image"][t])) < 2.5, (motion["id"], t)
        found.append((centre - np.array(motion["shake_xy"][t]), area))  # undo the camera shake
    (c0, a0), (c1, a1) = found[0], found[-1]
    dx, dy = c1 - c0
    w, h = motion["width"], motion["height"]
    move = {"left": -dx / w, "right": dx / w, "up": -dy / h, "down": dy / h}
    direction = motion["direction"]
    if direction in move:
        assert move[direction] > 0.25, (motion["id"], direction, dx, dy)  # a clearly visible move
        assert 0.65 < a1 / a0 < 1.5, (a0, a1)  # same size (colour masks are rough at this size)
    else:
        assert abs(dx) / w < 0.08 and abs(dy) / h < 0.08  # only hand tremor in the image plane
        assert a1 / a0 > 1.8 if direction == "toward" else a1 / a0 < 1 / 1.8  # true ratio: >= 2.56


def test_readme_and_layouts(sample: Path):
    assert "synthetic" in (sample / "README.md").read_text().lower()
    assert (sample / "ssv2" / "labels.json").is_file() and (sample / "ssv2" / "train.json").is_file()
    trajs = _trajectories(sample)
    assert len(trajs) == CLIPS + 1
    for traj in trajs:
        rel = traj.relative_to(sample / "bridge").parts
        assert (
            rel[0] == "synthetic_kitchen"
            and rel[2] == "2026-01-01_00-00-00"
            and rel[3:5] == ("raw", "traj_group0")
        )
        assert rel[1] == rel[1].lower() and " " not in rel[1]
        assert rel[5].startswith("traj") and rel[5][4:].isdigit()


def test_ssv2_labels_and_annotations(sample: Path):
    labels = json.loads((sample / "ssv2" / "labels.json").read_text())
    assert sorted(labels.values(), key=int) == [str(i) for i in range(len(DIRECTIONS))]
    assert all("[" not in k for k in labels)
    entries = json.loads((sample / "ssv2" / "train.json").read_text())
    assert len(entries) == CLIPS + CORRUPT
    assert [e["id"] for e in entries] == [str(100000 + i) for i in range(len(entries))]
    for e in entries:
        assert set(e) == {"id", "label", "template", "placeholders"}
        assert e["template"].replace("[", "").replace("]", "") in labels
        assert e["label"] == e["template"].replace("[something]", e["placeholders"][0]).lower()
    # Balanced directions over the good clips.
    templates = [e["template"] for e in _good_ssv2(sample)]
    assert all(templates.count(t) == CLIPS // len(DIRECTIONS) for t in SSV2_TEMPLATES.values())


def test_ssv2_videos_decode_and_match_motion(sample: Path):
    videos = sample / "ssv2" / "videos"
    w, h = SMALL["video_size"]
    for e in _good_ssv2(sample):
        path = videos / f"{e['id']}.webm"
        vr = decord.VideoReader(str(path), num_threads=1)
        assert len(vr) == SMALL["frames"] and vr[0].shape == (h, w, 3)
        cap = cv2.VideoCapture(str(path))
        ok, frame = cap.read()
        assert ok and frame.shape == (h, w, 3)
        cap.release()
        motion = json.loads((videos / f"{e['id']}.motion.json").read_text())
        assert motion["id"] == e["id"] and motion["object"]["name"] == e["placeholders"][0]
        assert SSV2_TEMPLATES[motion["direction"]] == e["template"]
        assert (motion["width"], motion["height"], motion["frames"], motion["fps"]) == (w, h, 32, 12)
        for key in ("object_xy", "object_xy_image", "object_scale", "hand_xy", "shake_xy", "illumination"):
            assert len(motion[key]) == SMALL["frames"], key
        assert math.isclose(np.linalg.norm(motion["unit_vector"]), 1.0)
        _check_pixels(motion, _ssv2_frames(path))


def test_ssv2_corrupt_entries(sample: Path):
    bad = _ssv2_bad(sample)
    assert sorted(bad.values()) == sorted(["empty", "truncated", "not_video", "missing", "too_short"])
    videos = sample / "ssv2" / "videos"
    for clip_id, kind in bad.items():
        path = videos / f"{clip_id}.webm"
        assert not (videos / f"{clip_id}.motion.json").exists()
        if kind == "missing":
            assert not path.exists()
        elif kind == "empty":
            assert path.stat().st_size == 0
        elif kind == "not_video":
            assert path.read_bytes().startswith(b"this is a text file")
        elif kind == "truncated":  # decodes to well under the clip's frames, or not at all
            assert path.stat().st_size > 0
            with contextlib.suppress(RuntimeError):
                assert len(decord.VideoReader(str(path), num_threads=1)) < SMALL["frames"] // 2
        else:
            assert len(decord.VideoReader(str(path), num_threads=1)) == 10
        if kind in ("empty", "not_video", "missing"):
            with pytest.raises(RuntimeError):
                decord.VideoReader(str(path), num_threads=1)


def test_bridge_files_actions_and_motion(sample: Path):
    bad = json.loads((sample / "bridge" / "corrupt.json").read_text())
    assert list(bad.values()) == ["missing_policy_out"]
    n = SMALL["bridge_frames"]
    w, h = SMALL["bridge_size"]
    for traj in _trajectories(sample):
        rel = traj.relative_to(sample / "bridge").as_posix()
        instruction, confidence = (traj / "lang.txt").read_text().splitlines()
        assert confidence == "confidence: 1" and traj.parts[-5] == instruction.replace(" ", "_")
        images = sorted((traj / "images0").glob("im_*.jpg"))
        assert len(images) == n and cv2.imread(str(images[0])).shape == (h, w, 3)
        with open(traj / "obs_dict.pkl", "rb") as f:
            obs = pickle.load(f)
        assert (
            obs["state"].shape == (n, 7) and obs["full_state"].shape == (n, 7) and len(obs["time_stamp"]) == n
        )
        with open(traj / "agent_data.pkl", "rb") as f:
            assert pickle.load(f)["traj_ok"] is True
        motion = json.loads((traj / "motion.json").read_text())
        assert motion["id"] == rel and motion["instruction"] == instruction
        if rel in bad:
            assert not (traj / "policy_out.pkl").exists()
            continue
        with open(traj / "policy_out.pkl", "rb") as f:
            actions = np.stack([step["actions"] for step in pickle.load(f)])
        assert actions.shape == (n - 1, 7) and actions.dtype == np.float64
        assert set(np.unique(actions[:, 6])) <= {0.0, 1.0}
        np.testing.assert_allclose(actions[:, :6], np.diff(obs["state"][:, :6], axis=0))
        # Every step moves along the direction's axis with its sign; the other axes barely move.
        unit = np.array(motion["unit_vector"])
        axis = int(np.argmax(np.abs(unit)))
        assert np.all(actions[:, axis] * unit[axis] > 0), (rel, motion["direction"])
        off = np.delete(np.abs(actions[:, :3]).sum(0), axis)
        assert np.all(off < 0.2 * abs(actions[:, axis].sum()))
        _check_pixels(motion, _bridge_frames(traj, n))


def test_same_seed_same_bytes(sample: Path, tmp_path: Path):
    generate_sample(tmp_path, clips=CLIPS, seed=3, corrupt=CORRUPT, **SMALL)
    for pattern in (
        "ssv2/*.json",
        "ssv2/videos/*.motion.json",
        "bridge/**/*.json",
        "bridge/**/*.jpg",
        "bridge/**/*.pkl",
    ):
        files = sorted(p.relative_to(sample) for p in sample.glob(pattern))
        assert files and files == sorted(p.relative_to(tmp_path) for p in tmp_path.glob(pattern))
        for rel in files:
            assert (sample / rel).read_bytes() == (tmp_path / rel).read_bytes(), rel
    # Decoded VP9 pixels agree even if the container bytes do not.
    first = "ssv2/videos/100000.webm"
    assert np.array_equal(_ssv2_frames(sample / first), _ssv2_frames(tmp_path / first))


def test_other_seed_differs(sample: Path, tmp_path: Path):
    generate_sample(tmp_path, clips=CLIPS, seed=4, ssv2=False, **SMALL)
    assert not (tmp_path / "ssv2").exists()
    ours = {p.relative_to(tmp_path): p.read_bytes() for p in tmp_path.glob("bridge/**/motion.json")}
    theirs = {p.relative_to(sample): p.read_bytes() for p in sample.glob("bridge/**/motion.json")}
    assert ours and ours != theirs


def test_manifest_of_segments_of_long_videos(sample: Path):
    import csv

    root = sample / "manifest"
    rows = list(csv.DictReader((root / "clips.csv").open()))
    bad = json.loads((root / "corrupt.json").read_text())
    assert sorted(bad.values()) == ["past_the_end", "start_after_end"]
    good = [r for line, r in enumerate(rows, 2) if str(line) not in bad]
    frames, fps = SMALL["frames"], SMALL["fps"]
    assert len(good) == 6 and len({r["path"] for r in good}) == 2
    for r in good:  # back-to-back segments of one scene each, covering the whole video
        vr = decord.VideoReader(str(root / r["path"]), num_threads=1)
        assert len(vr) == 3 * frames and vr.get_avg_fps() == fps
        assert round((float(r["end"]) - float(r["start"])) * fps) == frames  # millisecond times
        assert r["label"] in {t.replace("[", "").replace("]", "") for t in SSV2_TEMPLATES.values()}
