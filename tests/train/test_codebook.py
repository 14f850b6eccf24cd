"""The codebook does not collapse silently: dead codes are revived for the whole run, stage 1 warns when
few codes are live, and the local config keeps at least 6 of its 8 codes on every seed tried. Nor do
the action embeddings: stage 1 logs how alike they are and whether the decoder reads its latent."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conla.config import ConfigError, load_config
from conla.models.lam import LatentActionModel, lam_config
from conla.train.config import Stage1Config
from conla.train.stage1 import codebook_warning, embedding_warning, latent_diagnostics, live_codes
from tests.conftest import REPO

LOCAL = REPO / "configs" / "local" / "stage1.yaml"


def test_live_codes_and_the_collapse_warning():
    cfg = load_config(Stage1Config, LOCAL)
    quantizer = LatentActionModel(lam_config("debug")).quantizer
    quantizer.usage_ema.copy_(torch.tensor([0.5, 0.2, 0.1, 0.1, 0.05, 0.03, 0.02, 0.0]))
    assert live_codes(quantizer) == 6  # at least the dead-code threshold (0.03)
    assert codebook_warning({"codebook/live_codes": 6}, cfg) is None  # 6 >= 0.75 x 8
    warning = codebook_warning({"codebook/live_codes": 5}, cfg)
    assert warning and "5 of 8 codes live" in warning and "log.min_live_codes=0.75" in warning
    quiet = load_config(Stage1Config, LOCAL, ["log.min_live_codes=0.5"])
    assert codebook_warning({"codebook/live_codes": 5}, quiet) is None
    with pytest.raises(ConfigError, match="min_live_codes"):
        load_config(Stage1Config, LOCAL, ["log.min_live_codes=1.5"])


def test_the_latent_diagnostics_tell_a_collapsed_latent_from_a_used_one():
    torch.manual_seed(0)
    model = LatentActionModel(lam_config("debug")).eval()
    with torch.no_grad():  # weights far from the small initial ones, so the decoder reads the tokens
        for param in model.parameters():
            param.normal_(0, 0.3)
    o_t, o_tk = torch.rand(8, 3, 64, 64), torch.rand(8, 3, 64, 64)
    model.start_codebook(o_t, o_tk)  # codes on these pairs' inputs: the pairs get different codes
    with torch.no_grad():
        out = model(o_t, o_tk)
    assert len(out.indices.unique()) > 1
    live = latent_diagnostics(model, o_t, o_tk, out)
    assert -1.0 < live["latent/z_a_cosine"] < 0.95
    flat = out.z_a.flatten(1)
    assert live["latent/z_a_norm"] == pytest.approx(float(flat.norm(dim=1).mean()), rel=1e-6)
    assert 0.1 * live["latent/z_a_norm"] < live["latent/z_a_spread"] <= 2 * live["latent/z_a_norm"]
    own = float(((out.pred - o_tk) ** 2).mean())
    other = float(((model.decode(o_t, out.quant.quantized.roll(4, 0)) - o_tk) ** 2).mean())
    assert live["loss/mse_other_latent"] == pytest.approx(other, rel=1e-6)  # half a batch away
    assert abs(other - own) > 1e-4 * own  # other tokens, another reconstruction

    # Every pair with the same action embedding and tokens: cosine 1, and another pair's tokens
    # decode exactly what the pair's own do.
    out.z_a = out.z_a[:1].expand_as(out.z_a)
    out.quant.quantized = out.quant.quantized[:1].expand_as(out.quant.quantized)
    same = latent_diagnostics(model, o_t, o_tk, out)
    assert same["latent/z_a_cosine"] == pytest.approx(1.0, abs=1e-5)
    assert same["latent/z_a_spread"] == pytest.approx(0.0, abs=1e-6) and same["latent/z_a_norm"] > 0
    own = float(((model.decode(o_t, out.quant.quantized) - o_tk) ** 2).mean())
    assert same["loss/mse_other_latent"] == pytest.approx(own, rel=1e-6)
    assert latent_diagnostics(model, o_t[:1], o_tk[:1], model(o_t[:1], o_tk[:1])) == {}


def test_the_embedding_collapse_warning_waits_for_the_action_loss():
    cfg = load_config(Stage1Config, LOCAL)
    warmup = cfg.loss.warmup_steps
    collapsed = {"latent/z_a_cosine": 0.99}
    assert embedding_warning(collapsed, cfg, warmup - 1) is None  # reconstruction only: nothing to warn
    warning = embedding_warning(collapsed, cfg, warmup)
    assert warning and "0.990" in warning and "log.max_z_a_cosine=0.95" in warning
    assert embedding_warning({"latent/z_a_cosine": 0.5}, cfg, warmup) is None
    lapa = load_config(Stage1Config, LOCAL, ["preset=lapa"])  # no action loss, no action head
    assert embedding_warning(collapsed, lapa, warmup) is None
    with pytest.raises(ConfigError, match="max_z_a_cosine"):
        load_config(Stage1Config, LOCAL, ["log.max_z_a_cosine=2"])


def test_the_contrastive_scale_scales_every_variant_alike():
    from conla.train.stage1 import Stage1Step

    def weights(*overrides: str) -> tuple[float, float]:
        step = Stage1Step(load_config(Stage1Config, LOCAL, list(overrides)))
        return step.weights.action, step.weights.visual

    assert weights("preset=conla") == (1.0, 1.0)  # the paper's loss
    assert weights("preset=conla", "loss.contrastive_scale=0.01") == (0.01, 0.01)
    assert weights("preset=action", "loss.contrastive_scale=0.01") == (0.01, 0.0)
    assert weights("preset=lapa", "loss.contrastive_scale=0.01") == (0.0, 0.0)
    cfg = load_config(Stage1Config, LOCAL, ["loss.contrastive_scale=0"])
    assert (
        embedding_warning({"latent/z_a_cosine": 0.99}, cfg, cfg.loss.warmup_steps) is None
    )  # no action loss
    with pytest.raises(ConfigError, match="contrastive_scale"):
        load_config(Stage1Config, LOCAL, ["loss.contrastive_scale=-1"])


def test_the_change_weight_reaches_the_loss_and_a_negative_one_fails_before_any_work():
    from conla.train.stage1 import Stage1Step

    step = Stage1Step(load_config(Stage1Config, LOCAL, ["loss.change_weight=4"]))
    assert step.weights.change_weight == 4.0
    assert Stage1Step(load_config(Stage1Config, LOCAL, [])).weights.change_weight == 0.0  # plain MSE
    with pytest.raises(ConfigError, match="change_weight"):
        load_config(Stage1Config, LOCAL, ["loss.change_weight=-1"])


def test_three_seeds_default_to_the_data_seed_and_stay_out_of_the_export():
    cfg = load_config(Stage1Config, LOCAL, ["data.seed=4"])
    assert cfg.seeds() == {"data": 4, "model": 4, "sampler": 4}
    cfg = load_config(Stage1Config, LOCAL, ["data.seed=4", "model.seed=7", "data.sampler_seed=9"])
    assert cfg.seeds() == {"data": 4, "model": 7, "sampler": 9}
    assert "seed" not in cfg.model.to_dict()  # an export of either seed loads into the same model
    with pytest.raises(ConfigError, match="sampler_seed"):
        load_config(Stage1Config, LOCAL, ["data.sampler_seed=-1"])


@pytest.fixture(scope="module")
def pipeline(ray_cluster, tmp_path_factory):
    """The local pipeline's config, with its sample (24 clips, seed 0) prepared as it prepares it."""
    from conla.data.prepare import prepare
    from conla.data.sample import generate_sample
    from conla.pipeline import PipelineConfig

    root = tmp_path_factory.mktemp("pipeline")
    cfg = load_config(PipelineConfig, REPO / "configs" / "local" / "pipeline.yaml", [f"output.dir={root}"])
    generate_sample(
        cfg.sample_dir(), clips=cfg.sample.clips, seed=cfg.sample.seed, corrupt=cfg.sample.corrupt
    )
    prep = cfg.prepare_config("ssv2")
    prep.tracking.enabled = False
    prepare(prep)
    return cfg


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 3, 5])
def test_the_pipeline_stage1_keeps_six_codes_on_every_seed(pipeline, seed, tmp_path, tracking_uri):
    """The stage 1 of `make pipeline`, on its data, with another seed. Seed 3 kept 5 live codes
    (perplexity 3.2) when dead codes were revived during warm-up only."""
    from conla.config import build, deep_merge
    from conla.data.frames import frames_to_tensor
    from conla.eval.data import iter_frames, read_pairs
    from conla.models.io import load_lam
    from conla.train.stage1 import run_stage1

    overrides = {
        "data": {"seed": seed},
        "output": {"dir": str(tmp_path / "stage1")},
        "tracking": {"uri": tracking_uri},
        "log": {"images_every": 0},
    }
    cfg = build(Stage1Config, deep_merge(pipeline.stage1_config().to_dict(), overrides))
    result = run_stage1(cfg)
    assert result.warning is None, result.warning
    assert result.metrics["codebook/live_codes"] >= 6
    model = load_lam(result.export_dir).eval()
    pairs = read_pairs(cfg.data.dir, 10_000, 0)
    codes = []
    for _, a, b in iter_frames(cfg.data.dir, pairs, 64):
        codes.append(model.latent_actions(frames_to_tensor(a, "cpu"), frames_to_tensor(b, "cpu")).numpy())
    codes = np.concatenate(codes)
    assert len(np.unique(codes)) >= 6, np.unique(codes, return_counts=True)
    assert len({tuple(c) for c in codes.tolist()}) > 10


