"""`conla plan-memory`: DeepSpeed's ZeRO memory estimates for the policy, built on the meta device."""

from __future__ import annotations

import contextlib
import io
import json
import re

import pytest

from conla.config import ConfigError, UserError, build, load_config
from conla.train.plan import (
    GIB,
    PLAN_JSON,
    PLAN_MD,
    SETUPS,
    format_plan,
    load_plan_config,
    plan_markdown,
    plan_memory,
    run_plan_memory,
    save_plan,
)
from conla.train.policy_config import Stage2Config, Stage3Config
from tests.conftest import REPO

# LLaVA-1.5-7B (vocabulary 32064) + the latent head + the autoregressive decoding's start embedding
# and fed-back token table (1 + 3 positions x 8 codes rows of 4096), counted on meta.
FEEDBACK_7B = (1 + 3 * 8) * 4096
TOTAL_7B = 7_063_459_848 + FEEDBACK_7B
VISION_7B = 303_507_456
EMBED_7B = 32064 * 4096  # embed_tokens and lm_head, the largest layers
# Stage 3 swaps the latent head (8 codes) for the action head (256 bins) and the fed-back table for
# one over 6 action positions x 256 bins; the start embedding stays.
LATENT_HEAD_7B, ACTION_HEAD_7B = 4096 * 8 + 8, 4096 * 256 + 256
ACTION_FEEDBACK_7B = (1 + 6 * 256) * 4096


@pytest.fixture(scope="module")
def plan_7b():
    # The paper-scale config; its checkpoint folder is on cluster machines only, so plan the preset.
    cfg = load_config(Stage2Config, REPO / "configs" / "stage2_7b.yaml", ["model.pretrained=null"])
    return cfg, plan_memory(cfg)


@pytest.fixture(scope="module")
def plan_stage3_7b():
    cfg = load_plan_config(REPO / "configs" / "stage3_7b.yaml", [])
    return cfg, plan_memory(cfg)


def debug_cfg(cls=Stage2Config, **model):
    return build(cls, {"model": {"preset": "debug", **model}, "scaling": {"num_workers": 2}})


def gib(n: int) -> float:
    return n / GIB


def test_7b_parameter_counts(plan_7b):
    _, plan = plan_7b
    assert plan.total_params == TOTAL_7B
    assert plan.parameters["vision_tower"] == VISION_7B
    assert plan.frozen == {"vision_tower": VISION_7B, "lm_head": EMBED_7B}
    assert plan.trainable_params == TOTAL_7B - VISION_7B - EMBED_7B
    assert plan.largest_layer_params == EMBED_7B


def test_parallel_decoding_plans_without_the_fed_back_embeddings():
    cfg = load_config(
        Stage2Config,
        REPO / "configs" / "stage2_7b.yaml",
        ["model.pretrained=null", "policy.decoding=parallel"],
    )
    assert plan_memory(cfg).total_params == TOTAL_7B - FEEDBACK_7B


def test_7b_on_8_gpus_matches_the_values_seen_with_deepspeed(plan_7b):
    _, plan = plan_7b
    assert gib(plan.get("zero3", 8).gpu_bytes) == pytest.approx(15.3, abs=0.05)
    assert gib(plan.get("zero2", 8).gpu_bytes) == pytest.approx(28.0, abs=0.05)
    assert plan.get("zero3", 8).nodes == 1 and plan.get("zero3", 64).nodes == 8


