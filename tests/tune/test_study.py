"""A sweep reported as a study: every export evaluated on another prepared folder (``evaluate_data``)
and, with ``seed_key``, the metrics as mean ± std over the seeds of each variant, as files and
artifacts of the sweep's run; bad values of either key fail before any work."""

from __future__ import annotations

import csv
import json
import statistics
from pathlib import Path

import pytest
import yaml

from conla.config import ConfigError, load_config, read_yaml
from conla.tune import SweepConfig

REPO = Path(__file__).resolve().parents[2]
LOCAL_SWEEP = REPO / "configs" / "local" / "sweep.yaml"


def study(tmp_path: Path, prepared: Path, out: Path, overrides: list[str]) -> SweepConfig:
    data = read_yaml(LOCAL_SWEEP)
    data["space"] = {"preset": {"grid": ["lapa", "conla"]}, "data.seed": {"grid": [0, 1]}}
    data["base"] = str(REPO / data["base"])
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_config(
        SweepConfig,
        path,
        [
            f"stage1.data.dir={prepared}",
            # One report a trial: each trial's worker group takes ~25 s to start.
            "stage1.optim.steps=10",
            "stage1.checkpoint.every=10",
            "stage1.loss.warmup_steps=5",
            f"output.dir={out}",
            "evaluate=true",
            "seed_key=data.seed",
            *overrides,
        ],
    )


def test_evaluate_data_that_is_not_prepared_fails_before_any_work(tmp_path, tracking_uri):
    from conla.tune import run_sweep

    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "sweep"
    # No Ray and no data: the evaluation data is checked first.
    cfg = study(tmp_path, tmp_path / "data", out, [f"evaluate_data={empty}", f"tracking.uri={tracking_uri}"])
    with pytest.raises(ConfigError, match=r"evaluate_data: '.*empty' holds no pairs/\*\.parquet"):
        run_sweep(cfg)
    assert not out.exists()  # no trial, no subset, no saved config
    assert not Path(tracking_uri.removeprefix("sqlite:///")).exists()  # no MLflow run


def test_seed_study_on_held_out_data_mean_and_std_over_seeds(ray_cluster, prepared, tmp_path, tracking_uri):
    from mlflow.tracking import MlflowClient

    from conla.tune import run_sweep
    from conla.tune.fraction import fraction_subset
    from conla.tune.summary import summary_columns

    # Another prepared folder (a subset here, to keep the test short; a real study holds other clips).
    other = fraction_subset(prepared, 0.5, tmp_path / "other")
    out = tmp_path / "sweep"
    cfg = study(
        tmp_path,
        prepared,
        out,
        [f"evaluate_data={other}", f"tracking.uri={tracking_uri}", "tracking.experiment=study-tests"],
    )
    result = run_sweep(cfg)
    assert [r["status"] for r in result.rows] == ["completed"] * 4

    # Every export was evaluated on the other folder, and the table says so.
    for row in result.rows:
        metrics = json.loads((Path(row["evaluation"]) / "metrics.json").read_text())
        assert metrics["data"]["dir"] == str(other)
    with (out / "evaluation.csv").open() as f:
        trials = list(csv.DictReader(f))
    assert len(trials) == 4 and {t["evaluated on"] for t in trials} == {str(other)}
    assert f"Evaluated on `{other}`" in (out / "evaluation.md").read_text()

    # One summary row per preset, its mean the mean of its trials' values, over both seeds.
    with (out / "evaluation_summary.csv").open() as f:
        summary = list(csv.DictReader(f))
    assert sorted(r["preset"] for r in summary) == ["conla", "lapa"]
    checked = 0
    for row in summary:
        mine = [t for t in trials if t["preset"] == row["preset"]]
        assert row["n"] == "2" and sorted(row["seeds"].split(", ")) == sorted(t["data.seed"] for t in mine)
        for column in summary_columns(cfg.metric):
            values = [float(t[column]) for t in mine if t[column] != ""]
            assert int(row[f"{column} n"]) == len(values), column
            if values:
                assert float(row[f"{column} mean"]) == pytest.approx(statistics.fmean(values), rel=1e-5)
                checked += 1
            if len(values) == 2:
                assert float(row[f"{column} std"]) == pytest.approx(
                    statistics.stdev(values), rel=1e-3, abs=1e-5
                )
    assert checked >= 2 * 4  # at least the final loss, perplexity, codes used, recon. MSE
    md = (out / "evaluation_summary.md").read_text()
    assert "| preset | n | data.seed | final loss/mse |" in md and md.count(" ± ") >= 8
    png = out / "evaluation_summary.png"
    assert png.stat().st_size > 1000
    assert {p.name for p in result.evaluation} >= {"evaluation_summary.md", "evaluation_summary.png"}

    client = MlflowClient(tracking_uri)
    experiment = client.get_experiment_by_name("study-tests").experiment_id
    (parent,) = client.search_runs([experiment], filter_string="tags.`conla.job` = 'sweep'")
    artifacts = {a.path for a in client.list_artifacts(parent.info.run_id, "results")}
    assert {f"results/evaluation_summary.{ext}" for ext in ("csv", "md", "png")} <= artifacts
    assert {"results/evaluation.csv", "results/evaluation.md"} <= artifacts
