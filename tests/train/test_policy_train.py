"""Stages 2 and 3: the tiny policy trained with Ray Train + DeepSpeed ZeRO-3 on 2 CPU workers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conla.config import ConfigError, build
from conla.models.policy import ConLAPolicy
from conla.train.policy_config import Stage2Config, Stage3Config
from conla.train.policy_train import run_stage2, run_stage3


def stage_config(cls, data_dir, out, uri, **sections):
    base = {
        "model": {"preset": "debug"},
        "optim": {"steps": 30, "batch_size": 8, "lr": 3e-3, "weight_decay": 0.0},
        "data": {"dir": str(data_dir), "val_fraction": 0.2},
        "deepspeed": {"zero_stage": 3},
        "scaling": {"num_workers": 2, "cpus_per_worker": 0.5},
        "checkpoint": {"every": 30},
        "log": {"every": 5},
        "output": {"dir": str(out)},
        "tracking": {"uri": uri},
    }
    for key, value in sections.items():
        base[key] = {**base.get(key, {}), **value}
    return build(cls, base)


def metric_history(uri: str, run_name: str, key: str) -> list[float]:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    (run,) = client.search_runs(
        [client.get_experiment_by_name("conla").experiment_id], f"attributes.run_name = '{run_name}'"
    )
    return [m.value for m in sorted(client.get_metric_history(run.info.run_id, key), key=lambda m: m.step)]


@pytest.fixture(scope="module")
def stage2(ray_cluster, latents, tmp_path_factory):
    out = tmp_path_factory.mktemp("stage2")
    uri = f"sqlite:///{out / 'mlflow.db'}"
    cfg = stage_config(Stage2Config, latents, out / "run", uri, optim={"steps": 60}, checkpoint={"every": 60})
    return cfg, run_stage2(cfg), uri


def majority_token_accuracy(latents_dir) -> float:
    """The token accuracy of always predicting each position's most common latent token."""
    import pyarrow.parquet as pq

    tokens = np.array(
        [
            r
            for f in sorted((latents_dir / "latents").glob("*.parquet"))
            for r in pq.read_table(f).column("latent").to_pylist()
        ]
    )
    return float(np.mean([np.bincount(tokens[:, j]).max() / len(tokens) for j in range(tokens.shape[1])]))


def test_stage2_zero3_lowers_the_latent_cross_entropy(stage2, latents):
    cfg, result, uri = stage2
    ce = metric_history(uri, "stage2-run", "loss/ce")
    assert len(ce) == 12  # every 5 of 60 steps
    # Each logged value is one batch's, and which rows a rank gets varies between runs (the streaming
    # split): compare the first three logged values with the last three, not two single batches. On a
    # loaded machine the rows differ and the ratio was 0.77 once (2.10 -> 1.61), so 0.8: a policy that
    # does not learn stays near the first values (and fails the accuracy check below too).
    assert np.mean(ce[-3:]) < 0.8 * np.mean(ce[:3]), ce
    assert result.step == 60
    # Greedy (autoregressive, the default) decoding of the export, not the teacher-forced accuracy,
    # beats predicting each position's most common token (the random LAM's labels use all 8 codes).
    assert result.evaluation["train"]["token_accuracy"] > majority_token_accuracy(latents) + 0.05
    spec = json.loads((result.export_dir / "policy.json").read_text())["spec"]
    assert spec["decoding"] == result.decoding == "autoregressive"
    # The checkpoint was written by ZeRO-3 (partitioned shards from both ranks).
    shards = sorted(p.name for p in (result.output_dir / "ray").rglob("zero_pp_rank_*_model_states.pt"))
    assert len(shards) >= 2


def test_stage2_trains_the_language_model_and_not_the_vision_tower(stage2):
    cfg, result, _ = stage2
    torch.manual_seed(cfg.model.seed)
    initial = ConLAPolicy.build("debug")
    trained = ConLAPolicy.from_pretrained(result.export_dir)
    before, after = initial.state_dict(), trained.state_dict()
    vision = [k for k in before if k.startswith("vlm.model.vision_tower.")]
    language = [k for k in before if k.startswith("vlm.model.language_model.")]
    assert vision and language
    assert all(torch.equal(before[k], after[k]) for k in vision)
    changed = [k for k in language if not torch.equal(before[k], after[k])]
    assert len(changed) > 0.9 * len(language)


