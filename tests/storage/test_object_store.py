"""The jobs with their data in an object store: a real S3 server on 127.0.0.1 (moto's standalone
server, tests/storage/conftest.py), reached over HTTP by pyarrow (the data, Ray Train's storage) and
boto3 (MLflow's artifacts, the test's own look at the bucket)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conla import storage
from conla.config import ConfigError, build, load_config
from conla.data.config import PrepareConfig
from conla.data.sample import dataset_section
from tests.storage.bucket import keys, read_object

REPO = Path(__file__).resolve().parents[2]


def prepare_config(dataset: dict, out: str, tracking: dict) -> PrepareConfig:
    return build(
        PrepareConfig,
        {
            "dataset": dataset,
            "pairs": {"size": 32, "per_clip": 2},
            "decode": {"workers": 2, "clips_per_task": 2},
            "output": {"dir": out},
            "tracking": tracking,
        },
    )


def test_storage_joins_and_lists_like_a_folder(bucket, tmp_path):
    assert storage.join(bucket + "/", "a", "/b.json") == f"{bucket}/a/b.json"
    assert storage.join(str(tmp_path), "a") == str(tmp_path / "a")
    storage.write_text(storage.join(bucket, "run", "x.json"), "{}")
    storage.write_bytes(storage.join(bucket, "run", "sub", "y.bin"), b"\x00\x01")
    assert storage.is_dir(storage.join(bucket, "run")) and not storage.exists(storage.join(bucket, "none"))
    assert storage.list_names(storage.join(bucket, "run")) == ["sub", "x.json"]
    assert storage.list_files(storage.join(bucket, "run"), ".json") == [f"{bucket}/run/x.json"]
    local = storage.local_copy(storage.join(bucket, "run"))
    assert (local / "sub" / "y.bin").read_bytes() == b"\x00\x01"
    with pytest.raises(FileNotFoundError):
        storage.read_bytes(storage.join(bucket, "run", "gone.json"))


@pytest.mark.parametrize(
    "overrides, key, words",
    [
        ({"dataset.root": "ftp://host/videos"}, "dataset.root", "ftp://"),
        ({"output.dir": "hdfs://nn/out"}, "output.dir", "hdfs://"),
        ({"dataset.annotations": "s3://b/train.json"}, "dataset.annotations", "AWS_ACCESS_KEY_ID"),
        ({"output.dir": "gs://b/out"}, "output.dir", "GOOGLE_APPLICATION_CREDENTIALS"),
        (
            {"tracking.artifact_location": "s3://b/mlflow"},
            "tracking.artifact_location",
            "AWS_SECRET_ACCESS_KEY",
        ),
    ],
)
def test_unknown_schemes_and_missing_credentials_fail_before_work(
    overrides, key, words, sample_dir, tmp_path, monkeypatch
):
    from conla.data.prepare import prepare

    for name in list(storage._S3_ENV) + [
        ("GOOGLE_APPLICATION_CREDENTIALS",),
        ("AWS_SHARED_CREDENTIALS_FILE",),
    ]:
        for var in name:
            monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.aws/credentials, no gcloud credentials
    args = [f"{k}={v}" for k, v in dataset_section(sample_dir, "ssv2").items()]
    args += [f"output.dir={tmp_path / 'out'}", "tracking.enabled=false"]
    cfg = load_config(PrepareConfig, None, [f"dataset.{a}" for a in args[:4]] + args[4:])
    for k, v in overrides.items():
        section, field = k.split(".")
        setattr(getattr(cfg, section), field, v)
    with pytest.raises(ConfigError) as err:
        prepare(cfg)
    assert str(err.value).startswith(f"{key}:") and words in str(err.value)
    assert not (tmp_path / "out").exists()  # nothing was started


def test_prepare_reads_clips_from_a_bucket_and_writes_pairs_to_it(
    ray_cluster, sample_dir, bucket, s3_client, tmp_path
):
    """The SSv2 sample (with its corrupt entries: an empty object, a truncated one, a missing one,
    ...) in a bucket; pairs, rejects and the small files in the bucket; MLflow's artifacts too."""
    from mlflow.tracking import MlflowClient

    from conla.data.prepare import prepare

    storage.upload_dir(sample_dir / "ssv2", f"{bucket}/sample/ssv2")
    root = sample_dir / "ssv2"
    corrupt = json.loads((root / "corrupt.json").read_text())
    good = {e["id"] for e in json.loads((root / "train.json").read_text())} - set(corrupt)
    dataset = {
        "format": "ssv2",
        "root": f"{bucket}/sample/ssv2/videos",
        "labels": f"{bucket}/sample/ssv2/labels.json",
        "annotations": f"{bucket}/sample/ssv2/train.json",
    }
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    tracking = {"uri": uri, "experiment": "s3-prepare", "artifact_location": f"{bucket}/mlflow"}
    result = prepare(prepare_config(dataset, f"{bucket}/prepared", tracking))
    assert result.output_dir == f"{bucket}/prepared"

    written = keys(s3_client, bucket, "prepared")
    assert {"prepared/summary.json", "prepared/classes.json", "prepared/rejects.parquet"} <= set(written)
    assert "prepared/config.yaml" in written and not any(k.startswith("prepared/_rejects") for k in written)
    pair_files = [k for k in written if k.startswith("prepared/pairs/") and k.endswith(".parquet")]
    pairs = [
        r
        for k in pair_files
        for r in pq.read_table(io.BytesIO(read_object(s3_client, f"{bucket}/{k}"))).to_pylist()
    ]
    assert {r["clip_id"] for r in pairs} == good and len(pairs) == 2 * len(good)
    assert all(r["source"].startswith(f"{bucket}/sample/ssv2/videos/") for r in pairs)

    rejects = pq.read_table(
        io.BytesIO(read_object(s3_client, f"{bucket}/prepared/rejects.parquet"))
    ).to_pylist()
    reasons = {corrupt[r["clip_id"]]: r["reason"] for r in rejects}
    assert set(reasons) == set(corrupt.values()) and len(rejects) == len(corrupt)
    assert reasons["missing"] == "video file not found"
    assert "0 bytes" in reasons["empty"]
    assert reasons["truncated"]  # a truncated object: rejected with the decoders' reason, the rest kept
    assert (
        f"{bucket}/sample/ssv2/videos/" in reasons["not_video"] and "conla-spill" not in reasons["not_video"]
    )
    print(json.dumps(reasons, indent=1))
    summary = json.loads(read_object(s3_client, f"{bucket}/prepared/summary.json"))
    assert (summary["clips_kept"], summary["clips_rejected"]) == (len(good), len(corrupt))

    client = MlflowClient(uri)
    run_id = result.run.split()[2]
    artifacts = {a.path for a in client.list_artifacts(run_id)}
    assert {"summary.json", "classes.json", "config.yaml"} <= artifacts
    assert any(k.endswith(f"{run_id}/artifacts/summary.json") for k in keys(s3_client, bucket, "mlflow"))


