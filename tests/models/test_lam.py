"""The latent action model: config, shapes, order sensitivity, quantizer, gradients, and an overfit check."""

from __future__ import annotations

import pytest
import torch

from conla.models import (
    LAMConfig,
    LatentActionModel,
    LossWeights,
    VectorQuantizer,
    lam_config,
    stage1_losses,
)
from conla.models.lam import warp
from conla.models.quantizer import lapa_replacement_due

LABELS = torch.tensor([0, 0, 1, 1])


def _model(seed: int = 0, **overrides) -> LatentActionModel:
    torch.manual_seed(seed)
    return LatentActionModel(lam_config("debug", **overrides))


def _frames(n: int = 4, size: int = 64, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, size, size, generator=gen), torch.rand(n, 3, size, size, generator=gen)


# ----------------------------------------------------------------------------- config


def test_presets_and_overrides():
    assert lam_config() == LAMConfig()
    debug = lam_config("debug", codebook_size=16)
    assert (debug.image_size, debug.width, debug.codebook_size) == (64, 64, 16)
    assert set(LAMConfig.PRESETS) >= {"paper", "debug", "mid"}


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(image_size=100), "image_size"),
        (dict(width=66), "heads"),
        (dict(width=35, heads=5), "even"),
        (dict(quantizer="fsq"), "quantizer"),
        (dict(dropout=1.0), "dropout"),
        (dict(temporal_layers=0), "temporal_layers"),
    ],
)
def test_invalid_configs_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        lam_config("debug", **kwargs)


def test_unknown_preset_and_field_name_the_choices():
    with pytest.raises(ValueError, match="paper, debug, mid"):
        lam_config("huge")
    with pytest.raises(ValueError, match="unknown LAMConfig field"):
        lam_config("debug", widht=32)


def test_too_many_tokens_for_the_grid_is_rejected():
    with pytest.raises(ValueError, match="num_tokens"):
        lam_config("debug", num_tokens=10)  # 2x5 regions on a 4x4 patch grid
    assert lam_config("debug", num_tokens=8).num_tokens == 8


def test_odd_width_is_fine_without_disentangle():
    cfg = lam_config("debug", width=35, heads=5, disentangle=False)
    out = LatentActionModel(cfg)(*_frames(2))
    assert out.z_a.shape == (2, 4, 32)  # LAPA: the difference lives in the quantizer's 32 dims
    assert out.pred.shape == (2, 3, 64, 64)


# ----------------------------------------------------------------------------- shapes


def test_debug_shapes():
    model = _model()
    o_t, o_tk = _frames(3)
    out = model(o_t, o_tk, reverse=True)
    assert out.pred.shape == (3, 3, 64, 64)
    assert out.target is o_tk
    for z in (out.z, out.z_a, out.z_v, out.z_v_pos):
        assert z.shape == (3, 4, 64)
    assert out.indices.shape == (3, 4) and out.indices.dtype == torch.int64
    assert out.quant.quantized.shape == (3, 4, 64)
    assert out.quant.z_e.shape == (3, 4, 32)
    assert model(o_t, o_tk).z_v_pos is None


def test_wrong_frame_size_is_a_clear_error():
    model = _model()
    with pytest.raises(ValueError, match=r"\(B, 3, 64, 64\)"):
        model(*_frames(2, size=32))
    with pytest.raises(ValueError, match="not both"):
        model(*_frames(2), reverse=True, second_view=_frames(2))


def test_paper_preset_on_meta_device():
    with torch.device("meta"):
        model = LatentActionModel(lam_config("paper"))
        o_t = torch.empty(2, 3, 256, 256)
        out = model(o_t, o_t, reverse=True)
    assert out.pred.shape == (2, 3, 256, 256)
    assert out.z_a.shape == out.z_v_pos.shape == (2, 4, 1024)
    assert out.quant.z_e.shape == (2, 4, 32)
    info = model.param_groups_info()
    print("paper preset parameters:", info)
    assert info["action_head"] == info["visual_head"] == 512 * 1024 + 1024 + 1024 * 1024 + 1024
    assert info["quantizer"] == 1024 * 32 + 32 + 8 * 32 + 32 * 1024 + 1024
    assert sum(v for k, v in info.items() if k != "total") == info["total"]
    assert 300e6 < info["total"] < 400e6


