"""Stages 2 and 3 and ``conla evaluate`` with their data, inputs and outputs in a bucket of the real S3
server on 127.0.0.1 (tests/storage/conftest.py)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from conla import storage
from conla.config import ConfigError, build
from conla.eval.config import EvaluateConfig
from conla.eval.evaluate import run_evaluate
from conla.train.policy_config import Stage2Config, Stage3Config
from conla.train.policy_train import run_stage2, run_stage3
from tests.storage.bucket import keys, read_object, read_rows


def policy_config(cls, data_dir: str, out: str, tracking: dict, **sections):
    base = {
        "model": {"preset": "debug"},
        "optim": {"steps": 4, "batch_size": 8, "lr": 3e-3, "weight_decay": 0.0},
        "data": {"dir": data_dir, "val_fraction": 0.2},
        "deepspeed": {"zero_stage": 3},
        "scaling": {"num_workers": 1, "cpus_per_worker": 0.5},  # one Train worker: fewer processes
        "checkpoint": {"every": 4},
        "log": {"every": 2},
        "output": {"dir": out},
        "tracking": {"log_model": False, **tracking},
    }
    for key, value in sections.items():
        base[key] = {**base.get(key, {}), **value}
    return build(cls, base)


def save_debug_vlm(folder) -> None:
    """A Hugging Face LLaVA checkpoint folder of the debug shape (config.json + weights, no tokenizer)."""
    import torch
    from transformers import LlavaForConditionalGeneration

    from conla.models.policy import vlm_config

    torch.manual_seed(1)
    LlavaForConditionalGeneration(vlm_config("debug")).save_pretrained(str(folder))


@pytest.mark.slow
def test_stage2_and_stage3_train_from_a_bucket_and_write_into_it(
    ray_cluster, latents, bridge_prepared, bucket, s3_client, tmp_path, monkeypatch
):
    """Stage 2 from latents in the bucket, its VLM (model.pretrained) in the bucket too; stage 3 from
    Bridge pairs in the bucket, starting from stage 2's export there; checkpoints, exports,
    evaluations and MLflow artifacts in the bucket. The Train workers start as on a node without the
    driver's copies of model.pretrained and init.from: they copy them from the bucket themselves."""
    from mlflow.tracking import MlflowClient

    from conla.train import checkpoint

    removed = []
    real_trainer = checkpoint.torch_trainer

    def on_another_node(loop, loop_config, **options):
        for local in loop_config["fetched"]:
            shutil.rmtree(local)
            removed.append((local, loop_config["fetched"][local]))
        return real_trainer(loop, loop_config=loop_config, **options)

    monkeypatch.setattr(checkpoint, "torch_trainer", on_another_node)
    storage.upload_dir(latents, f"{bucket}/latents")
    storage.upload_dir(bridge_prepared, f"{bucket}/bridge")
    save_debug_vlm(tmp_path / "vlm")
    storage.upload_dir(tmp_path / "vlm", f"{bucket}/vlm")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    tracking = {"uri": uri, "experiment": "s3-policy", "artifact_location": f"{bucket}/mlflow"}

    cfg2 = policy_config(
        Stage2Config, f"{bucket}/latents", f"{bucket}/stage2", tracking, model={"pretrained": f"{bucket}/vlm"}
    )
    result2 = run_stage2(cfg2)
    assert (result2.output_dir, result2.export_dir) == (f"{bucket}/stage2", f"{bucket}/stage2/export")
    assert result2.step == 4 and result2.checkpoint.startswith(f"{bucket}/stage2/ray/")
    written = keys(s3_client, bucket, "stage2")
    assert {
        "stage2/export/policy.json",
        "stage2/result.json",
        "stage2/eval.json",
        "stage2/config.yaml",
    } <= set(written)
    assert any(k.startswith("stage2/ray/") and k.endswith("/state.json") for k in written)
    # The vocabulary came from the latents' summary.json in the bucket (the debug LAM's 8 codes).
    spec = json.loads(read_object(s3_client, f"{bucket}/stage2/export/policy.json"))["spec"]
    assert (spec["head"], spec["vocab"], spec["num_tokens"]) == ("latent", 8, 4)
    evaluation = json.loads(read_object(s3_client, f"{bucket}/stage2/eval.json"))
    assert evaluation["train"]["rows"] + evaluation["val"]["rows"] == len(
        read_rows(s3_client, bucket, "latents/latents")
    )
    client = MlflowClient(uri)
    run2 = client.get_run(result2.run.split()[2])
    assert run2.data.tags["conla.pretrained_uri"] == f"{bucket}/vlm"
    assert [uri for _, uri in removed] == [f"{bucket}/vlm"]
    assert (Path(removed[0][0]) / "config.json").is_file()  # the worker's own copy

    cfg3 = policy_config(
        Stage3Config,
        f"{bucket}/bridge",
        f"{bucket}/stage3",
        tracking,
        init={"from": f"{bucket}/stage2/export"},
    )
    result3 = run_stage3(cfg3)
    assert (result3.output_dir, result3.export_dir) == (f"{bucket}/stage3", f"{bucket}/stage3/export")
    written = keys(s3_client, bucket, "stage3")
    assert {"stage3/export/policy.json", "stage3/export/action_bins.json", "stage3/val_actions.png"} <= set(
        written
    )
    spec = json.loads(read_object(s3_client, f"{bucket}/stage3/export/policy.json"))["spec"]
    assert (spec["head"], spec["num_tokens"]) == ("action", 7)
    val = json.loads(read_object(s3_client, f"{bucket}/stage3/eval.json"))["val"]
    assert val["rows"] > 0 and val["l1"] >= 0
    run3 = client.get_run(result3.run.split()[2])
    assert run3.data.tags["conla.init_uri"] == f"{bucket}/stage2/export"
    assert [uri for _, uri in removed[1:]] == [f"{bucket}/stage2/export"]
    assert (Path(removed[1][0]) / "policy.json").is_file()
    logged = keys(s3_client, bucket, "mlflow")
    assert any(k.endswith("/artifacts/policy.json") for k in logged)
    assert any(k.endswith("/artifacts/action_bins.json") for k in logged)


