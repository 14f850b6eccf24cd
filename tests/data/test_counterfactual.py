"""Counterfactual sets: each group's clips share exactly the scene or exactly the motion, the set is
deterministic, and `conla prepare` takes the same frames from every clip."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from conla.data.counterfactual import ROLES, counterfactual_scene, generate_counterfactuals, group_plan
from conla.data.sample import SSV2_TEMPLATES
from conla.data.scene import DIRECTIONS, MOTION_FIELDS, SCENE_FIELDS, Scene

GROUPS = 4  # the counterfactual_dir fixture


def _motions(out: Path) -> dict[int, dict[str, dict]]:
    """group -> role -> motion.json."""
    groups: dict[int, dict[str, dict]] = {}
    for path in sorted((out / "ssv2" / "videos").glob("*.motion.json")):
        m = json.loads(path.read_text())
        groups.setdefault(m["group"], {})[m["role"]] = m
    return groups


def test_groups_share_the_recorded_scene_or_motion(counterfactual_dir: Path):
    groups = _motions(counterfactual_dir)
    assert sorted(groups) == list(range(GROUPS))
    for g, clips in groups.items():
        assert sorted(clips) == sorted(ROLES)
        base, other_motion, other_scene = (clips[r] for r in ROLES)
        # Same scene, another motion: every scene field equal, the direction and the path not.
        assert other_motion["scene_id"] == base["scene_id"] != other_scene["scene_id"]
        assert all(other_motion[k] == base[k] for k in SCENE_FIELDS), g
        assert other_motion["direction"] != base["direction"]
        assert other_motion["motion_id"] != base["motion_id"]
        assert other_motion["object_xy"] != base["object_xy"]
        # Same motion, another scene: every motion field equal; the continuous scene draws differ.
        assert other_scene["motion_id"] == base["motion_id"]
        assert all(other_scene[k] == base[k] for k in MOTION_FIELDS), g
        for key in ("illumination", "shake_xy", "background", "distractors"):
            assert other_scene[key] != base[key], (g, key)
        # The two that share nothing.
        assert other_scene["scene_id"] != other_motion["scene_id"]
        assert other_scene["motion_id"] != other_motion["motion_id"]
    # Every clip has the same frame count; the first motions are balanced over the directions.
    assert {m["frames"] for clips in groups.values() for m in clips.values()} == {48}
    assert len({clips["base"]["direction"] for clips in groups.values()}) == GROUPS


def test_annotations_follow_the_scene_and_motion(counterfactual_dir: Path):
    entries = {e["id"]: e for e in json.loads((counterfactual_dir / "ssv2" / "train.json").read_text())}
    assert len(entries) == 3 * GROUPS
    for clips in _motions(counterfactual_dir).values():
        for m in clips.values():
            e = entries[m["id"]]
            assert e["template"] == SSV2_TEMPLATES[m["direction"]]
            assert e["placeholders"] == [m["object"]["name"]]
    labels = json.loads((counterfactual_dir / "ssv2" / "labels.json").read_text())
    assert len(labels) == len(DIRECTIONS)


def test_a_shared_scene_draws_the_same_pixels_away_from_the_object_and_hand():
    for g, directions in enumerate(group_plan(3, seed=5)):
        frames = {r: counterfactual_scene(5, g, r, directions, (96, 72), 40).frame(0) for r in ROLES}
        same_scene = (frames["base"] == frames["other_motion"]).all(-1).mean()
        other_scene = (frames["base"] == frames["other_scene"]).all(-1).mean()
        assert same_scene > 0.6 and other_scene < 0.05, (g, same_scene, other_scene)


def test_the_two_halves_come_from_their_own_generators():
    def scene(s: int, m: int, direction: str) -> Scene:
        return Scene(
            np.random.default_rng([s]), direction, (64, 48), 20, "hand", motion_rng=np.random.default_rng([m])
        )

    a, b, c = scene(1, 1, "left"), scene(1, 2, "up"), scene(2, 1, "left")
    for attr in ("bg", "gain", "shake", "skin", "half"):  # the scene ignores the motion's draws
        assert np.array_equal(getattr(a, attr), getattr(b, attr)), attr
    assert all(np.array_equal(d["x"], e["x"]) for d, e in zip(a.distractors, b.distractors, strict=True))
    for attr in ("x", "y", "scale"):  # the motion ignores the scene's draws
        assert np.array_equal(getattr(a, attr), getattr(c, attr)), attr
    assert not np.array_equal(a.bg, c.bg) and not np.array_equal(a.x, b.x)


def test_same_seed_same_set_and_another_seed_another(tmp_path: Path):
    small = {"video_size": (48, 36), "frames": 32}
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        generate_counterfactuals(tmp_path / name, groups=2, seed=seed, workers=1, **small)

    def files(name: str) -> dict[str, bytes]:
        root = tmp_path / name / "ssv2"
        return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*.json"))}

    assert files("a") == files("b") and len(files("a")) == 2 + 6
    assert files("a") != files("c")
    # Decoded pixels agree even if the VP9 container bytes do not.
    first = [cv2.VideoCapture(str(tmp_path / n / "ssv2/videos/100000.webm")).read() for n in ("a", "b")]
    assert first[0][0] and np.array_equal(first[0][1], first[1][1])


def test_prepare_takes_the_same_frames_from_every_clip(counterfactual_prepared: Path):
    rows = pq.read_table(counterfactual_prepared / "pairs", columns=["clip_id", "index_t", "index_tk"])
    per_clip: dict[str, set] = {}
    for clip, t, tk in zip(*(rows.column(c).to_pylist() for c in rows.column_names), strict=True):
        per_clip.setdefault(clip, set()).add((t, tk))
    assert len(per_clip) == 3 * GROUPS
    starts = list(per_clip.values())
    assert len(starts[0]) == 4 and all(s == starts[0] for s in starts)


def test_bad_group_count_is_refused(tmp_path: Path):
    from conla.config import UserError

    with pytest.raises(UserError, match="groups must be >= 1"):
        generate_counterfactuals(tmp_path / "x", groups=0)
    assert not (tmp_path / "x").exists()