def test_stage3_fits_bins_and_predicts_actions_from_a_stage2_export(stage2, bridge_prepared, tmp_path):
    _, result2, uri = stage2
    cfg = stage_config(
        Stage3Config,
        bridge_prepared,
        tmp_path / "run",
        uri,
        init={"from": str(result2.export_dir)},
        optim={"steps": 20},
        data={"shift": 2},
    )
    result = run_stage3(cfg)
    policy = ConLAPolicy.from_pretrained(result.export_dir)
    assert policy.spec.head == "action" and policy.spec.num_tokens == 7 and policy.spec.vocab == 256
    frame = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    action = policy.predict_action(frame, "move the block to the left")
    assert action.shape == (7,) and np.isfinite(action).all()
    assert (action >= policy.bins.low).all() and (action <= policy.bins.high).all()
    val = result.evaluation["val"]
    assert val["rows"] > 0 and 0.0 <= val["token_accuracy"] <= 1.0 and np.isfinite(val["l1"])
    assert json.loads((result.export_dir / "policy.json").read_text())["info"]["init"] == str(
        result2.export_dir
    )
    assert (result.output_dir / "val_actions.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_data_shift_moves_each_training_frame_by_its_own_offset():
    # The augmentation the behaviour-cloning reference trains with, for stages 2 and 3: each frame of
    # the batch at the vision tower's input, moved by up to data.shift pixels, edge-padded.
    from types import SimpleNamespace

    import torch.nn.functional as F

    from conla.train.policy_train import PolicyStep

    torch.manual_seed(0)
    policy = ConLAPolicy.build("debug")
    rng = np.random.default_rng(0)
    batch = {
        "frame": rng.integers(0, 256, (8, 64, 64, 3), dtype=np.uint8),
        "instruction": ["pick up the cube"] * 8,
        "target": np.zeros((8, 7), dtype=np.int64),
    }
    pixels = {}
    for shift in (0, 3):
        cfg = build(Stage3Config, {"model": {"preset": "debug"}, "data": {"dir": "unused", "shift": shift}})
        step = PolicyStep(cfg, None, None, 256, 7)
        step.rank = 0
        step.start(SimpleNamespace(module=policy), {})
        pixels[shift] = step.prepare(batch, "cpu")[0]["pixel_values"]
    plain, moved = pixels[0], pixels[3]
    padded = F.pad(plain, (3,) * 4, mode="replicate")
    size = plain.shape[-1]
    offsets = []
    for i in range(len(plain)):
        found = [
            (dx, dy)
            for dy in range(7)
            for dx in range(7)
            if torch.equal(padded[i, :, dy : dy + size, dx : dx + size], moved[i])
        ]
        assert found, f"frame {i} is not its own frame moved by at most 3 pixels"
        offsets.append(found[0])
    assert len(set(offsets)) > 1  # each frame its own offset
    with pytest.raises(ConfigError, match="data.shift: pixels, must be >= 0"):
        build(Stage3Config, {"data": {"shift": -1}})


@pytest.mark.parametrize(
    "change, message",
    [
        ({"data": {"dir": "/nonexistent"}}, "holds no latents/"),
        ({"init": {"from": "/nonexistent"}}, "no policy.json"),
        ({"data": {"val_fraction": 0.99}}, "val_fraction"),
        ({"model": {"pretrained": "/nonexistent"}}, "config.json"),
        ({"optim": {"batch_size": 4000}}, "fewer than one micro-batch"),
    ],
)
def test_bad_stage2_inputs_fail_before_ray_work(latents, tmp_path, change, message):
    cfg = stage_config(Stage2Config, latents, tmp_path / "run", f"sqlite:///{tmp_path / 'db'}", **change)
    with pytest.raises(ConfigError, match=message):
        run_stage2(cfg)


def test_stage3_refuses_data_without_actions_and_a_stage1_export(prepared, latents, tmp_path):
    uri = f"sqlite:///{tmp_path / 'db'}"
    with pytest.raises(ConfigError, match="no robot actions"):
        run_stage3(stage_config(Stage3Config, prepared, tmp_path / "a", uri))
    from conla.models.io import LAM_KIND, save_export
    from conla.models.lam import LatentActionModel, lam_config

    lam_export = tmp_path / "lam"
    save_export(
        lam_export, LAM_KIND, lam_config("debug"), LatentActionModel(lam_config("debug")).state_dict()
    )
    with pytest.raises(ConfigError, match="stage-1 latent action model export"):
        run_stage3(stage_config(Stage3Config, prepared, tmp_path / "b", uri, init={"from": str(lam_export)}))


def test_rerunning_stage2_resumes_from_its_checkpoint_in_the_same_mlflow_run(stage2):
    """Last in this module: it trains the module's stage-2 run on to step 70."""
    import dataclasses

    from mlflow.tracking import MlflowClient

    cfg, first, uri = stage2
    more = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, steps=70))
    result = run_stage2(more)
    assert result.step == 70
    client = MlflowClient(uri)
    runs = client.search_runs(
        [client.get_experiment_by_name("conla").experiment_id], "attributes.run_name = 'stage2-run'"
    )
    assert len(runs) == 1
    steps = [m.step for m in client.get_metric_history(runs[0].info.run_id, "loss/ce")]
    assert sorted(steps) == list(range(5, 75, 5))  # 65 and 70 added; nothing re-logged


