"""Faults injected from outside the training code, on a real local Ray cluster.

- A Ray Train worker process killed mid-run (SIGKILL, as the OOM killer or a lost node would) is
  restarted by ``FailureConfig``; training resumes from the last checkpoint and ends at the target step.
- A whole job killed (driver and its local cluster) and run again under the same name resumes the same way.
In both, MLflow keeps one run whose metric history has every logged step exactly once.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from conla.config import build
from conla.train.config import Stage1Config

REPO = Path(__file__).resolve().parents[2]
STEPS, EVERY, LOG = 60, 30, 5


def fault_config(data: Path, out: Path, uri: str, max_failures: int) -> dict:
    return {
        "model": {"preset": "debug"},
        "loss": {"warmup_steps": 10},
        "optim": {"steps": STEPS, "batch_size": 8, "lr": 3e-4},
        "data": {"dir": str(data)},
        "scaling": {"num_workers": 2, "cpus_per_worker": 0.5},
        "checkpoint": {"every": EVERY, "max_failures": max_failures},
        "log": {"every": LOG, "images_every": 0},
        "output": {"dir": str(out)},
        "tracking": {"uri": uri},
    }


def checkpoint_steps(out: Path) -> list[int]:
    """Steps of the checkpoints reported so far (a folder counts once its state.json is whole: Ray
    copies the file into the storage folder, and a poll can see it empty or half-written)."""
    steps = []
    for path in (out / "ray").rglob("state.json"):
        try:
            steps.append(json.loads(path.read_text())["step"])
        except (json.JSONDecodeError, KeyError):
            continue
    return sorted(steps)


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def train_workers(root: psutil.Process) -> list[psutil.Process]:
    """Ray Train worker processes below ``root`` (this test's own cluster, not any other on the machine)."""
    found = []
    for proc in root.children(recursive=True):
        try:
            if "RayTrainWorker" in " ".join(proc.cmdline()):
                found.append(proc)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return found


def logged_steps(uri: str, run_name: str, key: str = "loss/mse") -> tuple[int, list[int]]:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    runs = client.search_runs(
        [client.get_experiment_by_name("conla").experiment_id], f"attributes.run_name = '{run_name}'"
    )
    steps = sorted(m.step for m in client.get_metric_history(runs[0].info.run_id, key)) if runs else []
    return len(runs), steps


def past_checkpoint(out: Path, uri: str) -> bool:
    """The moment to strike: steps after the last checkpoint are already in MLflow, so the resumed run
    recomputes steps it logged (and must not log them twice)."""
    done = checkpoint_steps(out)
    return (
        bool(done)
        and done[-1] < STEPS
        and logged_steps(uri, f"stage1-{out.name}")[1][-1:] >= [done[-1] + 2 * LOG]
    )


def test_a_killed_train_worker_is_restarted_and_training_resumes(ray_cluster, prepared, tmp_path):
    from conla.train.stage1 import run_stage1

    out, uri = tmp_path / "run", f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = build(Stage1Config, fault_config(prepared, out, uri, max_failures=1))
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(done=run_stage1(cfg)), daemon=True)
    thread.start()
    wait_for(lambda: past_checkpoint(out, uri), 240, "steps logged after the first checkpoint")
    victims = train_workers(psutil.Process(os.getpid()))
    assert len(victims) == 2, victims
    victims[1].send_signal(signal.SIGKILL)  # from outside: the training code sees nothing coming
    killed_at = time.monotonic()
    thread.join(timeout=400)
    assert not thread.is_alive(), "training did not finish after the worker was killed"
    assert result["done"].step == STEPS
    assert time.monotonic() - killed_at < 400
    # The restarted group resumed from a checkpoint: some step was checkpointed before and after the kill.
    steps = checkpoint_steps(out)
    assert steps[0] == EVERY and steps[-1] == STEPS
    runs, history = logged_steps(uri, f"stage1-{out.name}")
    assert runs == 1
    assert history == list(range(LOG, STEPS + 1, LOG)), history  # no gap, no duplicate


@pytest.mark.slow
def test_a_killed_job_run_again_under_the_same_name_resumes(prepared, tmp_path):
    import yaml

    out, uri = tmp_path / "run", f"sqlite:///{tmp_path / 'mlflow.db'}"
    config = tmp_path / "stage1.yaml"
    data = fault_config(prepared, out, uri, max_failures=0)
    data["ray"] = {"num_cpus": 2}
    config.write_text(yaml.safe_dump(data))
    command = [sys.executable, "-m", "conla.cli", "stage1", "-c", str(config)]
    env = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1"}
    job = subprocess.Popen(
        command,
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        wait_for(
            lambda: job.poll() is not None or past_checkpoint(out, uri),
            300,
            "steps logged after the first checkpoint",
        )
        assert job.poll() is None, job.stdout.read().decode()[-3000:]
        family = [psutil.Process(job.pid), *psutil.Process(job.pid).children(recursive=True)]
        for proc in family:  # the driver and the local cluster it started: the whole job, at once
            with contextlib.suppress(psutil.NoSuchProcess):
                proc.kill()
        job.wait(timeout=30)
    finally:
        if job.poll() is None:
            os.killpg(job.pid, signal.SIGKILL)
    before = checkpoint_steps(out)
    assert before and before[-1] < STEPS
    again = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=400)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert f"stage 1 trained to step {STEPS}" in again.stdout
    runs, history = logged_steps(uri, f"stage1-{out.name}")
    assert runs == 1
    assert history == list(range(LOG, STEPS + 1, LOG)), history


def test_an_interrupted_checkpoint_save_is_never_resumed_from(ray_cluster, prepared, tmp_path):
    """A save cut off half-way leaves a checkpoint folder that Ray Train never registered (and that has
    no state.json): the next run resumes from the last complete checkpoint, not from it."""
    import shutil

    from conla.train.guards import last_checkpoint
    from conla.train.stage1 import run_stage1

    out, uri = tmp_path / "run", f"sqlite:///{tmp_path / 'mlflow.db'}"
    data = fault_config(prepared, out, uri, max_failures=0)
    data["optim"]["steps"] = EVERY
    first = run_stage1(build(Stage1Config, data))
    assert first.step == EVERY
    good = Path(last_checkpoint(out)[1])
    # What an interrupted save leaves behind: a newer folder with the model shards but no state.json.
    partial = good.parent / "checkpoint_2999-01-01_00-00-00.000000"
    shutil.copytree(good, partial)
    (partial / "state.json").unlink()
    assert last_checkpoint(out)[1] == str(good)  # the guards' view: only complete checkpoints count

    data["optim"]["steps"] = EVERY + 2 * LOG
    again = run_stage1(build(Stage1Config, data))
    assert again.step == EVERY + 2 * LOG
    runs, history = logged_steps(uri, f"stage1-{out.name}")
    assert runs == 1 and history == list(range(LOG, EVERY + 2 * LOG + 1, LOG)), history
