"""Stage 1 through Ray Train + DeepSpeed ZeRO-2 with 2 real workers on CPU: the loss falls, checkpoints
are written, a second run with the same name resumes at the saved step, and the export loads alone."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conla.config import ConfigError, load_config
from conla.models.io import LAM_KIND, load_lam, read_export, save_export
from conla.train.config import Stage1Config
from conla.train.data import class_aware_draw
from conla.train.ds_config import build_deepspeed_config, stage_deepspeed_config
from conla.train.loop import extensions_dir, stale_build_lock

REPO = Path(__file__).resolve().parents[2]


def load_tool(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_deepspeed_config_from_the_typed_config():
    cfg = load_config(Stage1Config, REPO / "configs" / "local" / "stage1.yaml")
    ds = stage_deepspeed_config(cfg)
    assert ds["train_batch_size"] == 16 and ds["train_micro_batch_size_per_gpu"] == 8
    assert ds["gradient_accumulation_steps"] == 1 and ds["zero_optimization"]["stage"] == 2
    assert ds["optimizer"]["params"]["torch_adam"] is True and "bf16" not in ds
    assert ds["optimizer"]["params"]["fused"] is True  # torch's fused CPU AdamW: a quarter of the time
    gpu = build_deepspeed_config(
        batch_size=96,
        micro_batch_size=12,
        world_size=4,
        lr=1e-4,
        weight_decay=0.0,
        betas=[0.9, 0.99],
        grad_clip=1.0,
        zero_stage=3,
        offload_optimizer=False,
        precision="auto",
        use_gpu=True,
    )
    assert gpu["gradient_accumulation_steps"] == 2 and gpu["bf16"] == {"enabled": True}
    assert gpu["optimizer"]["params"]["torch_adam"] is False and "fused" not in gpu["optimizer"]["params"]
    one = stage_deepspeed_config(cfg, world_size=1)  # nothing to partition across one fp32 rank
    assert one["zero_optimization"]["stage"] == 0 and one["gradient_accumulation_steps"] == 2


@pytest.mark.parametrize("warmup", [0, 2])
def test_a_cosine_schedule_decays_the_lr_to_zero_at_the_last_step(warmup):
    from deepspeed.runtime import lr_schedules

    cfg = load_config(
        Stage1Config,
        REPO / "configs" / "local" / "stage1.yaml",
        ["optim.steps=10", "optim.lr=0.01", f"optim.lr_warmup_steps={warmup}", "optim.lr_schedule=cosine"],
    )
    scheduler = stage_deepspeed_config(cfg)["scheduler"]
    # the scheduler DeepSpeed's engine builds from this entry, stepped once per optimizer step
    optimizer = torch.optim.AdamW(torch.nn.Linear(2, 1).parameters(), lr=cfg.optim.lr)
    schedule = getattr(lr_schedules, scheduler["type"])(optimizer, **scheduler["params"])
    lrs = []
    for _ in range(cfg.optim.steps):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        schedule.step()
    lrs.append(optimizer.param_groups[0]["lr"])
    peak = max(range(len(lrs)), key=lambda i: (lrs[i], i))  # the last step at the full lr
    assert 0.0095 < lrs[peak] <= 0.01 + 1e-12 and peak <= warmup + 2  # about the full lr after the warm-up
    assert (np.diff(lrs[: peak + 1]) >= 0).all()  # up (or flat) to the full lr
    assert (np.diff(lrs[peak:]) < 0).all()  # then down at every step
    assert lrs[-1] == pytest.approx(0.0, abs=1e-9)  # to 0 after the last one


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["optim.lr_schedule=cosine", "optim.lr_warmup_steps=300", "optim.steps=300"], "shorten the warm-up"),
        (["optim.lr_schedule=linear"], "lr_schedule"),
        (["optim.batch_size=15"], "must be a multiple of micro_batch_size x num_workers"),
        (["data.classes_per_batch=3"], "must divide the micro-batch"),
        (["preset=lapaa"], "unknown preset 'lapaa'"),
        (["model.preset=huge"], "model.preset: must be one of 'paper', 'mid', 'debug'"),
        # 64 codes used evenly have a share of 0.0156 each: under the default 0.03 all would be re-drawn.
        (
            ["model.codebook_size=64"],
            r"model.dead_code_threshold: 0.03 is at or above .* set it below, e.g. model.dead_code_threshold=0.00375",
        ),
    ],
)
def test_bad_stage1_configs_fail_before_work(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(Stage1Config, REPO / "configs" / "local" / "stage1.yaml", overrides)


def test_deepspeed_ops_are_built_in_one_folder_per_python_environment():
    assert extensions_dir("/srv/a/.venv") == extensions_dir("/srv/a/.venv")
    assert extensions_dir("/srv/a/.venv") != extensions_dir("/tmp/clone/.venv")


def test_a_stale_deepspeed_build_lock_is_named_before_a_worker_waits_on_it(tmp_path):
    assert stale_build_lock(str(tmp_path)) is None  # no lock: nothing to say
    lock = tmp_path / "deepspeed_shm_comm" / "lock"
    lock.parent.mkdir()
    lock.touch()
    assert stale_build_lock(str(tmp_path)) is None  # a build may be running
    old = time.time() - 3600
    os.utime(lock, (old, old))
    assert stale_build_lock(str(tmp_path)).startswith(f"warning: {lock} is 60 min old")


def one_rank_script(script: str, cwd: Path, *args: str) -> dict:
    """Run ``script`` in a new Python process (the one-rank process group it starts stays there) and
    return the JSON of its last line."""
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", script, *args],
        cwd=cwd,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=540,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


ONE_RANK_STEPS = """
import json, sys, types, torch
from benchmarks.gpu_stage1 import stage1_loop