def test_figures_are_what_deepspeeds_all_cold_report_prints(plan_7b):
    from deepspeed.runtime.zero.stage3 import estimate_zero3_model_states_mem_needs_all_cold
    from deepspeed.runtime.zero.stage_1_and_2 import estimate_zero2_model_states_mem_needs_all_cold

    _, plan = plan_7b
    for gpus, per_node, nodes in ((8, 8, 1), (32, 8, 4)):
        text = io.StringIO()
        with contextlib.redirect_stdout(text):
            estimate_zero2_model_states_mem_needs_all_cold(plan.total_params, per_node, nodes)
            estimate_zero3_model_states_mem_needs_all_cold(
                plan.total_params, plan.largest_layer_params, per_node, nodes
            )
        rows = {
            # Python 3.11 formats DeepSpeed's str-enum as "OffloadDeviceEnum.cpu", 3.12 as "cpu".
            options.replace(" ", "").replace("OffloadDeviceEnum.", ""): (float(cpu), float(gpu))
            for cpu, gpu, options in re.findall(r"([\d.]+)GB \|\s*([\d.]+)GB \| (.+)", text.getvalue())
        }
        printed = {
            "zero2": rows["offload_optimizer=none"],
            "zero2_offload": rows["offload_optimizer=cpu"],
            "zero3": rows["offload_param=none,offload_optimizer=none,zero_init=1"],
            "zero3_offload": rows["offload_param=none,offload_optimizer=cpu,zero_init=1"],
            "zero3_offload_all": rows["offload_param=cpu,offload_optimizer=cpu,zero_init=1"],
        }
        for setup, (cpu, gpu) in printed.items():
            e = plan.get(setup, gpus)
            assert (round(gib(e.cpu_bytes), 2), round(gib(e.gpu_bytes), 2)) == (cpu, gpu), setup


def test_zero3_memory_per_gpu_falls_as_gpus_grow(plan_7b):
    _, plan = plan_7b
    for setup in ("zero3", "zero3_offload"):
        for field in ("gpu_bytes", "trainable_gpu_bytes"):
            series = [getattr(plan.get(setup, g), field) for g in plan.gpus]
            assert series == sorted(series, reverse=True) and len(set(series)) == len(series), (setup, field)


def test_offload_lowers_gpu_memory_and_raises_cpu_memory(plan_7b):
    _, plan = plan_7b
    for g in plan.gpus:
        for without, with_ in (
            ("zero2", "zero2_offload"),
            ("zero3", "zero3_offload"),
            ("zero3_offload", "zero3_offload_all"),
        ):
            a, b = plan.get(without, g), plan.get(with_, g)
            assert b.gpu_bytes < a.gpu_bytes and b.trainable_gpu_bytes < a.trainable_gpu_bytes, (with_, g)
            # DeepSpeed's ZeRO-2 CPU figures tie from 4 GPUs on a node: 4 bytes a parameter a GPU either way.
            assert b.cpu_bytes >= a.cpu_bytes and b.trainable_cpu_bytes > a.trainable_cpu_bytes, (with_, g)
        assert plan.get("zero3_offload", g).cpu_bytes > plan.get("zero3", g).cpu_bytes


def test_trainable_only_estimate_counts_less_than_deepspeeds(plan_7b):
    _, plan = plan_7b
    for e in plan.estimates:
        assert e.trainable_gpu_bytes <= e.gpu_bytes, e
    assert gib(plan.get("zero3", 8).trainable_gpu_bytes) == pytest.approx(12.9, abs=0.05)


def test_freezing_the_vision_tower_shows_in_the_trainable_only_estimate():
    frozen, trained = plan_memory(debug_cfg()), plan_memory(debug_cfg(freeze_vision=False))
    vision = frozen.parameters["vision_tower"]
    assert trained.trainable_params - frozen.trainable_params == vision
    assert "vision_tower" in frozen.frozen and "vision_tower" not in trained.frozen
    a, b = frozen.get("zero3", 8), trained.get("zero3", 8)
    assert a.gpu_bytes == b.gpu_bytes  # DeepSpeed counts every parameter as trained
    assert b.trainable_gpu_bytes - a.trainable_gpu_bytes == pytest.approx(14 * vision / 8, abs=1)


def test_configured_setup_is_the_configs_stage_offload_and_workers(plan_7b):
    cfg, plan = plan_7b
    c = plan.configured
    stage = "zero3" if cfg.deepspeed.zero_stage == 3 else "zero2"
    assert c.setup == stage + ("_offload" if cfg.deepspeed.offload_optimizer else "")
    assert c.gpus == cfg.scaling.num_workers
    assert c == plan.get(c.setup, c.gpus)
    offload = {"zero_stage": 2, "offload_optimizer": True}
    offloaded = plan_memory(build(Stage2Config, {"model": {"preset": "debug"}, "deepspeed": offload}))
    assert offloaded.configured.setup == "zero2_offload" and offloaded.configured.gpus == 2
    stage1 = plan_memory(build(Stage2Config, {"model": {"preset": "debug"}, "deepspeed": {"zero_stage": 1}}))
    assert stage1.configured is None and any("ZeRO-2 and ZeRO-3 only" in n for n in stage1.notes)