def test_an_object_gone_after_listing_is_a_decode_reason(bucket):
    from conla.config import build
    from conla.data.config import DecodeConfig, PairsConfig
    from conla.data.pairs import clip_to_pairs
    from conla.data.video import DecodeError

    clip = {"path": f"{bucket}/videos/gone.webm", "kind": "video", "clip_id": "gone"}
    with pytest.raises(DecodeError, match="object not found"):
        clip_to_pairs(clip, "ssv2", build(PairsConfig, {"size": 32}), build(DecodeConfig, {}))


@pytest.mark.slow
def test_stage1_trains_from_a_bucket_resumes_from_its_checkpoints_and_labels_latents_into_it(
    ray_cluster, prepared, bucket, s3_client, tmp_path
):
    """Stage 1 reads the pairs from the bucket, keeps Ray Train's checkpoints there and resumes
    from them; label-latents reads the export from the bucket and writes the latents to it."""
    from mlflow.tracking import MlflowClient

    from conla.train.latents import LabelLatentsConfig, label_latents
    from conla.train.stage1 import Stage1Config, run_stage1

    storage.upload_dir(prepared, f"{bucket}/prepared")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"

    def stage1(steps: int):
        return load_config(
            Stage1Config,
            REPO / "configs" / "local" / "stage1.yaml",
            [
                f"data.dir={bucket}/prepared",
                f"output.dir={bucket}/stage1",
                f"tracking.uri={uri}",
                "tracking.experiment=s3-stage1",
                f"tracking.artifact_location={bucket}/mlflow",
                "tracking.log_model=false",
                "scaling.num_workers=1",  # one real Train worker: checkpoints and resume, fewer processes
                f"optim.steps={steps}",
                "checkpoint.every=4",
                "log.every=2",
                "log.images_every=0",
                "loss.warmup_steps=2",
            ],
        )

    first = run_stage1(stage1(4))
    assert first.step == 4 and first.checkpoint.startswith(f"{bucket}/stage1/ray/")
    assert (first.output_dir, first.export_dir) == (f"{bucket}/stage1", f"{bucket}/stage1/export")

    def checkpoint_steps() -> list[int]:
        states = [k for k in keys(s3_client, bucket, "stage1/ray") if k.endswith("/state.json")]
        return sorted(json.loads(read_object(s3_client, f"{bucket}/{k}"))["step"] for k in states)

    assert checkpoint_steps() == [4]
    assert "stage1/export/export.json" in keys(s3_client, bucket, "stage1/export")
    result = json.loads(read_object(s3_client, f"{bucket}/stage1/result.json"))
    assert result["export"] == f"{bucket}/stage1/export" and result["checkpoint"] == first.checkpoint

    again = run_stage1(stage1(8))  # same output.dir: resumes at step 4 from the bucket
    assert again.step == 8 and again.run.split()[2] == first.run.split()[2]
    assert checkpoint_steps() == [4, 8]
    client = MlflowClient(uri)
    steps = [m.step for m in client.get_metric_history(again.run.split()[2], "loss/mse")]
    assert steps == sorted(set(steps)) and min(s for s in steps if s > 4) == 6  # not trained again from 0

    cfg = build(
        LabelLatentsConfig,
        {
            "data": {"dir": f"{bucket}/prepared"},
            "init": {"from": f"{bucket}/stage1/export"},
            "inference": {"batch_size": 8, "workers": 1, "cpus_per_worker": 0.5},
            "output": {"dir": f"{bucket}/latents"},
            "tracking": {"uri": uri, "experiment": "s3-stage1"},
        },
    )
    labeled = label_latents(cfg)
    assert labeled["output_dir"] == f"{bucket}/latents"
    files = [k for k in keys(s3_client, bucket, "latents/latents") if k.endswith(".parquet")]
    latents = [pq.read_table(io.BytesIO(read_object(s3_client, f"{bucket}/{k}"))) for k in files]
    total = sum(t.num_rows for t in latents)
    assert total == pq.read_table(prepared / "pairs").num_rows == labeled["pairs"]
    assert all(len(v) == 4 for t in latents for v in t.column("latent").to_pylist())
    assert "latents/summary.json" in keys(s3_client, bucket, "latents")
    # MLflow's artifacts of both runs are in the bucket.
    logged = keys(s3_client, bucket, "mlflow")
    assert any(k.endswith("/artifacts/export.json") for k in logged)
    assert any(k.endswith("/artifacts/summary.json") for k in logged)


