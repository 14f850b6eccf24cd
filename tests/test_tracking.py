"""conla.tracking: what a run stores in MLflow."""

from __future__ import annotations

import json

import yaml

from conla.config import TrackingConfig
from conla.tracking import start_run


def test_log_dict_stores_json_and_yaml_artifacts(tmp_path, tracking_uri, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)  # the SQLite store keeps its artifacts beside the working directory
    cfg = TrackingConfig(uri=tracking_uri, experiment="tracking-test")
    metrics = {"nmi": 0.5, "probes": {"class_from_z_a": {"skipped": "one class"}}}
    with start_run(cfg, "evaluate", cfg, "log-dict") as run:
        run.log_dict(metrics, "metrics.json")
        run.log_dict(metrics, "tables/metrics.yaml")
    run.client.download_artifacts(run.run_id, "", str(tmp_path / "downloaded"))
    text = (tmp_path / "downloaded" / "metrics.json").read_text()
    assert json.loads(text) == metrics and text.startswith('{\n  "nmi"')  # indented, for reading
    assert yaml.safe_load((tmp_path / "downloaded" / "tables" / "metrics.yaml").read_text()) == metrics


def test_log_dict_is_a_no_op_when_tracking_is_off(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with start_run(TrackingConfig(enabled=False), "evaluate", TrackingConfig(), "off") as run:
        run.log_dict({"a": 1}, "a.json")
    assert not run.enabled and list(tmp_path.iterdir()) == []


def test_jobs_started_together_on_a_new_store_all_get_their_run(tmp_path):
    """Sweep trials or two `conla` commands started at once on a fresh mlflow.db: every one of them
    creates or finds the store and the experiment, instead of failing in MLflow's table migration."""
    import subprocess
    import sys
    import time

    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    start_at = time.time() + 15  # after every process has imported MLflow
    code = (
        "import sys, time\n"
        "from conla.config import TrackingConfig\n"
        "from conla.tracking import start_run\n"
        "cfg = TrackingConfig(uri=sys.argv[1], experiment='together')\n"
        "time.sleep(max(0.0, float(sys.argv[2]) - time.time()))\n"
        "with start_run(cfg, 'evaluate', cfg, 'job-' + sys.argv[3]):\n"
        "    pass\n"
    )
    env = {k: v for k, v in __import__("os").environ.items() if k != "MLFLOW_TRACKING_URI"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, uri, str(start_at), str(i)],
            cwd=tmp_path,
            env=env,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(4)
    ]
    errors = [p.communicate(timeout=180)[1] for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, "\n".join(errors)
    client = MlflowClient(tracking_uri=uri)
    runs = client.search_runs([client.get_experiment_by_name("together").experiment_id])
    assert sorted(r.info.run_name for r in runs) == [f"job-{i}" for i in range(4)]