def test_debug_preset_counts_what_a_real_build_holds(capsys):
    from conla.models.policy import ConLAPolicy, count_parameters

    plan = plan_memory(debug_cfg())
    assert capsys.readouterr().out == ""  # deepspeed's import and its estimators stay quiet
    assert plan.parameters == count_parameters(ConLAPolicy.build("debug"))
    assert plan.source == "preset debug" and plan.notes == [
        "scaling.use_gpu is false: this config trains on CPU; the figures are for GPUs"
    ]
    assert len(plan.estimates) == len(SETUPS) * len(plan.gpus)


def test_stage3_plans_the_action_head():
    plan = plan_memory(debug_cfg(Stage3Config))
    hidden = 64
    assert plan.stage == 3 and plan.parameters["policy_head"] == hidden * 256 + 256


def test_load_plan_config_reads_stage3_when_there_is_an_actions_section():
    configs = REPO / "configs"
    assert type(load_plan_config(configs / "stage2_7b.yaml")) is Stage2Config
    assert type(load_plan_config(configs / "local" / "stage2.yaml")) is Stage2Config
    for name in ("stage3_7b.yaml", "stage3_lapa_recipe.yaml", "local/stage3.yaml"):
        assert type(load_plan_config(configs / name)) is Stage3Config, name
    assert load_plan_config(configs / "stage3_7b.yaml", ["actions.bins=64"]).actions.bins == 64
    assert type(load_plan_config(configs / "stage2_7b.yaml", ["actions.bins=64"])) is Stage3Config
    with pytest.raises(ConfigError, match="unknown key 'scaling.gpus'"):
        load_plan_config(configs / "stage3_7b.yaml", ["scaling.gpus=8"])


def test_stage3_7b_config_plans_the_action_head_where_stage2_plans_the_latent_one(plan_7b, plan_stage3_7b):
    (_, two), (cfg, three) = plan_7b, plan_stage3_7b
    assert (two.stage, three.stage) == (2, 3) and cfg.actions.bins == 256
    assert two.parameters["policy_head"] == LATENT_HEAD_7B
    assert three.parameters["policy_head"] == ACTION_HEAD_7B
    assert three.parameters["feedback_embeddings"] == ACTION_FEEDBACK_7B
    heads = ("policy_head", "feedback_embeddings", "total")
    assert {k: v for k, v in three.parameters.items() if k not in heads} == {
        k: v for k, v in two.parameters.items() if k not in heads
    }
    grown = ACTION_HEAD_7B - LATENT_HEAD_7B + ACTION_FEEDBACK_7B - FEEDBACK_7B
    assert three.total_params == TOTAL_7B + grown
    assert three.trainable_params == two.trainable_params + grown
    assert three.get("zero3", 8).gpu_bytes > two.get("zero3", 8).gpu_bytes
    # Its cluster folders are not on this machine: the preset's shape, said in the notes.
    assert three.source == "preset llava-7b" and any("init.from" in n for n in three.notes)
    text = format_plan(three)
    assert text.startswith("Memory plan of the stage-3 policy") and f"{ACTION_HEAD_7B:,}" in text


def tiny_llava_folder(path, model_type_override=None):
    from transformers import CLIPVisionConfig, LlamaConfig, LlavaConfig

    config = LlavaConfig(
        vision_config=CLIPVisionConfig(
            hidden_size=48,
            intermediate_size=96,
            num_hidden_layers=3,
            num_attention_heads=2,
            image_size=32,
            patch_size=8,
        ),
        text_config=LlamaConfig(
            vocab_size=500, hidden_size=96, intermediate_size=192, num_hidden_layers=3, num_attention_heads=4
        ),
        image_token_id=499,
        image_seq_length=16,
    )
    config.save_pretrained(str(path))
    if model_type_override:
        data = json.loads((path / "config.json").read_text())
        data["model_type"] = model_type_override
        (path / "config.json").write_text(json.dumps(data))
    return config


