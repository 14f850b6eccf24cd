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