def _lapa(seed: int = 0, preset: str = "debug", **overrides) -> LatentActionModel:
    from conla.train.config import Stage1Config

    torch.manual_seed(seed)
    model = Stage1Config.PRESETS["lapa"]["model"]
    return LatentActionModel(lam_config(preset, **model, **overrides))


def test_lapa_preset_on_meta_device_has_lapas_shapes():
    with torch.device("meta"):
        model = _lapa(preset="paper")
        o_t = torch.empty(2, 3, 256, 256)
        out = model(o_t, o_t, reverse=True)
    assert model.action_head is None and model.decoder.token_pos is None
    assert model.quantizer.mode == "nsvq" and model.cfg.code_replacement == "lapa"
    # Per-frame tokens (B, 64, 1024) -> project_in to 32 -> conv stack 8x8 -> 4x4 -> 2x2 -> 4 tokens of 32.
    convs = [m for m in model.encoder.downsample if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.kernel_size, c.stride) for c in convs] == [
        (32, (3, 3), (2, 2)),
        (32, (3, 3), (1, 1)),
    ]
    assert out.z.shape == out.z_a.shape == out.quant.z_e.shape == (2, 4, 32)
    assert out.z_v is None and out.z_v_pos is None
    assert out.quant.quantized.shape == (2, 4, 1024) and out.pred.shape == (2, 3, 256, 256)
    # No project_in in the quantizer (the encoder already projected), project_out 32 -> 1024.
    assert model.param_groups_info()["quantizer"] == 8 * 32 + 32 * 1024 + 1024


def test_stage1_lapa_preset_builds_lapas_model_at_any_size():
    from conla.config import load_config
    from conla.train.config import Stage1Config

    for size in ("paper", "debug"):
        cfg = load_config(Stage1Config, "configs/local/stage1.yaml", ["preset=lapa", f"model.preset={size}"])
        lam = cfg.model
        assert (lam.disentangle, lam.quantizer, lam.code_replacement, lam.token_positions) == (
            False,
            "nsvq",
            "lapa",
            False,
        )
        assert (cfg.loss.action, cfg.loss.visual) == (0.0, 0.0)
        assert lam.image_size == (256 if size == "paper" else 64)
    conla = load_config(Stage1Config, "configs/local/stage1.yaml", ["preset=conla"]).model
    assert (conla.disentangle, conla.quantizer, conla.code_replacement) == (True, "vq", "ema")


def test_every_lam_field_is_a_stage1_key_that_reaches_the_model(tmp_path):
    from conla.config import load_config
    from conla.train.config import Stage1Config

    config = tmp_path / "stage1.yaml"
    config.write_text("model:\n  preset: debug\n  dropout: 0.1\n  commitment: 0.5\n  mlp_ratio: 2.0\n")
    overrides = ["model.usage_decay=0.8", "model.dead_code_threshold=0.05"]
    model = LatentActionModel(load_config(Stage1Config, config, overrides).model)
    block = model.encoder.spatial[0]
    assert block.attn.dropout == 0.1 and block.mlp[2].p == 0.1
    assert block.mlp[0].out_features == 2 * 64  # mlp_ratio x the debug width
    q = model.quantizer
    assert (q.commitment, q.usage_decay, q.dead_code_threshold) == (0.5, 0.8, 0.05)
    assert load_config(Stage1Config).model == lam_config("debug")  # the default is the debug preset


def test_a_model_preset_gives_its_values_under_the_given_keys(tmp_path):
    from conla.config import build, load_config, save_config
    from conla.train.config import Stage1Config

    cfg = load_config(Stage1Config, "configs/local/stage1.yaml", ["model.preset=paper", "model.width=512"])
    assert cfg.model == lam_config("paper", width=512)
    assert (cfg.model.preset, cfg.model.image_size, cfg.model.heads) == ("paper", 256, 16)
    # The saved config keeps the name and every value, and reloads to the same config.
    again = load_config(Stage1Config, save_config(cfg, tmp_path / "config.yaml"))
    assert again == cfg and again.model.preset == "paper"
    # A preset of the whole config sets model keys, which win over the model's own preset.
    lapa = build(Stage1Config, {"preset": "lapa", "model": {"preset": "mid"}})
    assert (lapa.model.image_size, lapa.model.quantizer, lapa.model.disentangle) == (128, "nsvq", False)


