"""``conla sweep`` with its prepared pairs (``stage1.data.dir``) in a bucket of the real S3 server on
127.0.0.1 (tests/storage/conftest.py): the data-fraction subsets are cut from the bucket into the
sweep's own folder, the trials read the pairs from the bucket."""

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

REPO = Path(__file__).resolve().parents[2]


def test_fraction_subsets_cut_from_a_bucket_are_those_of_the_local_folder(prepared, bucket, tmp_path):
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


@pytest.mark.slow
def test_a_data_fraction_sweep_over_pairs_in_a_bucket(ray_cluster, prepared, bucket, tmp_path):
    from conla.tune import run_sweep

    storage.upload_dir(prepared, f"{bucket}/prepared")
    out = tmp_path / "sweep"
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
    assert [(r["trial"], r["status"], r["step"]) for r in result.rows] == [
        ("trial-000", "completed", 10),
        ("trial-001", "completed", 10),
    ]
    data_dirs = [
        read_yaml(out / "trials" / t / "config.yaml")["data"]["dir"] for t in ("trial-000", "trial-001")
    ]
    assert data_dirs == [str(out / "data" / "prepared-fraction-0.5"), f"{bucket}/prepared"]
    assert all(r["metrics"]["loss/mse"] > 0 for r in result.rows)
