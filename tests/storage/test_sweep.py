"""``conla sweep`` with its prepared pairs (``stage1.data.dir``) in a bucket of the real S3 server on
127.0.0.1 (tests/storage/conftest.py): the data-fraction subsets are cut from the bucket, the trials
read the pairs from the bucket, and the sweep's own output.dir may be in the bucket too."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml

from conla import storage
from conla.config import load_config, read_yaml
from conla.tune.config import SweepConfig
from conla.tune.fraction import fraction_subset
from tests.storage.bucket import keys, read_object, read_rows

REPO = Path(__file__).resolve().parents[2]


def test_fraction_subsets_cut_from_a_bucket_are_those_of_the_local_folder(
    prepared, bucket, s3_client, tmp_path
):
    storage.upload_dir(prepared, f"{bucket}/prepared")
    assert fraction_subset(f"{bucket}/prepared", 1.0, tmp_path / "b") == f"{bucket}/prepared"  # no copy
    here = fraction_subset(prepared, 0.5, tmp_path / "a")
    there = fraction_subset(f"{bucket}/prepared", 0.5, tmp_path / "b")
    assert there == tmp_path / "b" / "prepared-fraction-0.5"
    assert sorted(p.name for p in (there / "pairs").iterdir()) == sorted(
        p.name for p in (here / "pairs").iterdir()
    )
    assert pq.read_table(there / "pairs").to_pylist() == pq.read_table(here / "pairs").to_pylist()
    assert 0 < pq.read_table(there / "pairs").num_rows < pq.read_table(Path(prepared) / "pairs").num_rows
    assert json.loads((there / "classes.json").read_text()) == json.loads((here / "classes.json").read_text())
    stamp = (there / "subset.json").stat().st_mtime_ns
    assert fraction_subset(f"{bucket}/prepared", 0.5, tmp_path / "b") == there  # reused, not cut again
    assert (there / "subset.json").stat().st_mtime_ns == stamp
    assert json.loads((there / "subset.json").read_text())["source"] == f"{bucket}/prepared"
    # Into a bucket: the same rows and classes; the marker is written last, and a second call reuses it.
    into = fraction_subset(f"{bucket}/prepared", 0.5, f"{bucket}/subsets")
    assert into == f"{bucket}/subsets/prepared-fraction-0.5"
    assert read_rows(s3_client, into, "pairs") == pq.read_table(here / "pairs").to_pylist()
    assert json.loads(read_object(s3_client, f"{into}/classes.json")) == json.loads(
        (here / "classes.json").read_text()
    )
    marker = s3_client.head_object(Bucket=bucket[5:], Key="subsets/prepared-fraction-0.5/subset.json")
    assert fraction_subset(f"{bucket}/prepared", 0.5, f"{bucket}/subsets") == into
    again = s3_client.head_object(Bucket=bucket[5:], Key="subsets/prepared-fraction-0.5/subset.json")
    assert again["ETag"] == marker["ETag"] and again["LastModified"] == marker["LastModified"]


@pytest.mark.slow
def test_a_data_fraction_sweep_from_a_bucket_into_a_bucket_and_its_restore(
    ray_cluster, prepared, bucket, s3_client, tmp_path
):
    """Pairs and the sweep's own output.dir in the bucket: Tune's experiment, the trials, the subsets,
    sweep.json and the tables land there; the same sweep again restores Tune's experiment from the
    bucket instead of retraining. (Evaluating trials is tests/tune/test_sweep.py's; evaluating an
    export in a bucket is test_policy_and_evaluate.py's.)"""
    from conla.tune import run_sweep

    storage.upload_dir(prepared, f"{bucket}/prepared")
    out = f"{bucket}/sweep"
    data = read_yaml(REPO / "configs" / "local" / "sweep.yaml")
    data["space"] = {"data.fraction": {"grid": [0.5, 1.0]}}
    data["base"] = str(REPO / data["base"])
    (tmp_path / "sweep.yaml").write_text(yaml.safe_dump(data))
    cfg = load_config(
        SweepConfig,
        tmp_path / "sweep.yaml",
        [
            f"stage1.data.dir={bucket}/prepared",
            "stage1.optim.steps=10",  # one report a trial: each trial's worker group takes ~25 s to start
            "stage1.checkpoint.every=10",
            "stage1.loss.warmup_steps=5",
            f"output.dir={out}",
            "tracking.enabled=false",
        ],
    )
    result = run_sweep(cfg)
    assert result.output_dir == out
    assert [(r["trial"], r["status"], r["step"]) for r in result.rows] == [
        ("trial-000", "completed", 10),
        ("trial-001", "completed", 10),
    ]
    assert all(r["metrics"]["loss/mse"] > 0 for r in result.rows)
    written = set(keys(s3_client, bucket, "sweep"))
    assert {"sweep.json", "config.yaml", "results.csv", "results.md", "results.png", "results.json"} <= {
        k.removeprefix("sweep/") for k in written
    }
    assert any(k.startswith("sweep/tune/") for k in written)
    for trial in ("trial-000", "trial-001"):
        assert f"sweep/trials/{trial}/export/export.json" in written
    subset = f"{out}/data/prepared-fraction-0.5"
    assert f"{subset.removeprefix(bucket + '/')}/subset.json" in written
    data_dirs = [
        yaml.safe_load(read_object(s3_client, f"{out}/trials/{t}/config.yaml"))["data"]["dir"]
        for t in ("trial-000", "trial-001")
    ]
    assert data_dirs == [subset, f"{bucket}/prepared"]
    half = read_rows(s3_client, subset, "pairs")
    assert 0 < len(half) < pq.read_table(Path(prepared) / "pairs").num_rows

    checkpoints = sorted(k for k in written if k.endswith("/state.json"))
    again = run_sweep(cfg)
    assert [r["metrics"]["loss/mse"] for r in again.rows] == [r["metrics"]["loss/mse"] for r in result.rows]
    rewritten = set(keys(s3_client, bucket, "sweep"))
    assert sorted(k for k in rewritten if k.endswith("/state.json")) == checkpoints  # nothing retrained