def test_an_unknown_model_preset_names_the_known_ones():
    from conla.config import ConfigError, load_config
    from conla.train.config import Stage1Config

    with pytest.raises(ConfigError, match="model.preset: must be one of 'paper', 'mid', 'debug', got 'papr'"):
        load_config(Stage1Config, None, ["model.preset=papr"])
    with pytest.raises(ConfigError, match=r"model.quantizer: .*got 'vqq' \(did you mean 'vq'\?\)"):
        load_config(Stage1Config, None, ["model.quantizer=vqq"])


def test_section_preset_names_are_their_presets():
    from typing import get_args, get_type_hints

    from conla.train.policy_config import PolicyModelConfig

    for section in (LAMConfig, PolicyModelConfig):
        assert set(get_args(get_type_hints(section)["preset"])) == set(section.PRESETS), section


def test_an_export_saves_the_values_not_the_preset_and_older_exports_load(tmp_path):
    from conla.config import build
    from conla.models.io import LAM_KIND, load_lam, read_export, save_export

    cfg = build(LAMConfig, {"preset": "mid", "codebook_size": 16})
    save_export(tmp_path / "new", LAM_KIND, cfg, LatentActionModel(cfg).state_dict())
    saved = read_export(tmp_path / "new", LAM_KIND)["config"]
    assert "preset" not in saved and saved == cfg.to_dict()
    assert load_lam(tmp_path / "new").cfg == cfg
    # The same values under another preset's name are the same model.
    assert build(LAMConfig, {"preset": "debug", **saved}) == cfg