def test_pretrained_folder_is_planned_from_its_config_json_alone(tmp_path):
    from transformers import LlavaForConditionalGeneration

    config = tiny_llava_folder(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["config.json"]  # no weights to read
    plan = plan_memory(debug_cfg(pretrained=str(tmp_path)))
    vlm = LlavaForConditionalGeneration(config)
    head = 96 * 8 + 8 + (1 + 3 * 8) * 96  # the linear head, the start and fed-back token embeddings
    assert plan.total_params == sum(p.numel() for p in vlm.parameters()) + head
    assert plan.parameters["vision_tower"] == sum(p.numel() for p in vlm.model.vision_tower.parameters())
    assert str(tmp_path / "config.json") in plan.source and plan.largest_layer_params == 500 * 96


def test_a_checkpoint_folder_not_on_this_machine_falls_back_to_the_preset(tmp_path):
    plan = plan_memory(debug_cfg(pretrained=str(tmp_path / "absent")))
    assert plan.source == "preset debug"
    assert any("model.pretrained" in n and "not on this machine" in n for n in plan.notes)


def test_a_bad_checkpoint_folder_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="model.pretrained: .* has no config.json"):
        plan_memory(debug_cfg(pretrained=str(tmp_path)))
    tiny_llava_folder(tmp_path, model_type_override="llama")
    with pytest.raises(ConfigError, match="model_type 'llama'"):
        plan_memory(debug_cfg(pretrained=str(tmp_path)))


def test_gpu_counts_must_fill_whole_nodes():
    with pytest.raises(UserError, match="12 GPUs do not fill whole nodes of 8"):
        plan_memory(debug_cfg(), gpus=(12,))


def test_reports_mark_what_does_not_fit_an_h100(plan_7b):
    _, plan = plan_7b
    text = format_plan(plan)
    assert f"{TOTAL_7B:,}" in text and "vlm.model.language_model.embed_tokens" in text
    zero2 = next(line for line in text.splitlines() if line.startswith("ZeRO-2 "))
    cells = zero2.split()[1:]
    assert cells[0].endswith("*") and cells[3] == "28.0"  # 1 GPU over the limit; 8 GPUs fit
    c = plan.configured
    assert f"configured: {SETUPS[c.setup]} on {c.gpus} GPUs" in text
    md = plan_markdown(plan)
    assert "| ZeRO-3 | 118.9\\* |" in md and "| 8 GPUs |" in md


def test_plan_files_are_written(tmp_path, plan_7b):
    _, plan = plan_7b
    md, js = save_plan(plan, tmp_path / "plan")
    assert (md.name, js.name) == (PLAN_MD, PLAN_JSON)
    data = json.loads(js.read_text())
    assert data["parameters"]["total"] == TOTAL_7B
    row = next(r for r in data["estimates"] if r["setup"] == "zero3" and r["gpus"] == 8)
    assert row["gpu_bytes"] == plan.get("zero3", 8).gpu_bytes and row["fits"] is True
    assert md.read_text() == plan_markdown(plan)


def test_run_plan_memory_saves_only_where_asked(tmp_path):
    cfg = build(Stage2Config, {"model": {"preset": "debug"}, "output": {"dir": str(tmp_path / "run")}})
    run_plan_memory(cfg)
    assert not (tmp_path / "run").exists()
    run_plan_memory(cfg, tmp_path / "plan")
    assert sorted(p.name for p in (tmp_path / "plan").iterdir()) == [PLAN_JSON, PLAN_MD]


def test_init_from_a_policy_export_wins_over_model_pretrained(tmp_path):
    export = tmp_path / "export"
    with pytest.raises(ConfigError, match="init.from: .* is not a policy export"):
        plan_memory(build(Stage3Config, {"model": {"preset": "debug"}, "init": {"from": str(tmp_path)}}))
    (export / "vlm").mkdir(parents=True)
    tiny_llava_folder(export / "vlm")
    cfg = {
        "model": {"preset": "debug", "pretrained": str(tmp_path / "absent")},
        "init": {"from": str(export)},
    }
    plan = plan_memory(build(Stage3Config, cfg))
    # The largest layer of this tiny model is stage 3's fed-back token table (6 dimensions x 256 bins).
    assert str(export / "vlm" / "config.json") in plan.source and plan.largest_layer_params == 6 * 256 * 96