def test_a_non_finite_loss_stops_training_and_keeps_the_last_checkpoint(latents, tmp_path):
    """lr 1e30 overflows the weights within a few steps: the guard stops before the optimizer step.
    (With the parallel decoding, so that it also runs in the real worker loop.)"""
    from conla.train.guards import TrainingStopped, last_checkpoint

    uri = f"sqlite:///{tmp_path / 'db'}"
    cfg = stage_config(
        Stage2Config,
        latents,
        tmp_path / "run",
        uri,
        optim={"steps": 40, "lr": 1e30},
        checkpoint={"every": 1},
        deepspeed={"zero_stage": 2},
        policy={"decoding": "parallel"},
    )
    with pytest.raises(TrainingStopped, match=r"stage 2 stopped: non-finite loss at step (\d+)") as info:
        run_stage2(cfg)
    import re

    bad_step = int(re.search(r"non-finite loss at step (\d+)", str(info.value)).group(1))
    kept = last_checkpoint(tmp_path / "run")
    assert kept is not None and f"checkpoint is step {kept[0]}" in str(info.value)
    assert kept[0] == bad_step - 1  # every step checkpoints: the one before the bad step is kept


# ----------------------------------------------------------------------------- decoding (no Ray)


@pytest.mark.parametrize("cls", [Stage2Config, Stage3Config])
def test_a_bad_policy_decoding_fails_at_config_time(cls):
    assert build(cls, {}).policy.decoding == "autoregressive"  # LAPA's, the default
    assert build(cls, {"policy": {"decoding": "parallel"}}).policy.decoding == "parallel"
    with pytest.raises(ConfigError, match=r"policy\.decoding: must be one of 'autoregressive', 'parallel'"):
        build(cls, {"policy": {"decoding": "paralel"}})
    with pytest.raises(ConfigError, match="unknown key 'policy.decode'"):
        build(cls, {"policy": {"decode": "parallel"}})


@pytest.mark.parametrize("export_decoding", ["autoregressive", "parallel"])
@pytest.mark.parametrize("decoding", ["autoregressive", "parallel"])
def test_stage3_from_a_stage2_export_decodes_as_the_stage3_config_says(export_decoding, decoding, tmp_path):
    from conla.models.actions import ActionBins
    from conla.train.policy_train import make_policy

    torch.manual_seed(0)
    stage2 = ConLAPolicy.build("debug", decoding=export_decoding)
    stage2.save_pretrained(tmp_path / "stage2")
    rng = np.random.default_rng(0)
    bins = ActionBins.fit(np.column_stack([rng.normal(size=(50, 6)), rng.random(50) > 0.5]))
    cfg = build(Stage3Config, {"model": {"preset": "debug"}, "policy": {"decoding": decoding}})
    policy = make_policy(cfg, str(tmp_path / "stage2"), bins.edges.tolist(), 256, 7)
    assert policy.spec.decoding == decoding and policy.spec.head == "action"
    assert bool(policy.feedback_modules()) == (decoding == "autoregressive")
    if decoding == export_decoding == "autoregressive":  # the learned start embedding carries over
        assert torch.equal(policy.start_embedding.weight, stage2.start_embedding.weight)
    # The same on every worker: a second build is identical.
    again = make_policy(cfg, str(tmp_path / "stage2"), bins.edges.tolist(), 256, 7)
    for key, value in policy.state_dict().items():
        assert torch.equal(value, again.state_dict()[key]), key


def test_the_policy_fit_tool_memorises_a_few_rows_in_a_plain_loop(bridge_prepared):
    # tools/policy_fit.py tells a policy that learns only the marginal from a pipeline that feeds it
    # wrong: on a handful of rows the same model and loss, outside Ray and DeepSpeed, must fit them.
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "tools" / "policy_fit.py"
    spec = importlib.util.spec_from_file_location("policy_fit", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    result = tool.main([str(bridge_prepared), "--rows", "16", "--steps", "60", "--bins", "16"])
    assert result["step"] == 60
    assert result["teacher_forced_accuracy"] > result["majority"] + 0.15
    # Its own greedy decoding beats the median on the rows it memorised, with more than one action.
    assert result["greedy_l1"] < result["median_l1"] and 2 <= result["distinct_actions"] <= 16
    # Where the action slots look: shares of attention, the uniform one that of the image tokens.
    assert 0.0 < result["image_attention"] < 1.0 and 0.0 < result["uniform_image_attention"] < 1.0
    # The MLP head on the frozen tower's features fits the same rows too.
    probe = tool.main(
        [str(bridge_prepared), "--rows", "16", "--steps", "60", "--bins", "16", "--probe", "--standardize"]
    )
    assert probe["greedy_l1"] < probe["median_l1"] and probe["token_accuracy"] > result["majority"]
    # Holding out clips as stage 3 does scores the probe on rows it never trained on as well.
    split = tool.main([str(bridge_prepared), "--steps", "20", "--bins", "16", "--probe", "--held-out", "0.5"])
    assert split["held_out"]["median_l1"] > 0 and split["held_out"]["distinct_actions"] >= 1
    with pytest.raises(SystemExit, match="holds no pairs"):
        tool.main([str(bridge_prepared / "nowhere")])