def trained(allreduce, deepspeed_clip):
    torch.manual_seed(0)
    loop = stage1_loop("debug", 4, "cpu", True)
    engine = loop.engine
    skipped = not engine.enable_backward_allreduce
    foreach = engine.clip_fp32_gradients != types.MethodType(type(engine).clip_fp32_gradients, engine)
    engine.enable_backward_allreduce = allreduce
    if deepspeed_clip:
        engine.clip_fp32_gradients = types.MethodType(type(engine).clip_fp32_gradients, engine)
    engine._config.gradient_clipping = 1e-3  # far below these gradients' norm: every step is clipped
    loop.run(1)  # the first step also initialises the codebook from the batch
    start = [p.detach().clone() for p in engine.module.parameters()]
    loop.run(3)
    norm = engine.get_global_grad_norm()
    after = [p.detach().clone() for p in engine.module.parameters()]
    return skipped, foreach, None if norm is None else float(norm), start, after

skipped, foreach, norm, start, default = trained(False, False)
_, _, _, _, reduced = trained(True, False)
_, _, ds_norm, _, deepspeed = trained(True, True)
same = all(torch.equal(a, b) for a, b in zip(default, reduced, strict=True))
close = max(float((a - b).abs().max()) for a, b in zip(default, deepspeed, strict=True))
moved = sum(not torch.equal(a, b) for a, b in zip(start, default, strict=True))
print(json.dumps({"skipped": skipped, "foreach": foreach, "norm": norm, "ds_norm": ds_norm, "same": same,
                  "close": close, "params": len(default), "moved": moved}))
"""


def test_one_rank_without_zero_skips_the_all_reduce_and_clips_with_torch_and_trains_the_same(tmp_path):
    # DeepSpeed all-reduces every gradient even over one rank (17% of a paper-preset step on CPU);
    # the worker loop turns that off at world size 1 without ZeRO. Two steps with it forced back on
    # must give the same weights to the bit. Without ZeRO the loop also clips with torch's foreach
    # kernels in place of DeepSpeed's per-tensor loop: the same weights as DeepSpeed's own clipping
    # (and all-reduce) to 1e-6, with every step clipped, and the gradient norm is now kept for the
    # log. (A subprocess: the one-rank process group stays there.)
    result = one_rank_script(ONE_RANK_STEPS, tmp_path)
    assert result["skipped"] and result["foreach"] and result["params"] > 10
    assert result["same"], "skipping the one-rank all-reduce changed the trained weights"
    assert result["close"] < 1e-6, (
        f"torch's clipping trained other weights than DeepSpeed's: {result['close']}"
    )
    assert result["ds_norm"] is None  # DeepSpeed's own fp32 clipping keeps no norm
    assert result["norm"] > 1e-3  # the norm before clipping, above the clip: the steps were clipped
    assert result["moved"] > result["params"] // 2  # the two steps trained most tensors


FROZEN_PARTS = """
import itertools, json, sys, torch
from benchmarks.gpu_stage1 import _frames
from conla.config import build
from conla.models.io import LAM_KIND, save_export
from conla.models.lam import LatentActionModel
from conla.train.config import Stage1Config
from conla.train.loop import WorkerLoop, one_process
from conla.train.stage1 import Stage1Step