@pytest.mark.parametrize("variant", ["lapa", "conla"])
def test_quantizer_input_is_last_minus_first_downsampled_tokens(variant):
    model = (_lapa() if variant == "lapa" else _model()).eval()
    o_t, o_tk = _frames(3)
    enc = model.encoder
    first, last = enc.frame_tokens(enc.embed(o_t), enc.embed(o_tk))
    expected = enc.action_tokens(last) - enc.action_tokens(first)
    out = model(o_t, o_tk)
    torch.testing.assert_close(out.z, expected, atol=1e-6, rtol=1e-5)
    if variant == "lapa":  # the difference is the quantizer's input itself
        torch.testing.assert_close(out.quant.z_e, expected, atol=1e-6, rtol=1e-5)
    else:  # ConLA: the difference is Z, split and passed through the heads before quantization
        torch.testing.assert_close(out.quant.z_e, model.quantizer.project_in(out.z_a), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("variant", ["lapa", "conla"])
def test_identical_frames_give_a_zero_difference(variant):
    model = (_lapa() if variant == "lapa" else _model()).eval()
    a, b = _frames(3)
    assert model.encode(a, a).z.abs().max().item() < 1e-6
    assert model.encode(a, b).z.abs().max().item() > 1e-3
    if variant == "lapa":
        assert model(a, a).quant.z_e.abs().max().item() < 1e-6


def test_nsvq_passes_gradients_to_the_encoder_and_uses_the_hard_code_at_inference():
    model = _lapa()
    o_t, o_tk = _frames(4)
    out = model(o_t, o_tk)
    hard = model.quantizer.embed(out.indices)
    assert not torch.allclose(out.quant.quantized, hard)  # training: the noise substitute, not the code
    grads = torch.autograd.grad(
        out.quant.quantized.square().sum(),
        [model.encoder.patch_embed.proj.weight, model.encoder.downsample[0].weight, model.quantizer.codebook],
    )
    assert all(g.abs().sum() > 0 for g in grads)  # encoder and codebook both learn through the noise
    model.eval()
    out = model(o_t, o_tk)
    torch.testing.assert_close(out.quant.quantized, model.quantizer.embed(out.indices))


def test_decoder_reads_detached_first_frame_patch_embeddings():
    model = _lapa()
    o_t, o_tk = _frames(2)
    q = model(o_t, o_tk).quant.quantized.detach()
    pred = model.decode(o_t, q)
    torch.testing.assert_close(pred, model.decoder(model.encoder.embed(o_t), q))
    (grad,) = torch.autograd.grad(pred.sum(), [model.encoder.patch_embed.proj.weight], allow_unused=True)
    assert grad is None  # reconstruction trains the patch embedding through the encoder only


def test_block_classes_are_declared():
    model = _model()
    kinds = {type(m) for m in model.modules()} & set(LatentActionModel.block_classes)
    assert kinds == set(LatentActionModel.block_classes)


# ----------------------------------------------------------------------------- encoder


def test_encoder_is_order_sensitive():
    model = _model().eval()
    a, b = _frames(4)
    z_ab, z_ba = model.encode(a, b).z, model.encode(b, a).z
    assert torch.equal(z_ab, model.encode(a, b).z)  # deterministic, so any difference is the order
    assert (z_ab - z_ba).norm() / z_ab.norm() > 0.1


def test_reverse_and_second_view_match_separate_encodes():
    model = _model().eval()
    o_t, o_tk = _frames(3)
    v_a, v_b = _frames(3, seed=1)
    out = model(o_t, o_tk, reverse=True)
    torch.testing.assert_close(out.z_v_pos, model.encode(o_tk, o_t).z_v, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(out.z_a, model.encode(o_t, o_tk).z_a, atol=1e-5, rtol=1e-4)
    view = model(o_t, o_tk, second_view=(v_a, v_b))
    torch.testing.assert_close(view.z_v_pos, model.encode(v_a, v_b).z_v, atol=1e-5, rtol=1e-4)


def test_latent_actions_are_the_forward_indices_and_leave_stats_alone():
    model = _model()
    o_t, o_tk = _frames(4)
    ema = model.quantizer.usage_ema.clone()
    ids = model.latent_actions(o_t, o_tk)
    assert ids.dtype == torch.int64 and ids.shape == (4, 4)
    assert torch.equal(model.quantizer.usage_ema, ema)
    assert torch.equal(ids, model.eval()(o_t, o_tk).indices)


# ----------------------------------------------------------------------------- quantizer


@pytest.mark.parametrize("mode", ["vq", "nsvq"])
def test_quantized_is_the_projected_code(mode):
    quantizer = VectorQuantizer(64, 32, 8, mode=mode)
    if mode == "nsvq":
        quantizer.eval()  # nsvq adds noise in training; eval uses the hard code
    z = torch.randn(5, 4, 64)
    out = quantizer(z)
    assert out.indices.min() >= 0 and out.indices.max() < 8
    torch.testing.assert_close(out.quantized, quantizer.embed(out.indices), atol=1e-5, rtol=1e-5)
    dist = torch.cdist(out.z_e.reshape(-1, 32), quantizer.codebook)
    assert torch.equal(out.indices.reshape(-1), dist.argmin(1))


def test_code_lookup_is_float32_under_bf16_autocast():
    torch.manual_seed(0)
    quantizer = VectorQuantizer(64, 32, 8)
    with torch.no_grad():  # many near-ties: codes close together
        quantizer.codebook.mul_(0.01)
    z = torch.randn(32, 4, 64)
    z_e = quantizer.project_in(z).detach()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ids = quantizer.nearest(z_e)
    assert torch.equal(
        ids, torch.cdist(z_e.reshape(-1, 32), quantizer.codebook.detach()).argmin(1).view(32, 4)
    )


def test_usage_ema_stays_float32_after_a_bf16_cast():
    quantizer = VectorQuantizer(64, 32, 8).bfloat16()
    quantizer(torch.randn(4, 4, 64).bfloat16())
    assert quantizer.usage_ema.dtype == torch.float32


def test_nsvq_training_output_is_noisy_but_at_the_code_distance():
    torch.manual_seed(0)
    quantizer = VectorQuantizer(64, 32, 8, mode="nsvq", all_reduce_fn=None)
    quantizer.project_out = torch.nn.Identity()  # look at the code-space vector directly
    out = quantizer(torch.randn(6, 4, 64))
    q = quantizer.codebook[out.indices]
    assert not torch.allclose(out.quantized, q)
    torch.testing.assert_close(
        (out.quantized - out.z_e).norm(dim=-1), (out.z_e - q).norm(dim=-1), atol=1e-5, rtol=1e-5
    )
    assert out.loss.item() == 0.0


def test_quantizer_none_hands_the_decoder_z_e_and_still_trains_the_codebook():
    """The diagnostic ``quantizer: none``: the decoder reads the continuous input, in training and in
    eval; the codebook learns towards it; the encoder gets no commitment pull."""
    torch.manual_seed(0)
    quantizer = VectorQuantizer(64, 32, 8, mode="none", all_reduce_fn=None)
    z = torch.randn(6, 4, 64, requires_grad=True)
    out = quantizer(z)
    torch.testing.assert_close(out.quantized, quantizer.project_out(out.z_e))
    assert out.commitment_loss.item() == 0.0
    (code_grad,) = torch.autograd.grad(out.loss, [quantizer.codebook], retain_graph=True)
    assert code_grad.abs().sum() > 0
    (z_grad,) = torch.autograd.grad(out.loss, [z], allow_unused=True)
    assert z_grad is None
    quantizer.eval()
    torch.testing.assert_close(quantizer(z).quantized, out.quantized)
    assert quantizer(z).indices.shape == (6, 4)


def test_usage_and_perplexity():
    quantizer = VectorQuantizer(64, 32, 8)
    out = quantizer(torch.randn(16, 4, 64))
    used = out.indices.unique().numel()
    assert out.usage.item() == pytest.approx(used / 8)
    assert 1.0 - 1e-6 <= out.perplexity.item() <= used + 1e-6
    # all codes equally used -> perplexity == codebook size; one code -> 1
    with torch.no_grad():
        quantizer.project_in.weight.zero_()
        quantizer.project_in.bias.copy_(quantizer.codebook[3])
    one = quantizer(torch.randn(16, 4, 64))
    assert one.usage.item() == pytest.approx(1 / 8) and one.perplexity.item() == pytest.approx(1.0)


def test_all_reduce_is_used_for_statistics_in_training_only():
    calls = []

    def all_reduce(t: torch.Tensor) -> torch.Tensor:
        calls.append(t.clone())
        return t * 3  # as if three ranks had the same batch

    quantizer = VectorQuantizer(64, 32, 8, all_reduce_fn=all_reduce)
    z = torch.randn(4, 4, 64)
    out = quantizer(z)
    assert len(calls) == 1 and calls[0].sum().item() == 16 and calls[0].shape == (8,)
    assert out.usage.item() == pytest.approx(out.indices.unique().numel() / 8)
    quantizer.eval()(z)
    assert len(calls) == 1


def test_usage_ema_tracks_use():
    quantizer = VectorQuantizer(64, 32, 8)
    with torch.no_grad():
        quantizer.project_in.weight.zero_()
        quantizer.project_in.bias.copy_(quantizer.codebook[2])
    for _ in range(200):  # EMA decay 0.99: unused codes fall from 1/8 below 0.03 after ~140 steps
        quantizer(torch.randn(4, 4, 64))
    assert quantizer.usage_ema.argmax().item() == 2
    assert quantizer.dead_codes().sum().item() == 7


def test_dead_code_replacement_changes_only_dead_codes():
    torch.manual_seed(0)
    broadcasts = []

    def broadcast(t: torch.Tensor) -> torch.Tensor:
        broadcasts.append(t.shape)
        return t

    quantizer = VectorQuantizer(64, 32, 8, dead_code_threshold=0.03, broadcast_fn=broadcast)
    with torch.no_grad():
        quantizer.usage_ema.copy_(torch.tensor([0.3, 0.01, 0.2, 0.0, 0.2, 0.29, 0.0, 0.0]))
    dead = quantizer.dead_codes().clone()
    before = quantizer.codebook.detach().clone()
    z_e = torch.randn(5, 4, 32)
    assert quantizer.replace_dead_codes(z_e) == 4
    after = quantizer.codebook.detach()
    assert torch.equal(after[~dead], before[~dead])
    assert not torch.isclose(after[dead], before[dead]).all(-1).any()
    pool = z_e.reshape(-1, 32)
    for row in after[dead]:
        assert (pool == row).all(-1).any()  # each new code is one of the batch vectors
    assert broadcasts == [(4, 32)]
    assert not quantizer.dead_codes().any()
    assert quantizer.replace_dead_codes(z_e) == 0


def test_lapa_replacement_schedule_is_lapas():
    due = [s for s in range(8000) if lapa_replacement_due(s)]
    assert due == [*range(10, 100, 10), *range(100, 1000, 100), *range(1000, 5000, 500)]


def test_lapa_replacement_copies_used_codes_and_restarts_the_counts():
    torch.manual_seed(0)
    broadcasts = []

    def broadcast(t: torch.Tensor) -> torch.Tensor:
        broadcasts.append(t.shape)
        return t

    quantizer = VectorQuantizer(32, 32, 8, mode="nsvq", broadcast_fn=broadcast)
    with torch.no_grad():  # batch 64: used codes 0, 2, 5 (at least 0.1 x 64 = 6.4 uses); the rest not
        quantizer.use_counts.copy_(torch.tensor([100.0, 6.0, 7.0, 0.0, 3.0, 50.0, 0.0, 1.0]))
    before = quantizer.codebook.detach().clone()
    assert quantizer.replace_unused_codes(batch_size=64) == 5
    after = quantizer.codebook.detach()
    used = torch.tensor([0, 2, 5])
    assert torch.equal(after[used], before[used])
    for row in after[torch.tensor([1, 3, 4, 6, 7])]:
        assert torch.isclose(row, before[used], atol=1e-6).all(-1).any()  # a copy of a used code
    assert broadcasts == [(5, 32)] and quantizer.use_counts.sum() == 0
    quantizer(torch.randn(4, 4, 32))  # training mode counts every pick
    assert quantizer.use_counts.sum() == 16
    # Enough used codes for every unused one: the first used codes in order, as LAPA.
    with torch.no_grad():
        quantizer.use_counts.copy_(torch.tensor([9.0, 9.0, 9.0, 9.0, 9.0, 9.0, 0.0, 0.0]))
    assert quantizer.replace_unused_codes(batch_size=64) == 2
    torch.testing.assert_close(quantizer.codebook[6:], quantizer.codebook[:2])


# ----------------------------------------------------------------------------- training


def _grad_norm(module: torch.nn.Module) -> float:
    return sum(p.grad.norm().item() for p in module.parameters() if p.grad is not None)


@pytest.mark.parametrize("mode", ["vq", "nsvq"])
def test_gradients_reach_every_part_past_warmup(mode):
    model = _model(quantizer=mode)
    out = model(*_frames(4), reverse=True)
    losses = stage1_losses(out, LABELS, step=10, weights=LossWeights(warmup_steps=5))
    assert losses["action"] > 0 and losses["visual"] > 0
    losses["total"].backward()
    for part in (model.encoder, model.action_head, model.visual_head, model.decoder):
        assert _grad_norm(part) > 0, part.__class__.__name__
    assert model.encoder.patch_embed.proj.weight.grad.abs().sum() > 0
    assert model.encoder.spatial_pos.grad.abs().sum() > 0
    assert model.quantizer.codebook.grad is not None and model.quantizer.codebook.grad.abs().sum() > 0


def test_visual_head_gets_a_gradient_before_warmup():
    # Data-parallel wrappers expect every parameter to get a gradient; before warmup it is zero.
    model = _model()
    out = model(*_frames(4))
    stage1_losses(out, LABELS, step=0, weights=LossWeights())["total"].backward()
    assert all(p.grad is not None for p in model.parameters())
    assert _grad_norm(model.visual_head) == 0


def test_lapa_forward_backward():
    model = _model(disentangle=False)
    assert model.action_head is None and model.visual_head is None
    out = model(*_frames(4), reverse=True)
    assert out.z_v is None and out.z_v_pos is None and torch.equal(out.z_a, out.z)
    losses = stage1_losses(out, LABELS, step=10, weights=LossWeights(warmup_steps=0))
    assert losses["action"].item() == 0.0 and losses["visual"].item() == 0.0
    losses["total"].backward()
    assert _grad_norm(model.encoder) > 0 and _grad_norm(model.decoder) > 0
    info = model.param_groups_info()
    assert info["action_head"] == info["visual_head"] == 0


def test_overfits_a_tiny_batch():
    model = _model()
    o_t, o_tk = _frames(4)
    o_tk = torch.roll(o_t, shifts=8, dims=-1) * 0.5 + o_tk * 0.5  # some structure relating the frames
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    weights = LossWeights(warmup_steps=0)
    first = None
    for step in range(50):
        out = model(o_t, o_tk, reverse=True)
        losses = stage1_losses(out, LABELS, step, weights)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
        if step < 10:  # the trainer's warmup-only dead-code replacement
            model.replace_dead_codes(out.quant.z_e)
        first = losses["mse"].item() if first is None else first
    final = stage1_losses(model(o_t, o_tk), None, 0, weights)["mse"].item()
    assert final < 0.5 * first, (first, final)


def test_a_residual_decoder_predicts_the_change_added_to_o_t():
    torch.manual_seed(0)
    model = LatentActionModel(lam_config("debug", residual=True)).eval()
    o_t, o_tk = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    torch.nn.init.zeros_(model.decoder.head.weight)
    torch.nn.init.zeros_(model.decoder.head.bias)
    out = model(o_t, o_tk)
    assert torch.equal(out.pred, o_t)  # no predicted change: O_t itself (copying costs nothing to learn)
    q = model.quantize(model.encode(o_t, o_tk).z_a).quantized
    assert torch.equal(model.decode(o_t, q), o_t)  # the transplant's path too
    plain = LatentActionModel(lam_config("debug")).eval()
    plain.load_state_dict(model.state_dict())
    assert plain(o_t, o_tk).pred.abs().max() == 0  # without it the same weights predict zeros


def test_warp_reads_each_pixel_at_its_offset():
    image = torch.rand(2, 3, 16, 16)
    offset = torch.zeros(2, 2, 16, 16)
    offset[:, 0] = 2.0  # dx: every output pixel reads two columns to its right
    offset[:, 1] = -1.0  # dy: and one row up
    out = warp(image, offset)
    torch.testing.assert_close(out[:, :, 1:, :-2], image[:, :, :-1, 2:])
    torch.testing.assert_close(out[:, :, 1:, -1], image[:, :, :-1, -1])  # past the edge: the border pixel
    torch.testing.assert_close(warp(image, torch.zeros_like(offset)), image)


def test_warp_reach_lets_an_offset_find_an_object_several_pixels_away():
    image = torch.zeros(1, 3, 32, 32)
    image[..., 14:18, 20:24] = 1.0  # a 4 px object; the pixel at (16, 10) is 10 px to its left
    offset = torch.zeros(1, 2, 32, 32, requires_grad=True)
    for reach, finds in ((0.0, False), (4.0, True)):
        out = warp(image, offset, reach)
        torch.testing.assert_close(out, warp(image, offset.detach()))  # the value is plain sampling's
        (grad,) = torch.autograd.grad(-out[0, :, 16, 10].sum(), offset)  # "make this pixel bright"
        if finds:
            assert grad[0, 0, 16, 10] < 0  # a step against the gradient: read further right, at the object
        else:
            assert grad[0, :, 16, 10].abs().max() == 0  # plain sampling sees only the flat background


def test_a_warp_decoder_starts_as_the_residual_one_and_can_move_the_frame():
    torch.manual_seed(0)
    model = LatentActionModel(lam_config("debug", residual=True, warp=True)).eval()
    assert model.decoder.flow.weight.abs().max() == 0  # no offset at the start
    o_t, o_tk = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    residual = LatentActionModel(lam_config("debug", residual=True)).eval()
    residual.load_state_dict({k: v for k, v in model.state_dict().items() if "decoder.flow" not in k})
    torch.testing.assert_close(model(o_t, o_tk).pred, residual(o_t, o_tk).pred)
    # A pair whose second frame is the first moved 3 px left: with no change drawn and every offset
    # at +3 px, the decoder predicts it exactly (but for the 3 columns that enter at the border).
    moved = torch.roll(o_t, shifts=-3, dims=3)
    torch.nn.init.zeros_(model.decoder.head.weight)
    torch.nn.init.zeros_(model.decoder.head.bias)
    with torch.no_grad():
        model.decoder.flow.bias.view(2, -1)[0] = 3.0
    pred = model(o_t, moved).pred
    torch.testing.assert_close(pred[..., :-3], moved[..., :-3])
    assert (
        residual(o_t, moved).pred - moved
    ).abs().mean() > 0.1  # the residual decoder would have to draw it
    q = model.quantize(model.encode(o_t, moved).z_a).quantized
    torch.testing.assert_close(model.decode(o_t, q)[..., :-3], moved[..., :-3])  # the transplant's path too


def test_warp_needs_the_residual_decoder():
    with pytest.raises(ValueError, match="warp: .* needs residual=true"):
        lam_config("debug", warp=True)
    with pytest.raises(ValueError, match="warp_reach: must be >= 0"):
        lam_config("debug", residual=True, warp=True, warp_reach=-1.0)


def test_a_light_model_takes_the_scene_wide_brightness_change_from_the_next_frame():
    torch.manual_seed(0)
    model = LatentActionModel(lam_config("debug", residual=True, light=True)).eval()
    torch.nn.init.zeros_(model.decoder.head.weight)
    torch.nn.init.zeros_(model.decoder.head.bias)
    o_t = 0.2 + 0.6 * torch.rand(2, 3, 64, 64)
    gain = torch.tensor([1.3, 0.8, 1.1]).view(1, 3, 1, 1)
    o_tk = o_t * gain  # the same frame, another light: nothing moved
    # Predicting no change, the residual light model draws the brighter frame: the latent need not.
    assert torch.allclose(model(o_t, o_tk).pred, o_tk, atol=1e-3)
    q = model.quantize(model.encode(o_t, o_tk).z_a).quantized
    assert torch.allclose(model.decode(o_t, q, o_tk), o_tk, atol=1e-3)
    assert torch.equal(model.decode(o_t, q), o_t)  # without light_from: O_t's light (a transplant)
    plain = LatentActionModel(lam_config("debug", residual=True)).eval()
    plain.load_state_dict(model.state_dict())
    assert torch.equal(plain(o_t, o_tk).pred, o_t)  # the same weights without it keep O_t's light
    assert torch.equal(plain.decode(o_t, q, o_tk), o_t)


def test_a_codebook_started_on_the_inputs_tells_pairs_apart():
    torch.manual_seed(0)
    model = LatentActionModel(lam_config("debug")).eval()
    o_t = torch.rand(16, 3, 64, 64)
    o_tk = (o_t + 0.2 * torch.rand_like(o_t)).clamp(0, 1)
    assert model.latent_actions(o_t, o_tk).unique().numel() == 1  # random codes: one latent action
    model.start_codebook(o_t, o_tk)
    assert model.latent_actions(o_t, o_tk).unique().numel() > 4


def test_without_the_patch_norm_the_embedding_keeps_each_patch_brightness():
    torch.manual_seed(0)
    dark = torch.full((1, 3, 64, 64), 0.2)
    bright = torch.full((1, 3, 64, 64), 0.8)
    lapa = LatentActionModel(lam_config("debug")).eval()
    ours = LatentActionModel(lam_config("debug", patch_norm=False)).eval()
    # LAPA's LayerNorm over each patch's pixels: two flat frames of any colour embed the same
    assert torch.allclose(lapa.encoder.embed(dark), lapa.encoder.embed(bright))
    assert not torch.allclose(ours.encoder.embed(dark), ours.encoder.embed(bright), atol=1e-3)
    assert "encoder.patch_embed.norm_in.weight" not in ours.state_dict()


def test_decoder_pixels_feed_o_t_raw_patches_to_the_decoder_queries():
    torch.manual_seed(0)
    model = LatentActionModel(lam_config("debug", decoder_pixels=True)).eval()
    o_t, o_tk = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    q = model.quantize(model.encode(o_t, o_tk).z_a).quantized
    emb = model.encoder.embed(o_t)
    pred = model.decoder(emb, q, o_t)
    assert torch.equal(model.decode(o_t, q), pred)  # the transplant's path reads the same pixels
    assert not torch.allclose(model.decoder(emb, q, 1 - o_t), pred)  # the pixels, not only the embedding
    with pytest.raises(ValueError, match="decoder_pixels is on, so forward needs o_t"):
        model.decoder(emb, q)
    torch.nn.init.zeros_(model.decoder.pixels.weight)
    torch.nn.init.zeros_(model.decoder.pixels.bias)
    plain = LatentActionModel(lam_config("debug")).eval()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if "decoder.pixels" not in k})
    assert torch.allclose(
        plain.decode(o_t, q), model.decode(o_t, q), atol=1e-6
    )  # a zero projection adds nothing
