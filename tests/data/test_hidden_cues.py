"""``hide_cues``: scenes whose first frame does not tell the motion (docs/ablation.md, "What in O_t
gives the motion away"), in the sample and in the counterfactual sets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from conla.data.counterfactual import ROLES, generate_counterfactuals
from conla.data.sample import SSV2_PULL_TEMPLATES, SSV2_TEMPLATES, generate_sample
from conla.data.scene import DIRECTIONS, MOTION_FIELDS, Scene

SMALL = {"video_size": (48, 36), "frames": 32, "workers": 1}


def _side_rule(hide_cues: bool, scenes: int = 300) -> tuple[float, float]:
    """How often "the object starts on the half it moves away from" holds at the study's early frames,
    over the lateral and vertical scenes, and the share of them whose hand pulls."""
    hits, total, pulls = 0, 0, 0
    for i in range(scenes):
        direction = DIRECTIONS[i % 4]  # left, right, up, down
        s = Scene(np.random.default_rng([3, i]), direction, (160, 120), 48, "hand", hide_cues=hide_cues)
        pulls += s.pulls
        for t in range(0, 18, 3):
            if direction in ("left", "right"):
                hits += bool(s.x[t] < s.w / 2) == (direction == "right")
            else:
                hits += bool(s.y[t] < s.h / 2) == (direction == "down")
            total += 1
    return hits / total, pulls / scenes


def test_the_start_tells_the_direction_by_default_and_not_with_hidden_cues():
    rule, pulls = _side_rule(False)
    assert rule == 1.0 and pulls == 0
    rule, pulls = _side_rule(True)
    assert rule < 0.75, rule  # measured 0.64: the object sits a little behind its path's centre
    assert 0.35 < pulls < 0.65, pulls


def test_a_pulling_hand_is_on_the_side_the_object_moves_to():
    for i in range(40):
        s = Scene(np.random.default_rng([4, i]), "right", (160, 120), 48, "hand", hide_cues=True)
        hand_ahead = s.agent_xy[0, 0] > s.x[0]
        assert hand_ahead == s.pulls, i


def test_sample_with_hidden_cues_labels_the_pulls(tmp_path: Path):
    generate_sample(tmp_path, clips=12, seed=2, bridge=False, manifest=False, hide_cues=True, **SMALL)
    root = tmp_path / "ssv2"
    labels = json.loads((root / "labels.json").read_text())
    assert len(labels) == len(DIRECTIONS) + 2
    assert labels["Pulling something from left to right"] == "7"
    seen = set()
    for entry in json.loads((root / "train.json").read_text()):
        motion = json.loads((root / "videos" / f"{entry['id']}.motion.json").read_text())
        assert motion["cues"] == "hidden"
        pulled = motion["hand"] == "pull" and motion["direction"] in SSV2_PULL_TEMPLATES
        expected = SSV2_PULL_TEMPLATES if pulled else SSV2_TEMPLATES
        assert entry["template"] == expected[motion["direction"]], entry
        assert entry["template"].replace("[", "").replace("]", "") in labels
        seen.add(motion["hand"])
    assert seen == {"push", "pull"}


def test_counterfactuals_with_hidden_cues_keep_the_motion_with_its_start_and_pull(tmp_path: Path):
    generate_counterfactuals(tmp_path, groups=6, seed=3, hide_cues=True, **SMALL)
    groups: dict[int, dict[str, dict]] = {}
    for path in (tmp_path / "ssv2" / "videos").glob("*.motion.json"):
        m = json.loads(path.read_text())
        groups.setdefault(m["group"], {})[m["role"]] = m
    for g, clips in groups.items():
        base, other_motion, other_scene = (clips[r] for r in ROLES)
        assert all(other_scene[k] == base[k] for k in MOTION_FIELDS), g
        assert other_scene["hand"] == base["hand"]
        # The size is the scene's: the same scene keeps it, another scene draws its own.
        assert other_motion["object"]["half_size_px"] == base["object"]["half_size_px"]
        assert other_scene["object"]["half_size_px"] != base["object"]["half_size_px"]
    labels = json.loads((tmp_path / "ssv2" / "labels.json").read_text())
    assert len(labels) == len(DIRECTIONS) + 2


def test_constant_light_holds_the_gain_and_changes_nothing_else():
    def draw(constant_light: bool) -> Scene:
        rng = np.random.default_rng([5, 1])
        return Scene(rng, "left", (160, 120), 24, "hand", hide_cues=True, constant_light=constant_light)

    lit, constant = draw(False), draw(True)
    assert np.ptp(lit.gain) > 0.0 and np.all(constant.gain == 1.0)
    assert constant.motion("ssv2", "1", 12)["light"] == "constant"
    assert "light" not in lit.motion("ssv2", "1", 12)
    # Every other draw is the same: with the gain set back, the frames are equal.
    constant.gain = lit.gain
    for t in (0, 11, 23):
        assert np.array_equal(constant.frame(t), lit.frame(t)), t


def test_counterfactuals_with_constant_light_record_a_gain_of_one(tmp_path: Path):
    generate_counterfactuals(tmp_path, groups=2, seed=3, hide_cues=True, constant_light=True, **SMALL)
    motions = [json.loads(p.read_text()) for p in (tmp_path / "ssv2" / "videos").glob("*.motion.json")]
    assert len(motions) == 2 * len(ROLES)
    assert all(m["light"] == "constant" and set(m["illumination"]) == {1.0} for m in motions)
