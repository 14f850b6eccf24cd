"""Faults of ``conla prepare`` with its data in a bucket (the test's real S3 server):

- a Ray Data worker SIGKILLed from outside while it runs a decode or a write task;
- the store refusing half of all requests (503 SlowDown, through a real HTTP proxy in front of the
  server) for a few seconds once decoding starts: the AWS SDK retries them (conla.storage);
- the store refusing every request once decoding starts, for longer than the retries last: the job
  fails with one error line, no clip is rejected for it, and no ``pairs/`` is left in the bucket.

Each finished run is compared, row for row, with a run of the same config without the fault."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pyarrow.parquet as pq
import pytest
import yaml

from conla import storage
from conla.config import build
from conla.data.config import PrepareConfig
from conla.data.sample import dataset_section
from tests.faults import (
    RefusingProxy,
    fault_config,
    kill_while_running,
    local_outputs,
    pair_rows,
    reject_rows,
)


def bucket_dataset(sample_dir, bucket: str) -> dict:
    storage.upload_dir(sample_dir / "ssv2", f"{bucket}/sample/ssv2")
    return {
        "format": "ssv2",
        "root": f"{bucket}/sample/ssv2/videos",
        "labels": f"{bucket}/sample/ssv2/labels.json",
        "annotations": f"{bucket}/sample/ssv2/train.json",
    }


def bucket_outputs(s3_client, out: str) -> tuple[list[tuple], list[tuple]]:
    """The pair rows and reject rows under ``out`` in the bucket, after checking that ``pairs/`` holds
    only Parquet objects and that nothing of the run (staging, reject parts) is left."""
    bucket, _, prefix = out.removeprefix("s3://").partition("/")
    listed = s3_client.list_objects_v2(Bucket=bucket, Prefix=prefix + "/").get("Contents", [])
    names = [o["Key"][len(prefix) + 1 :] for o in listed]
    assert not [n for n in names if n.startswith(("_pairs.staging/", "_rejects/"))], names
    pairs = [n for n in names if n.startswith("pairs/")]
    assert pairs and all(n.endswith(".parquet") for n in pairs), pairs
    rows = pair_rows([storage.open_input(f"{out}/{n}") for n in pairs])
    with storage.open_input(f"{out}/rejects.parquet") as f:
        return rows, reject_rows(pq.read_table(f))


@pytest.fixture(scope="module")
def baseline(ray_cluster, sample_dir, tmp_path_factory):
    """The same config on the same clips, local, without a fault: its pair and reject rows."""
    from conla.data.prepare import prepare

    out = tmp_path_factory.mktemp("baseline")
    prepare(build(PrepareConfig, fault_config(dataset_section(sample_dir, "ssv2"), str(out))))
    return local_outputs(out)


def same_rejects(rejects: list[tuple], good: list[tuple]) -> bool:
    """The same rejects as the local run (a reason naming the clip's file names it in the bucket)."""
    return [(c, s) for c, s, _ in rejects] == [(c, s) for c, s, _ in good] and len(rejects) == len(good)


@pytest.mark.parametrize("task", ["MapBatches(decode_batch)", "Write"])
def test_a_killed_prepare_worker_with_data_in_a_bucket(
    ray_cluster, sample_dir, bucket, s3_client, baseline, task
):
    from conla.data.prepare import prepare

    out = f"{bucket}/prepared"
    cfg = build(PrepareConfig, fault_config(bucket_dataset(sample_dir, bucket), out))
    _, victim, after = kill_while_running(lambda: prepare(cfg), f"ray::{task}")
    print(f"killed {victim!r}; prepare finished {after:.1f} s later")
    pairs, rejects = bucket_outputs(s3_client, out)
    assert len(pairs) == 48 and pairs == baseline[0]  # every good clip's pairs, each once
    assert same_rejects(rejects, baseline[1])


def run_prepare(tmp_path, dataset: dict, out: str, endpoint: str, **env: str) -> subprocess.CompletedProcess:
    """``conla prepare`` as a user runs it: its own process and local Ray cluster, the store at
    ``endpoint``."""
    config = tmp_path / "prepare.yaml"
    config.write_text(yaml.safe_dump({**fault_config(dataset, out), "ray": {"num_cpus": 2}}))
    environ = {**os.environ, "AWS_ENDPOINT_URL": endpoint, "RAY_DATA_DISABLE_PROGRESS_BARS": "1", **env}
    return subprocess.run(
        [sys.executable, "-m", "conla.cli", "prepare", "-c", str(config)],
        cwd=tmp_path,
        env=environ,
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow
def test_a_store_refusing_half_the_requests_for_a_while(
    s3_server, sample_dir, bucket, s3_client, baseline, tmp_path
):
    dataset, out = bucket_dataset(sample_dir, bucket), f"{bucket}/prepared"
    with RefusingProxy(s3_server, share=0.5, seconds=8, trigger=".webm") as proxy:
        done = run_prepare(tmp_path, dataset, out, proxy.url)
    refused, passed = sum(proxy.refused.values()), sum(proxy.passed.values())
    print(f"refused {refused} of {refused + passed} requests: {dict(proxy.refused)}")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert proxy.refused[("HEAD", "video")] + proxy.refused[("GET", "video")] > 0 and refused >= 10
    pairs, rejects = bucket_outputs(s3_client, out)
    assert len(pairs) == 48 and pairs == baseline[0]
    assert same_rejects(rejects, baseline[1])  # no good clip rejected for the store's refusals
    summary = json.loads(storage.read_text(f"{out}/summary.json"))
    assert (summary["clips_kept"], summary["clips_rejected"]) == (12, 5)


@pytest.mark.slow
def test_a_store_that_keeps_refusing_fails_the_job_with_one_line(
    s3_server, sample_dir, bucket, s3_client, tmp_path
):
    dataset, out = bucket_dataset(sample_dir, bucket), f"{bucket}/prepared"
    with RefusingProxy(s3_server, share=1.0, seconds=3600, trigger=".webm") as proxy:
        done = run_prepare(tmp_path, dataset, out, proxy.url, CONLA_S3_MAX_ATTEMPTS="2")
    print(done.stderr[-2000:])
    assert done.returncode == 1, done.stdout[-3000:] + done.stderr[-3000:]
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("conla prepare: error: s3://") and "still refused after 2 attempts" in last, last
    assert "Traceback" not in done.stderr
    assert proxy.refused[("HEAD", "video")] + proxy.refused[("GET", "video")] > 0
    bucket_name, _, prefix = out.removeprefix("s3://").partition("/")
    left = [
        o["Key"] for o in s3_client.list_objects_v2(Bucket=bucket_name, Prefix=prefix).get("Contents", [])
    ]
    assert not [k for k in left if "/pairs/" in k or k.endswith("rejects.parquet")], left