parts = ["encoder.patch_embed", "decoder"]
cfg = build(Stage1Config, {
    "model": {"preset": "debug", "seed": 0}, "loss": {"warmup_steps": 0},
    "optim": {"batch_size": 4, "steps": 100}, "deepspeed": {"zero_stage": 2},
    "log": {"every": 100, "images_every": 0}, "checkpoint": {"every": 100},
    "init": {"from": sys.argv[1], "parts": parts, "freeze": parts},
})
torch.manual_seed(0)
fresh = LatentActionModel(cfg.model).state_dict()  # what model.seed 0 starts from
torch.manual_seed(1)  # the export's weights: not those of the run's model.seed
export = LatentActionModel(cfg.model).state_dict()
telling = [k for k in export if not torch.equal(export[k], fresh[k])]  # not LayerNorm's ones and zeros
save_export(sys.argv[1], LAM_KIND, cfg.model, export)
data = itertools.repeat(_frames(4, cfg.model.image_size))
loop = WorkerLoop(Stage1Step(cfg, sys.argv[1]), one_process(data, False))
module = loop.engine.module
ready = loop.stage.codebook_ready
start = {k: v.detach().clone() for k, v in module.state_dict().items()}
loop.run(3)
after = module.state_dict()
part = lambda k: any(k.startswith(p + ".") for p in parts)
weights = [k for k, _ in module.named_parameters()]
print(json.dumps({
    "loaded": [k for k in telling if torch.equal(start[k], export[k])],
    "fresh": [k for k in telling if torch.equal(start[k], fresh[k])],
    "moved": [k for k in weights if not torch.equal(start[k], after[k])],
    "trainable": [k for k, p in module.named_parameters() if p.requires_grad],
    "in_parts": [k for k in telling if part(k)],
    "telling": telling,
    "part_weights": [k for k in weights if part(k)],
    "weights": weights,
    "codebook_ready_at_start": ready,
}))
"""


def test_init_parts_loads_only_those_parts_and_init_freeze_keeps_them_fixed_under_zero2(tmp_path):
    # A decoder trained elsewhere (tools/oracle_decoder.py --export) as the fixed target of a new
    # encoder and quantizer: init.parts loads it alone, init.freeze keeps it out of training, and the
    # codebook, not loaded, starts on the first batch as in a fresh run. (A subprocess: the one-rank
    # process group stays there.)
    result = one_rank_script(FROZEN_PARTS, tmp_path, str(tmp_path / "export"))
    in_parts = set(result["in_parts"])
    assert in_parts and set(result["loaded"]) == in_parts  # those parts from the export, nothing else
    assert set(result["fresh"]) == set(result["telling"]) - in_parts  # the rest as model.seed starts it
    frozen = set(result["part_weights"])
    assert set(result["trainable"]) == set(result["weights"]) - frozen
    moved = set(result["moved"])
    assert not moved & frozen, f"frozen weights trained: {sorted(moved & frozen)}"
    assert len(moved) > len(result["trainable"]) // 2  # the rest trained
    assert not result["codebook_ready_at_start"]  # the codebook starts on the first batch


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["init.parts=[decoder]"], "init.parts: names parts of init.from, which is not set"),
        (["init.from=x", "init.parts=[]"], "an empty list loads nothing"),
        (["init.freeze=[decoder.]"], "is not a part name"),
    ],
)
def test_bad_init_parts_fail_before_work(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(Stage1Config, REPO / "configs" / "local" / "stage1.yaml", overrides)


def test_init_parts_must_name_parts_of_the_model_with_weights():
    from conla.train.lam_init import check_parts

    check_parts(load_config(Stage1Config, None, ["init.freeze=[decoder,encoder.patch_embed]"]))
    for name in ("decodr", "encoder.spatial.0.mlp.1"):
        cfg = load_config(Stage1Config, None, [f"init.freeze=[{name}]"])
        with pytest.raises(
            ConfigError,
            match=rf"init.freeze: '{name}' is not a part of this LAM with weights; its parts: action_head, decoder, encoder",
        ):
            check_parts(cfg)


def test_class_aware_batches_have_positives():
    rng = torch.Generator()
    labels = torch.randint(0, 20, (200,), generator=rng).numpy()
    import numpy as np

    batches = class_aware_draw(labels, micro=12, classes_per_batch=4, rng=np.random.default_rng(0))
    assert len(batches) == 200 // 12
    for idx in batches:
        counts = np.bincount(labels[idx])
        assert len(idx) == 12 and (counts[counts > 0] >= 2).all()  # every anchor has a positive


def test_noinv_second_view_jitters_both_frames_of_a_pair_alike():
    from conla.train.stage1 import jitter_generator, jitter_pair

    gen = torch.Generator().manual_seed(0)
    frames = torch.rand(6, 3, 16, 16, generator=gen)
    # Identical frames stay identical: one gain, bias and shift per pair, so no motion is added.
    a, b = jitter_pair(frames, frames.clone(), jitter_generator(0, 5, 1))
    assert torch.equal(a, b) and not torch.equal(a, frames)
    # For different frames, each pair's view is one affine map of a shifted copy, the same for both.
    o_tk = torch.rand(6, 3, 16, 16, generator=gen) * 0.5 + 0.25  # inside [0, 1] after jitter: no clamp
    o_t = frames * 0.5 + 0.25
    a, b = jitter_pair(o_t, o_tk, jitter_generator(0, 5, 1))
    draws = []
    for i in range(6):
        shift, gain, bias = _fit_view(o_t[i], a[i])
        assert torch.allclose(gain * torch.roll(o_tk[i], shift, dims=2) + bias, b[i], atol=1e-5)
        draws.append((round(gain, 4), round(bias, 4), shift))
    assert len(set(draws)) > 1  # pairs of a batch get their own draws
    # Reproducible from (seed, step, rank, micro-step); another step or rank draws differently.
    again = jitter_pair(o_t, o_tk, jitter_generator(0, 5, 1))
    assert torch.equal(again[0], a) and torch.equal(again[1], b)
    for other in (jitter_generator(0, 6, 1), jitter_generator(0, 5, 0), jitter_generator(1, 5, 1)):
        assert not torch.equal(jitter_pair(o_t, o_tk, other)[0], a)


def _fit_view(frame: torch.Tensor, view: torch.Tensor) -> tuple[int, float, float]:
    """The (shift, gain, bias) with ``view == gain * roll(frame, shift) + bias``, by least squares."""
    for shift in range(-2, 3):
        x, y = torch.roll(frame, shift, dims=2).flatten().double(), view.flatten().double()
        gain = ((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum()
        bias = y.mean() - gain * x.mean()
        if torch.allclose(gain * x + bias, y, atol=1e-5):
            return shift, gain.item(), bias.item()
    raise AssertionError("the view is no shifted affine map of the frame")


def stage1_config(data_dir: Path, out: Path, uri: str, **extra) -> Stage1Config:
    return load_config(
        Stage1Config,
        REPO / "configs" / "local" / "stage1.yaml",
        [
            f"data.dir={data_dir}",
            f"output.dir={out}",
            f"tracking.uri={uri}",
            "tracking.experiment=stage1-tests",
            *[f"{k}={v}" for k, v in extra.items()],
        ],
    )


def test_two_workers_zero2_train_checkpoint_and_resume(ray_cluster, prepared, tmp_path, tracking_uri):
    from mlflow.tracking import MlflowClient

    from conla.train.stage1 import run_stage1

    out = tmp_path / "stage1"
    cfg = stage1_config(
        prepared,
        out,
        tracking_uri,
        **{
            "optim.steps": 40,
            "checkpoint.every": 20,
            "log.every": 5,
            "loss.warmup_steps": 20,
            "log.images_every": 20,
        },
    )
    first = run_stage1(cfg)
    assert first.step == 40
    client = MlflowClient(tracking_uri)
    run_id = first.run.split()[2]
    mse = [m.value for m in client.get_metric_history(run_id, "loss/mse")]
    assert len(mse) == 8 and mse[-1] < mse[0] * 0.8  # reconstruction improves
    action = {m.step: m.value for m in client.get_metric_history(run_id, "loss/action")}
    assert all(v == 0.0 for s, v in action.items() if s < 20) and any(
        v > 0 for s, v in action.items() if s >= 20
    )
    for key in (
        "codebook/usage",
        "codebook/perplexity",
        "samples_per_s",
        "lr",
        "loss/visual",
        "latent/z_a_cosine",
        "loss/mse_other_latent",
    ):
        assert client.get_metric_history(run_id, key), key
    live = [m.value for m in client.get_metric_history(run_id, "codebook/live_codes")]
    assert len(live) == 8 and all(0 <= v <= 8 for v in live)
    # The gradient norm before clipping: it jumps when the contrastive terms switch on at step 20.
    norm = {m.step: m.value for m in client.get_metric_history(run_id, "optim/grad_norm")}
    assert len(norm) == 8 and all(v > 0 for v in norm.values())
    assert any(
        a.path.startswith("images") or a.path.endswith(".png") for a in client.list_artifacts(run_id)
    ) or client.list_artifacts(run_id, "images")
    checkpoints = sorted((out / "ray").rglob("state.json"))
    assert [json.loads(p.read_text())["step"] for p in checkpoints] == [20, 40]
    # DeepSpeed's CPU collective op was built in this Python environment's own folder, so another
    # checkout training on this machine does not make the next run here rebuild it.
    assert (Path(os.environ.get("TORCH_EXTENSIONS_DIR") or extensions_dir()) / "deepspeed_shm_comm").is_dir()

    # The export is logged as an MLflow model of this run and registered as conla-lam, version 1.
    assert [v.run_id for v in client.search_model_versions("name='conla-lam'")] == [run_id]
    assert json.loads((out / "result.json").read_text())["model"]["registered"] == "models:/conla-lam/1"
    assert "models:/conla-lam/1" in first.describe()

    model = load_lam(first.export_dir)  # no DeepSpeed, no Ray needed
    tokens = model.latent_actions(torch.rand(3, 3, 64, 64), torch.rand(3, 3, 64, 64))
    assert tokens.shape == (3, 4) and int(tokens.max()) < 8

    # tools/export_checkpoint.py: the step-40 checkpoint exports to the run's own export; step 20's is
    # another model that loads alike; a step without a checkpoint names the steps there are.
    tool = load_tool("export_checkpoint")
    final = read_export(first.export_dir, LAM_KIND)["state_dict"]
    at40 = read_export(tool.export_checkpoint(out, 40), LAM_KIND)["state_dict"]
    assert final.keys() == at40.keys() and all(torch.equal(final[k], at40[k]) for k in final)
    at20 = tool.export_checkpoint(out, 20)
    assert at20 == out / "export-step20" and load_lam(at20).latent_actions(
        torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    ).shape == (1, 4)
    assert not torch.equal(
        read_export(at20, LAM_KIND)["state_dict"]["quantizer.codebook"], final["quantizer.codebook"]
    )
    with pytest.raises(SystemExit, match="steps: 20, 40"):
        tool.export_checkpoint(out, 30)

    # Same job, more steps: resumes at step 40 in the same MLflow run.
    again = run_stage1(
        stage1_config(
            prepared,
            out,
            tracking_uri,
            **{"optim.steps": 60, "checkpoint.every": 20, "log.every": 5, "loss.warmup_steps": 20},
        )
    )
    assert again.step == 60 and again.run.split()[2] == run_id
    steps = [m.step for m in client.get_metric_history(run_id, "loss/mse")]
    assert steps == sorted(set(steps)) and steps[-1] == 60 and min(s for s in steps if s > 40) == 45
    assert sorted(int(v.version) for v in client.search_model_versions("name='conla-lam'")) == [1, 2]


def test_init_from_must_be_a_matching_stage1_export(prepared, tmp_path, tracking_uri):
    from conla.models.io import LAM_KIND
    from conla.models.lam import LatentActionModel, lam_config
    from conla.train.stage1 import check_stage1

    other = lam_config("debug", patch_size=8)
    save_export(tmp_path / "p8", LAM_KIND, other, LatentActionModel(other).state_dict())
    save_export(tmp_path / "policy", "conla-policy", other, {})
    cases = {
        tmp_path / "p8": "the export's model differs from model.* in patch_size",
        tmp_path / "policy": "this is a conla-policy export, expected conla-lam",
        tmp_path / "missing": "no model.safetensors export found",
    }
    for path, message in cases.items():
        cfg = stage1_config(prepared, tmp_path / "out", tracking_uri, **{"init.from": path})
        with pytest.raises(ConfigError, match=message):
            check_stage1(cfg)
    # With init.parts only the parts loaded must fit: another codebook is fine, other patches are not.
    codes = lam_config("debug", codebook_size=64, dead_code_threshold=0.004)
    save_export(tmp_path / "c64", LAM_KIND, codes, LatentActionModel(codes).state_dict())
    parts = {"init.parts": "[decoder,encoder.patch_embed]"}
    check_stage1(
        stage1_config(prepared, tmp_path / "out", tracking_uri, **{"init.from": tmp_path / "c64"}, **parts)
    )
    cfg = stage1_config(prepared, tmp_path / "out", tracking_uri, **{"init.from": tmp_path / "p8"}, **parts)
    with pytest.raises(
        ConfigError,
        match=r"init.parts: encoder.patch_embed.norm_in.weight is \(192,\) in .*p8.* and \(768,\)",
    ):
        check_stage1(cfg)


def test_a_worker_starts_from_the_weights_of_init_from(tmp_path):
    """`init.from` as a folder, its model.safetensors, or an earlier version's model.pt."""
    from conla.models.io import LAM_KIND
    from conla.models.lam import LatentActionModel
    from conla.train.loop import Worker
    from conla.train.stage1 import Stage1Step

    cfg = load_config(Stage1Config, None, ["model.seed=0"])
    torch.manual_seed(1)  # not model.seed: the worker's fresh model starts elsewhere
    trained = LatentActionModel(cfg.model).state_dict()
    export = tmp_path / "export"
    save_export(export, LAM_KIND, cfg.model, trained)
    (tmp_path / "old").mkdir()
    old = {"kind": LAM_KIND, "config": cfg.model.to_dict(), "state_dict": trained, "meta": {}}
    torch.save(old, tmp_path / "old" / "model.pt")
    for init in (export, export / "model.safetensors", tmp_path / "old"):
        state = Stage1Step(cfg, str(init)).build_model(None, Worker()).state_dict()
        assert all(torch.equal(state[k], v) for k, v in trained.items()), init
    fresh = Stage1Step(cfg).build_model(None, Worker()).state_dict()
    assert not all(torch.equal(fresh[k], v) for k, v in trained.items())