def test_bad_policy_inputs_in_a_bucket_fail_before_work_naming_the_key_and_the_uri(bucket, tmp_path):
    tracking = {"enabled": False}
    out = str(tmp_path / "out")
    with pytest.raises(ConfigError, match=rf"^data\.dir: '{bucket}/none' holds no latents/"):
        run_stage2(policy_config(Stage2Config, f"{bucket}/none", out, tracking))
    storage.write_text(f"{bucket}/vlm/weights.txt", "no config.json here")
    with pytest.raises(ConfigError, match=rf"^model\.pretrained: '{bucket}/vlm' has no config\.json"):
        run_stage2(
            policy_config(
                Stage2Config, f"{bucket}/none", out, tracking, model={"pretrained": f"{bucket}/vlm"}
            )
        )
    with pytest.raises(ConfigError, match=rf"^data\.dir: '{bucket}/none' holds no pairs/"):
        run_stage3(policy_config(Stage3Config, f"{bucket}/none", out, tracking))
    assert not (tmp_path / "out").exists()


def test_evaluate_reads_pairs_motion_files_and_the_export_from_a_bucket_and_writes_into_it(
    ray_cluster, sample_dir, lam_export, bucket, s3_client, tmp_path
):
    """The SSv2 sample prepared from the bucket (its pairs' motion_path are URIs in the bucket),
    evaluated with a stage-1 export in the bucket; one clip's motion.json removed from the bucket
    leaves its pairs without a true motion, as a missing local file does."""
    from conla.data.config import PrepareConfig
    from conla.data.prepare import prepare

    storage.upload_dir(sample_dir / "ssv2", f"{bucket}/sample")
    storage.upload_dir(lam_export, f"{bucket}/lam")
    dataset = {
        "format": "ssv2",
        "root": f"{bucket}/sample/videos",
        "labels": f"{bucket}/sample/labels.json",
        "annotations": f"{bucket}/sample/train.json",
    }
    prepare(
        build(
            PrepareConfig,
            {
                "dataset": dataset,
                "pairs": {"size": 64, "per_clip": 4},
                "output": {"dir": f"{bucket}/prepared"},
                "tracking": {"enabled": False},
            },
        )
    )
    pairs = read_rows(s3_client, bucket, "prepared/pairs")
    assert len(pairs) == 48 and all(r["motion_path"].startswith(f"{bucket}/sample/videos/") for r in pairs)
    gone = sorted(r["motion_path"] for r in pairs)[0]
    s3_client.delete_object(Bucket=bucket.removeprefix("s3://"), Key=gone.split("/", 3)[3])
    without = sum(r["motion_path"] == gone for r in pairs)

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = build(
        EvaluateConfig,
        {
            "data": {"dir": f"{bucket}/prepared"},
            "init": {"from": f"{bucket}/lam"},
            "device": "cpu",
            "output": {"dir": f"{bucket}/eval"},
            "tracking": {"uri": uri, "artifact_location": f"{bucket}/mlflow"},
        },
    )
    result = run_evaluate(cfg)
    assert result.output_dir == f"{bucket}/eval" and f"{bucket}/eval/metrics.json" in result.files
    written = keys(s3_client, bucket, "eval")
    assert {"eval/metrics.json", "eval/report.md", "eval/config.yaml", "eval/transplant.png"} <= set(written)
    m = json.loads(read_object(s3_client, f"{bucket}/eval/metrics.json"))
    assert m["data"]["pairs"] == 48 and m["data"]["with_motion"] == 48 - without and without == 4
    assert m["reconstruction"]["locator"]["n"] == 48 - without
    assert m["reconstruction"]["locator"]["accuracy"] >= 0.9  # the motion files were read, from the bucket
    assert any(k.endswith("/artifacts/metrics.json") for k in keys(s3_client, bucket, "mlflow"))