@pytest.mark.slow
def test_a_rerun_with_the_same_seeds_gives_the_same_model_and_another_model_seed_another(
    ray_cluster, prepared, tmp_path, tracking_uri
):
    from conla.models.io import read_export
    from conla.train.stage1 import run_stage1

    def train(name: str, *overrides: str) -> dict[str, torch.Tensor]:
        cfg = load_config(
            Stage1Config,
            LOCAL,
            [
                f"data.dir={prepared}",
                "optim.steps=20",
                "loss.warmup_steps=10",
                "checkpoint.every=20",
                "log.every=10",
                "log.images_every=0",
                f"output.dir={tmp_path / name}",
                f"tracking.uri={tracking_uri}",
                *overrides,
            ],
        )
        return read_export(run_stage1(cfg).export_dir, "conla-lam")["state_dict"]

    # One worker holds every pair; with several, the streaming split decides which worker gets which.
    one = ("data.seed=1", "scaling.num_workers=1", "scaling.cpus_per_worker=1")
    first, again = train("a", *one), train("b", *one)
    assert first.keys() == again.keys()
    assert all(torch.equal(first[k], again[k]) for k in first), "a CPU rerun with the same seeds differs"
    other = train("c", *one, "model.seed=2")  # the same batches, another initialisation
    assert not torch.equal(first["quantizer.codebook"], other["quantizer.codebook"])
