"""tools/latent_content.py: the changes between two frames it reads from a clip's motion.json."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def load_tool():
    spec = importlib.util.spec_from_file_location("latent_content", REPO / "tools" / "latent_content.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_recorded_change_between_two_frames_at_the_prepared_size(tmp_path):
    tool = load_tool()
    motion = {
        "width": 160,
        "height": 120,
        "object_xy_image": [[10, 10], [12, 11], [30, 20]],
        "object_xy": [[8, 9], [10, 10], [28, 19]],
        "object_scale": [1.0, 1.1, 2.0],
        "hand_xy": [[0, 9], [2, 10], [20, 19]],
        "shake_xy": [[1, -1], [0, 0], [-1, 2]],
        "illumination": [1.0, 1.05, 1.2],
        "background": {"drift_px_per_frame": [0.5, -0.25]},
        "distractors": [{"xy": [[50, 60], [51, 60], [54, 57]]}],
    }
    path = tmp_path / "clip.motion.json"
    path.write_text(json.dumps(motion))
    got = tool.changes(str(path), 0, 2, 64)
    sx, sy = 64 / 160, 64 / 120
    assert got["object"] == pytest.approx([20 * sx, 10 * sy, math.log(2.0)])  # without the shake
    assert got["agent"] == pytest.approx([20 * sx, 10 * sy])
    assert got["shake"] == pytest.approx([-2 * sx, 3 * sy])
    assert got["drift"] == pytest.approx([0.5 * 2 * sx, -0.25 * 2 * sy])
    assert got["log gain"] == pytest.approx([math.log(1.2)])
    assert got["distractor"] == pytest.approx([4 * sx, -3 * sy])
    assert set(got) == set(tool.FACTORS)
    assert (
        tool.changes(None, 0, 2, 64) is None and tool.changes(str(tmp_path / "none.json"), 0, 2, 64) is None
    )


def load_oracle():
    spec = importlib.util.spec_from_file_location("oracle_decoder", REPO / "tools" / "oracle_decoder.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_oracle_decoder_trains_on_the_recorded_changes_and_scores_held_out_pairs(prepared, tmp_path):
    tool = load_oracle()
    data = str(prepared)
    out = tmp_path / "oracle.json"
    args = ["--train", data, "--heldout", data, "--steps", "3", "--residual", "--model", "width=32"]
    export = tmp_path / "export"
    result = tool.main([*args, "--changes", "object,log gain", "--out", str(out), "--export", str(export)])
    assert json.loads(out.read_text()) == result
    assert result["heldout_pairs"] == 48 and result["model"]["width"] == 32
    assert result["changes"] == ["object", "log gain"]
    # Three steps from a residual start (O_t plus a random head's output): near copying O_t.
    assert 0 < result["copy_mse"] < result["mse"] < 4 * result["copy_mse"]
    assert 0 <= result["direction"] <= result["located"] <= 1
    with pytest.raises(SystemExit):
        tool.main(["--train", data, "--heldout", data, "--changes", "object,colour"])
    # The export is the frozen decoder of a stage-1 run with the same model settings.
    from conla.config import load_config
    from conla.models.io import read_lam
    from conla.train.config import Stage1Config
    from conla.train.stage1 import check_stage1

    parts = "[encoder.patch_embed,decoder]"
    settings = ["model.residual=true", "model.width=32", f"init.from={export}", f"init.parts={parts}"]
    cfg = load_config(
        Stage1Config, REPO / "configs" / "study" / "stage1.yaml", [f"data.dir={data}", *settings]
    )
    check_stage1(cfg)
    assert read_lam(export)["meta"]["oracle"]["mse"] == result["mse"]
    assert "offset_at_object" not in result  # reported with warp only


def test_the_oracle_decoder_with_warp_reports_where_it_reads_o_t(prepared):
    tool = load_oracle()
    data = str(prepared)
    args = ["--train", data, "--heldout", data, "--steps", "3", "--residual"]
    result = tool.main([*args, "--model", "width=32", "warp=true"])
    assert result["model"]["warp"] is True
    # Three steps from zero offsets: the decoder still reads O_t about where each pixel is.
    assert 0 <= result["offset_at_object"] < 1.0 and 0 <= result["offset_median"] < 1.0
    assert result["move_median"] > 0 and -1 <= result["offset_cosine"] <= 1