def test_a_manifest_in_a_bucket_with_segments_of_long_videos(
    ray_cluster, sample_dir, bucket, s3_client, tmp_path
):
    """dataset.manifest in the bucket, its relative paths resolved in the bucket too; a segment past
    its video's end is a reject row with the reason, the other segments are kept."""
    from conla.data.prepare import prepare

    storage.upload_dir(sample_dir / "manifest", f"{bucket}/manifest")
    rows = (sample_dir / "manifest" / "clips.csv").read_text().splitlines()[1:]
    bad = json.loads((sample_dir / "manifest" / "corrupt.json").read_text())
    dataset = {"format": "manifest", "manifest": f"{bucket}/manifest/clips.csv"}
    result = prepare(prepare_config(dataset, str(tmp_path / "out"), {"enabled": False}))
    out = Path(result.output_dir)
    pairs = pq.read_table(out / "pairs", columns=["clip_id", "source"]).to_pylist()
    assert all(r["source"].startswith(f"{bucket}/manifest/videos/long") for r in pairs)
    assert len({r["clip_id"] for r in pairs}) == len(rows) - len(bad)
    rejects = pq.read_table(out / "rejects.parquet").to_pylist()
    assert len(rejects) == len(bad)
    assert any("ends after the video" in r["reason"] for r in rejects)


