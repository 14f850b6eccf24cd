"""tools/summarize_runs.py: stage-1 runs trained one by one, grouped by variant as a sweep groups its
trials, each metric as mean ± std over the seeds; unfinished runs are named and left out."""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import pytest
import yaml

from conla.config import load_config, to_dict
from conla.train.config import Stage1Config

REPO = Path(__file__).resolve().parents[2]
STUDY = REPO / "configs" / "study" / "stage1_warp.yaml"


def load_tool():
    spec = importlib.util.spec_from_file_location("summarize_runs", REPO / "tools" / "summarize_runs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_run(root: Path, preset: str, seed: int, mse: float, evaluated: bool = True) -> Path:
    """A stage-1 output folder as `conla stage1` and `conla evaluate` leave it (the config resolved)."""
    run = root / f"{preset}-{seed}"
    (run / "evaluate").mkdir(parents=True)
    cfg = load_config(Stage1Config, STUDY, [f"preset={preset}", f"data.seed={seed}"])
    (run / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg)))
    (run / "result.json").write_text(json.dumps({"step": 6000, "metrics": {"loss/mse": mse / 2}}))
    if evaluated:
        metrics = {
            "codebook": {"usage": 0.75, "perplexity": 4.0 + seed, "codebook_size": 8},
            "reconstruction": {"mse": mse},
        }
        (run / "evaluate" / "metrics.json").write_text(json.dumps(metrics))
    return run


@pytest.mark.parametrize("preset", list(Stage1Config.PRESETS))
def test_the_variant_is_read_back_from_the_resolved_config(preset):
    cfg = load_config(Stage1Config, STUDY, [f"preset={preset}"])
    assert load_tool().variant(to_dict(cfg)) == preset


def test_runs_are_grouped_by_variant_over_seeds_and_an_unevaluated_one_is_left_out(tmp_path, capsys):
    tool = load_tool()
    runs = [
        write_run(tmp_path, "conla", 0, 0.010),
        write_run(tmp_path, "conla", 1, 0.014),
        write_run(tmp_path, "lapa", 0, 0.020),
        write_run(tmp_path, "lapa", 1, 0.030, evaluated=False),
    ]
    out = tmp_path / "table"
    assert tool.main([str(r) for r in runs] + ["--out", str(out)]) == 0
    assert f"{runs[3]}: left out, no evaluate/metrics.json" in capsys.readouterr().err
    with open(out / "evaluation_summary.csv") as f:
        rows = {r["preset"]: r for r in csv.DictReader(f)}
    assert rows["conla"]["n"] == "2" and rows["conla"]["seeds"] == "0, 1"
    assert float(rows["conla"]["recon. MSE mean"]) == pytest.approx(0.012)
    assert float(rows["conla"]["perplexity mean"]) == pytest.approx(4.5)
    assert float(rows["conla"]["codes used mean"]) == 6  # 0.75 of 8 codes
    assert float(rows["conla"]["final loss/mse mean"]) == pytest.approx(0.006)
    assert rows["lapa"]["n"] == "1" and rows["lapa"]["recon. MSE std"] == ""
    assert (out / "evaluation_summary.png").stat().st_size > 0
    assert "| conla | 2 | 0, 1 |" in (out / "evaluation_summary.md").read_text()


def test_another_evaluation_of_the_same_runs_is_read_from_its_own_folder(tmp_path):
    tool = load_tool()
    run = write_run(tmp_path, "action", 0, 0.010)
    (run / "real-ssv2").mkdir()
    (run / "real-ssv2" / "metrics.json").write_text(json.dumps({"reconstruction": {"mse": 0.031}}))
    out = tmp_path / "real"
    assert tool.main([str(run), "--evaluation", "real-ssv2", "--out", str(out)]) == 0
    with open(out / "evaluation_summary.csv") as f:
        (row,) = csv.DictReader(f)
    assert float(row["recon. MSE mean"]) == pytest.approx(0.031) and row["perplexity mean"] == ""


def test_no_finished_run_and_a_key_the_config_lacks_are_errors(tmp_path, capsys):
    tool = load_tool()
    with pytest.raises(SystemExit):
        tool.main([str(tmp_path / "nothing"), "--out", str(tmp_path / "table")])
    assert "no run is finished and evaluated" in capsys.readouterr().err
    run = write_run(tmp_path, "conla", 0, 0.010)
    with pytest.raises(SystemExit):
        tool.main([str(run), "--keys", "data.fractoin", "--out", str(tmp_path / "table")])
    assert "no key 'data.fractoin'" in capsys.readouterr().err
