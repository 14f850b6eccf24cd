"""Every shipped YAML under configs/ loads and validates through the job's own typed config, and the
LAPA finetuning recipe holds the numbers its header cites from LAPA's public code."""

from __future__ import annotations

from pathlib import Path

import pytest

from conla.config import Section, load_config, read_yaml
from conla.job import Job
from tests.conftest import real_data

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


def jobs() -> dict[str, Job]:
    from conla.registry import JOBS

    # ablation.yaml: a stage-1 sweep over the variants; local/sim_<task>.yaml and sim/*.yaml: conla simulate
    return {**JOBS, "ablation": JOBS["sweep"], "sim": JOBS["simulate"]}


STUDY_TABLES = {
    "table3": "sweep",
    "table3_balanced": "sweep",
    "table3_hidden": "sweep",
    "table3_warp": "sweep",
    "table4": "sweep",
    "table4_warp": "sweep",
}  # configs/study sweeps


def job_of(path: Path) -> str:
    """configs/local/<job>[_<what>].yaml, configs/study/<job or table>.yaml, configs/<job>_<what>.yaml
    (stage3_lapa_recipe.yaml -> stage3, study/prepare_real_ssv2.yaml -> prepare,
    local/prepare_manifest.yaml -> prepare)."""
    if path.parent.name == "sim":
        return "simulate"
    if path.parent.name == "study":
        return STUDY_TABLES.get(path.stem, path.stem.split("_")[0])
    if path.parent.name == "local" and path.stem in jobs():
        return path.stem
    return path.stem.split("_")[0]


ALL_CONFIGS = [
    *sorted(CONFIGS.glob("*.yaml")),
    *sorted((CONFIGS / "local").glob("*.yaml")),
    *sorted((CONFIGS / "study").glob("*.yaml")),
    *sorted((CONFIGS / "sim").glob("*.yaml")),
]


def test_every_config_has_a_job():
    unknown = [str(p.relative_to(REPO)) for p in ALL_CONFIGS if job_of(p) not in jobs()]
    assert not unknown, f"configs whose job this test cannot tell from the name: {unknown}"
    names = {p.relative_to(CONFIGS).as_posix() for p in ALL_CONFIGS}
    assert {"stage3_lapa_recipe.yaml", "stage3_7b.yaml", "prepare_finetune.yaml"} <= names
    assert {"study/stage1.yaml", "study/table3.yaml", "study/table4.yaml", "study/prepare.yaml"} <= names
    assert {"study/prepare_real_ssv2.yaml", "study/prepare_real_bridge.yaml"} <= names


@pytest.mark.parametrize("path", ALL_CONFIGS, ids=lambda p: p.relative_to(CONFIGS).as_posix())
def test_config_loads_and_validates(path, monkeypatch):
    monkeypatch.chdir(REPO)  # sweeps name their base config relative to the repository
    cfg = jobs()[job_of(path)].load_config(str(path), [])
    assert isinstance(cfg, Section)
    assert read_yaml(path)  # not an empty file that only the defaults would fill


@pytest.mark.parametrize("name", ["prepare_real_ssv2", "prepare_real_bridge"])
def test_real_sample_configs_match_the_study_model(name, monkeypatch):
    """The real-video configs prepare frames at the study model's size, so its exports evaluate on
    them, and name every file relative to the repository (../shared/data beside it)."""
    from conla.train.config import Stage1Config

    monkeypatch.chdir(REPO)
    prep = load_config(jobs()["prepare"].config, CONFIGS / "study" / f"{name}.yaml")
    study = load_config(Stage1Config, CONFIGS / "study" / "stage1.yaml")
    assert prep.pairs.size == study.model.image_size == 64
    assert prep.dataset.root.startswith("../shared/data")
    if prep.dataset.format == "manifest":
        from conla.data.readers.manifest import ManifestReader

        real_data("ssv2", "webm_clips")
        clips = list(ManifestReader(prep.dataset.manifest, prep.dataset.root).read())
        # 9 clips, 3 per class, every file found (a missing one would be a Reject)
        assert [type(c).__name__ for c in clips] == ["Clip"] * 9
        assert sorted({c.class_name for c in clips}) == [
            "Closing something",
            "Moving something away from the camera",
            "Pushing something from left to right",
        ]
    else:
        real_data("bridge", "raw_sample")
        assert Path(prep.dataset.root).is_dir()


def test_lapa_recipe_numbers():
    from conla.train.policy_config import Stage3Config

    cfg = load_config(Stage3Config, CONFIGS / "stage3_lapa_recipe.yaml")
    # scripts/finetune_simpler.sh: total_steps 500, batch 128 with no accumulation, lr 2e-5 constant
    # (lr = end_lr, no warm-up), weight decay 0, bf16, 4 devices.
    assert (cfg.optim.steps, cfg.optim.batch_size, cfg.optim.lr) == (500, 128, 2e-5)
    assert cfg.optim.lr_warmup_steps == 0 and cfg.optim.weight_decay == 0.0
    assert cfg.deepspeed.precision == "bf16" and cfg.scaling.num_workers == 4
    assert cfg.optim.batch_size % (cfg.micro_batch() * cfg.scaling.num_workers) == 0
    # data/finetune_preprocess.py: 256 quantile bins per dimension, binary gripper.
    assert (cfg.actions.bins, cfg.actions.method) == (256, "quantile")
    assert cfg.model.freeze_vision and cfg.data.val_fraction == 0.0
    assert cfg.data.dir == load_config(jobs()["prepare"].config, CONFIGS / "prepare_finetune.yaml").output.dir


def test_finetune_prepare_keeps_every_timestep():
    prep = load_config(jobs()["prepare"].config, CONFIGS / "prepare_finetune.yaml")
    # Interval 1 and every start: a trajectory of T frames (T - 1 actions) gives T - 1 rows.
    assert prep.pairs.interval_for(prep.dataset.format) == 1 and prep.pairs.per_clip == "all"
    from conla.data.pairs import pair_starts

    assert pair_starts(38, 1, prep.pairs.per_clip) == list(range(37))


def test_stage3_7b_header_does_not_claim_the_papers_setup():
    header = "".join(
        line for line in (CONFIGS / "stage3_7b.yaml").read_text().splitlines(True) if line.startswith("#")
    )
    assert "not the paper's setup" in header and "stage3_lapa_recipe.yaml" in header
    assert "Paper-scale" not in header


@pytest.mark.parametrize("budget", ["stage1.yaml", "stage1_warp.yaml"])
@pytest.mark.parametrize("preset", ["conla", "lapa", "action", "action_visual_noinv"])
def test_the_study_budget_keeps_the_paper_warm_up_fraction_and_its_input_changes(preset, budget):
    """Every Table 3 variant trains on the same budget: reconstruction only for the paper's 5,000 of
    100,000 steps as the same fraction, and the study's model changes whatever the preset."""
    from conla.train.config import Stage1Config

    cfg = load_config(Stage1Config, CONFIGS / "study" / budget, [f"preset={preset}"])
    assert cfg.loss.warmup_steps / cfg.optim.steps == 5_000 / 100_000
    assert cfg.model.patch_norm is False and cfg.model.decoder_pixels is True
    assert cfg.model.disentangle is (preset != "lapa")
    if budget == "stage1_warp.yaml":
        m = cfg.model
        assert (m.patch_size, m.residual, m.warp, m.warp_reach, m.light) == (8, True, True, 4.0, True)
        assert cfg.loss.contrastive_scale == 0.01 and cfg.loss.center is True
