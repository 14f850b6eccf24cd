"""The ``conla`` command as a user runs it: a subprocess, real configs, real exit codes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def conla(*args: str, cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1"}
    env.pop("MLFLOW_TRACKING_URI", None)
    return subprocess.run(
        [sys.executable, "-m", "conla.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["prepare", "-c", "configs/local/prepare.yaml", "pairs.sise=3"],
            "unknown key 'pairs.sise': did you mean 'pairs.size'?",
        ),
        (
            ["prepare", "-c", "configs/local/prepare.yaml", "dataset.root=/no/such/folder"],
            "dataset.root: '/no/such/folder' does not exist",
        ),
        (
            ["prepare", "-c", "configs/local/nope.yaml"],
            "config file 'configs/local/nope.yaml' does not exist",
        ),
        (
            [
                "prepare",
                "-c",
                "configs/local/prepare.yaml",
                "labeling.spacy_model=en_core_web_xx",
                "dataset.format=bridge",
                "dataset.root=.",
            ],
            "spaCy pipeline 'en_core_web_xx' is not installed",
        ),
        (["pipeline", "sample.clips=0"], "sample.clips: must be >= 1"),
        (
            ["generate-sample", "never-written", "--counterfactual", "2", "--corrupt", "1"],
            "--counterfactual writes groups of 3 clips; leave out --clips and --corrupt",
        ),
        (["pipeline", "preset=giant"], "unknown preset 'giant'"),
    ],
)
def test_user_mistakes_print_one_error_line(tmp_path, args, message):
    done = conla(*args, cwd=REPO, timeout=120)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr
    assert "Traceback" not in done.stderr


def test_print_config_shows_the_resolved_values():
    done = conla(
        "prepare",
        "-c",
        "configs/local/prepare.yaml",
        "pairs.size=48",
        "--print-config",
        cwd=REPO,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "size: 48" in done.stdout and "format: ssv2" in done.stdout


def test_generate_sample_command(tmp_path):
    done = conla(
        "generate-sample", str(tmp_path / "s"), "--clips", "2", "--corrupt", "1", cwd=tmp_path, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert "wrote synthetic sample data" in done.stdout
    entries = json.loads((tmp_path / "s" / "ssv2" / "train.json").read_text())
    assert len(entries) == 3 and len(list((tmp_path / "s" / "ssv2" / "videos").glob("*.webm"))) == 3
    assert (tmp_path / "s" / "bridge").is_dir()
    done = conla("generate-sample", str(tmp_path / "v"), "--clips", "2", "--layout", "ssv2", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "v" / "ssv2" / "train.json").is_file() and not (tmp_path / "v" / "bridge").exists()


def test_generate_sample_counterfactual_command(tmp_path):
    done = conla("generate-sample", str(tmp_path / "cf"), "--counterfactual", "1", cwd=tmp_path, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "wrote a synthetic counterfactual set" in done.stdout and "groups: 1" in done.stdout
    videos = tmp_path / "cf" / "ssv2" / "videos"
    roles = [json.loads(p.read_text())["role"] for p in sorted(videos.glob("*.motion.json"))]
    assert roles == ["base", "other_motion", "other_scene"] and len(list(videos.glob("*.webm"))) == 3


@pytest.mark.slow
def test_readme_pipeline_end_to_end(tmp_path):
    """What `make pipeline` runs, from a scratch working directory: sample data, both layouts
    prepared, summaries printed, one MLflow parent run with a child per prepare job."""
    config = REPO / "configs" / "local" / "pipeline.yaml"
    done = conla(
        "pipeline",
        "-c",
        str(config),
        "sample.clips=8",
        "stage1.optim.steps=20",
        "stage1.checkpoint.every=10",
        "stage2.optim.steps=10",
        "stage2.optim.batch_size=4",
        "stage3.optim.steps=10",
        "stage3.optim.batch_size=4",
        "real_bridge.dir=null",  # the sample's Bridge layout (the real one is covered by tests/test_policy*.py)
        cwd=tmp_path,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    out = tmp_path / "outputs" / "pipeline"
    for dataset in ("ssv2", "bridge"):
        summary = json.loads((out / "prepare" / dataset / "summary.json").read_text())
        assert summary["clips_kept"] == 8 and summary["pairs_written"] == 16
        assert summary["clips_rejected"] == (5 if dataset == "ssv2" else 1)
    assert done.stdout.count("prepared sample-") == 2 and "MLflow run" in done.stdout

    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("conla")
    runs = client.search_runs([experiment.experiment_id])
    parents = [r for r in runs if r.data.tags.get("conla.job") == "pipeline"]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parents[0].info.run_id]
    # prepare x 2, stage 1, evaluate, latent labeling, stage 2, stage 3 from stage 2 and from scratch
    assert len(parents) == 1 and len(children) == 8
    assert (out / "evaluate" / "report.md").is_file() and (out / "evaluate" / "metrics.json").is_file()
    assert (out / "stage1" / "export" / "model.safetensors").is_file()
    assert "stage 1 trained to step 20" in done.stdout
    assert json.loads((out / "latents" / "summary.json").read_text())["pairs"] == 16
    assert all(r.info.status == "FINISHED" for r in runs)
    from conla.models.policy import ConLAPolicy

    policy = ConLAPolicy.from_pretrained(out / "stage3" / "export")
    assert policy.predict_action(np.zeros((64, 64, 3), np.uint8), "move the block left").shape == (7,)
    table = (out / "table1.md").read_text()
    assert "| latent-pretrained |" in table and "| scratch |" in table