def test_a_relative_init_from_reaches_the_workers_as_an_absolute_path(tmp_path, monkeypatch):
    # Ray Train's workers run in a folder of Ray's, where a path relative to the user's shell is lost.
    from conla.train.stage1 import worker_options

    monkeypatch.chdir(tmp_path)
    cfg = load_config(Stage1Config, None, ["init.from=outputs/stage1/export"])
    options = worker_options(cfg, {"classes": {}})
    assert options["init_state"] == str(tmp_path / "outputs" / "stage1" / "export")
    assert worker_options(load_config(Stage1Config, None, []), {"classes": {}})["init_state"] is None


def test_a_non_finite_loss_stops_stage1_before_the_optimizer_step(
    ray_cluster, prepared, tmp_path, tracking_uri
):
    """lr 1e30 blows the weights up within a few steps; the guard stops with the step and the terms."""
    import re

    from conla.train.guards import TrainingStopped, last_checkpoint
    from conla.train.stage1 import run_stage1

    out = tmp_path / "stage1"
    cfg = stage1_config(
        prepared,
        out,
        tracking_uri,
        **{"optim.steps": 30, "optim.lr": 1e30, "checkpoint.every": 1, "log.images_every": 0},
    )
    with pytest.raises(
        TrainingStopped, match=r"stage 1 stopped: non-finite loss at step \d+ \(total="
    ) as info:
        run_stage1(cfg)
    bad = int(re.search(r"at step (\d+)", str(info.value)).group(1))
    kept = last_checkpoint(out)
    assert kept is not None and kept[0] == bad - 1 and str(kept[0]) in str(info.value)


def test_buffered_pairs_are_sampled_in_an_order_that_does_not_depend_on_arrival():
    from conla.train.data import in_content_order

    rng = np.random.default_rng(0)
    batch = {"frame_t": rng.integers(0, 256, (10, 4, 4, 3), dtype=np.uint8), "class_id": np.arange(10) % 3}
    perm = rng.permutation(10)
    shuffled = {k: v[perm] for k, v in batch.items()}
    a, b = in_content_order(batch), in_content_order(shuffled)
    assert all(np.array_equal(a[k], b[k]) for k in batch)
    assert sorted(a["class_id"].tolist()) == sorted(batch["class_id"].tolist())  # the same rows