def test_s3_requests_are_retried_and_the_strategy_reaches_ray_tasks(monkeypatch):
    """pyarrow drops an S3 filesystem's retry strategy when it is pickled (to a Ray task); ours keeps
    the number of attempts, from CONLA_S3_MAX_ATTEMPTS (default 10), and refuses a bad value by name."""
    import pickle

    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")
    monkeypatch.delenv("CONLA_S3_MAX_ATTEMPTS", raising=False)
    fs, _ = storage.resolve("s3://bucket/key")
    assert fs._max_attempts == storage.S3_MAX_ATTEMPTS == 10
    monkeypatch.setenv("CONLA_S3_MAX_ATTEMPTS", "4")
    copy = pickle.loads(pickle.dumps(storage.resolve("s3://bucket/key")[0]))
    assert copy._max_attempts == 4 and copy.type_name == "s3"
    monkeypatch.setenv("CONLA_S3_MAX_ATTEMPTS", "many")
    with pytest.raises(ConfigError, match="^CONLA_S3_MAX_ATTEMPTS: expected a whole number >= 1, got 'many'"):
        storage.resolve("s3://bucket/key")


def test_a_file_written_whole_leaves_no_partial_file(tmp_path):
    target = tmp_path / "rejects" / "a.parquet"
    storage.write_whole(str(target), b"first")
    storage.write_whole(str(target), b"second")
    assert target.read_bytes() == b"second" and [p.name for p in target.parent.iterdir()] == ["a.parquet"]


def _node_copy(uri: str, local: str) -> list[str]:
    return sorted(p.name for p in storage.node_copy(uri, local).iterdir())


def test_workers_of_a_node_without_the_drivers_copy_make_one_whole_copy(bucket, tmp_path):
    """``storage.node_copy``, what a Train worker runs for init.from / model.pretrained: on a node that
    lacks the driver's copy, four processes at once download it to that path once, and nothing
    half-written is left beside it; where the copy exists it is used as it is."""
    from concurrent.futures import ProcessPoolExecutor

    source = tmp_path / "export"
    source.mkdir()
    for i in range(5):
        (source / f"part{i}.bin").write_bytes(bytes([i]) * 200_000)
    storage.upload_dir(source, f"{bucket}/export")
    local = tmp_path / "node" / "cache" / "export"
    with ProcessPoolExecutor(4) as pool:
        listings = list(pool.map(_node_copy, [f"{bucket}/export"] * 4, [str(local)] * 4))
    assert listings == [[f"part{i}.bin" for i in range(5)]] * 4
    assert all((local / f"part{i}.bin").read_bytes() == bytes([i]) * 200_000 for i in range(5))
    assert sorted(p.name for p in local.parent.iterdir()) == ["export", "export.lock"]
    # Present already: not downloaded again (the URI is not even looked at).
    assert storage.node_copy(f"{bucket}/gone", local) == local
