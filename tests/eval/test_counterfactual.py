"""The counterfactual measure and the two new baselines: known answers on constructed cases, then
`conla evaluate` end to end on a prepared counterfactual set."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conla.config import build
from conla.eval import EvaluateConfig, run_evaluate
from conla.eval.counterfactual import code_scores, counterfactual_scores, pair_ids, similarity_scores
from conla.eval.encode import mean_colour, mse
from conla.eval.scores import reverse_code_agreement

# Two groups of (base, other_motion, other_scene) clips, each at two frame pairs (t, t+k).
ROLES = {"base": (0, 0), "other_motion": (0, 1), "other_scene": (1, 0)}
ROWS = [(g, role, f) for g in range(2) for role in ROLES for f in ("0:30", "17:47")]
FRAMES = np.array([f for _, _, f in ROWS])
SCENE = np.array([f"scene-{g}-{ROLES[r][0]}" for g, r, _ in ROWS])
MOTION = np.array([f"motion-{g}-{ROLES[r][1]}" for g, r, _ in ROWS])


def _one_hot(ids: np.ndarray) -> np.ndarray:
    return np.eye(len(np.unique(ids)))[np.unique(ids, return_inverse=True)[1]]


def test_an_embedding_of_the_motion_scores_1_and_one_of_the_scene_minus_1():
    # At the second frame pair every vector is negated: were pairs at different frames compared, the
    # same-motion similarity would fall below 1.
    sign = np.where(FRAMES == "0:30", 1.0, -1.0)[:, None]
    motion = similarity_scores(_one_hot(MOTION) * sign, FRAMES, SCENE, MOTION)
    assert motion["same_motion_other_scene"] == pytest.approx(1.0)
    assert motion["same_scene_other_motion"] == pytest.approx(0.0)
    assert motion["other_scene_other_motion"] == pytest.approx(0.0) and motion["difference"] == pytest.approx(
        1.0
    )
    scene = similarity_scores(_one_hot(SCENE) * sign, FRAMES, SCENE, MOTION)
    assert scene["same_scene_other_motion"] == pytest.approx(1.0) and scene["difference"] == pytest.approx(
        -1.0
    )
    # Half motion, half scene: the two relations tie.
    mixed = similarity_scores(np.hstack([_one_hot(MOTION), _one_hot(SCENE)]), FRAMES, SCENE, MOTION)
    assert mixed["same_motion_other_scene"] == pytest.approx(0.5) and mixed["difference"] == pytest.approx(
        0.0
    )
    # A constant embedding cannot tell anything apart.
    flat = similarity_scores(np.ones((len(ROWS), 3)), FRAMES, SCENE, MOTION)
    assert flat["difference"] == pytest.approx(0.0) and flat["other_scene_other_motion"] == pytest.approx(1.0)


def test_identical_codes_per_relation():
    motion_index = np.unique(MOTION, return_inverse=True)[1]
    codes = np.stack([motion_index, motion_index, motion_index, np.zeros(len(ROWS), int)], 1)
    s = code_scores(codes, _one_hot(MOTION), FRAMES, SCENE, MOTION)
    assert s["identical"] == pytest.approx(
        {"same_motion_other_scene": 1.0, "same_scene_other_motion": 0.0, "other_scene_other_motion": 0.0}
    )
    # The last token is the same everywhere: a quarter of the tokens agree across motions.
    assert s["token_agreement"]["same_scene_other_motion"] == pytest.approx(0.25)
    assert s["difference"] == pytest.approx(1.0)


def _write_motions(folder: Path, with_ids: bool) -> list[str]:
    folder.mkdir()  # a fresh folder: motion.json files are read once per path and cached
    paths = []
    for i, (g, role, _) in enumerate(ROWS):
        path = folder / f"{i}.motion.json"
        ids = {"group": g, "role": role, "scene_id": SCENE[i], "motion_id": MOTION[i]} if with_ids else {}
        path.write_text(json.dumps({"direction": "left", **ids}))
        paths.append(str(path))
    return paths


def _stand_ins(paths: list[str], index_t: np.ndarray):
    pairs = SimpleNamespace(motion_path=paths, index_t=index_t, index_tk=index_t + 30)
    z = _one_hot(MOTION)
    codes = np.repeat(np.unique(MOTION, return_inverse=True)[1][:, None], 4, 1)
    return SimpleNamespace(z_a=z, z_v=_one_hot(SCENE), z_q=z, codes=codes), pairs


def test_counterfactual_scores_read_the_ids_and_skip_without_them(tmp_path):
    paths = _write_motions(tmp_path / "ids", with_ids=True)
    assert pair_ids([paths[0], None]) == [("0", "scene-0-0", "motion-0-0"), None]
    index_t = np.array([int(f.split(":")[0]) for f in FRAMES])
    enc, pairs = _stand_ins(paths, index_t)
    m = counterfactual_scores(enc, pairs)
    assert m["pairs"] == 12 and m["groups"] == 2
    assert m["n"] == {
        "same_motion_other_scene": 4,
        "same_scene_other_motion": 4,
        "other_scene_other_motion": 22,
    }
    assert m["z_a"]["difference"] == pytest.approx(1.0) and m["z_v"]["difference"] == pytest.approx(-1.0)
    assert m["codes"]["identical"]["same_motion_other_scene"] == 1.0
    lapa = SimpleNamespace(**{**vars(enc), "z_v": None})  # no Z_v without disentangle
    assert "no Z_v" in counterfactual_scores(lapa, pairs)["z_v"]["skipped"]
    # Every clip at its own start (random pair sampling): nothing to compare.
    enc, pairs = _stand_ins(paths, np.arange(len(ROWS)))
    assert "pairs.sampling=uniform" in counterfactual_scores(enc, pairs)["skipped"]
    enc, pairs = _stand_ins(_write_motions(tmp_path / "plain", with_ids=False), index_t)
    assert "--counterfactual" in counterfactual_scores(enc, pairs)["skipped"]


def test_reverse_code_agreement_and_its_chance():
    codes = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [1, 1, 1, 1], [2, 2, 2, 2]])
    same = reverse_code_agreement(codes, codes.copy())
    assert same["sequence"] == 1.0 and same["per_token"] == [1.0] * 4 and same["n"] == 4
    # Each reversed pair gets the code of another pair: no pair agrees, but independent draws with
    # the same marginals would (1/4 each of 4 codes -> 4 * 1/16).
    swapped = reverse_code_agreement(codes, codes[[1, 0, 3, 2]])
    assert swapped["sequence"] == 0.0 and swapped["sequence_chance"] == pytest.approx(0.25)
    one_token = codes.copy()
    one_token[:, 0] = 9
    partly = reverse_code_agreement(codes, one_token)
    assert partly["sequence"] == 0.0 and partly["per_token"] == [0.0, 1.0, 1.0, 1.0]
    assert reverse_code_agreement(np.zeros((0, 4)), np.zeros((0, 4)))["sequence"] is None


def test_mean_colour_baseline():
    flat = torch.tensor([0.2, 0.5, 0.9]).view(1, 3, 1, 1).expand(2, 3, 8, 8)
    assert mse(mean_colour(flat), flat).tolist() == pytest.approx([0.0, 0.0])
    halves = torch.zeros(1, 3, 8, 8)
    halves[..., :4] = 1.0  # half black, half white: every pixel is 0.5 away from the mean
    assert mean_colour(halves)[0, :, 0, 0].tolist() == [0.5, 0.5, 0.5]
    assert mse(mean_colour(halves), halves).item() == pytest.approx(0.25)


def test_evaluate_reports_the_measure_on_a_prepared_counterfactual_set(
    counterfactual_prepared, lam_export, tmp_path, tracking_uri
):
    out = tmp_path / "eval"
    cfg = build(
        EvaluateConfig,
        {
            "data": {"dir": str(counterfactual_prepared)},
            "init": {"from": str(lam_export)},
            "device": "cpu",
            "output": {"dir": str(out)},
            "tracking": {"uri": tracking_uri},
            "plots": {"reconstructions": 2},
        },
    )
    result = run_evaluate(cfg)
    m = json.loads((out / "metrics.json").read_text())
    cf = m["counterfactual"]
    assert cf["pairs"] == 48 and cf["groups"] == 4
    # 4 groups x 4 frame pairs, one pair of pairs each; the unrelated ones fill the rest.
    assert cf["n"]["same_motion_other_scene"] == cf["n"]["same_scene_other_motion"] == 16
    for key in ("z_a", "z_v", "codes"):
        for relation in ("same_motion_other_scene", "same_scene_other_motion", "other_scene_other_motion"):
            assert -1.0 - 1e-6 <= cf[key][relation] <= 1.0 + 1e-6, (key, relation)
        assert cf[key]["difference"] == pytest.approx(
            cf[key]["same_motion_other_scene"] - cf[key]["same_scene_other_motion"]
        )
    for share in (*cf["codes"]["identical"].values(), *cf["codes"]["token_agreement"].values()):
        assert 0.0 <= share <= 1.0
    # A random encoder of pixels sees the scene: same-scene pairs are more alike than unrelated ones.
    assert cf["z_a"]["same_scene_other_motion"] > cf["z_a"]["other_scene_other_motion"]
    rec = m["reconstruction"]
    assert 0 < rec["mean_colour_mse"] < 1 and 0 <= rec["reverse_code_agreement"]["sequence"] <= 1
    assert len(rec["reverse_code_agreement"]["per_token"]) == m["export"]["num_tokens"]
    report = (out / "report.md").read_text()
    assert "| counterfactual Z_a: cosine same motion / same scene |" in report
    assert "| reverse code agreement |" in report and "mean colour of O_t+k" in report
    text = result.describe()
    assert "counterfactual cosine same motion / same scene: Z_a" in text and "mean colour" in text
