"""Stage-1 losses against loop-based implementations of the paper's equations, and the warmup schedule."""

from __future__ import annotations

import math

import pytest
import torch

from conla.models import (
    LatentActionModel,
    LossWeights,
    change_weighted_loss,
    info_nce_loss,
    lam_config,
    reconstruction_loss,
    stage1_losses,
    supervised_contrastive_loss,
)

TAU = 0.07


def _unit_rows(z: torch.Tensor) -> list[list[float]]:
    rows = []
    for sample in z.reshape(z.shape[0], -1).tolist():
        norm = math.sqrt(sum(v * v for v in sample))
        rows.append([v / norm for v in sample])
    return rows


def _dot(a: list[float], b: list[float]) -> float:
    return sum(x * y for x, y in zip(a, b, strict=True))


def ref_supcon(z: torch.Tensor, labels: list[int], tau: float, reduction: str) -> float:
    """Eq. 4 written out: loops over anchors i, positives p in P(i), denominators over A(i)."""
    zs = _unit_rows(z)
    n = len(zs)
    losses = []
    for i in range(n):
        others = [a for a in range(n) if a != i]
        positives = [p for p in others if labels[p] == labels[i]]
        if not positives:
            continue
        denom = sum(math.exp(_dot(zs[i], zs[a]) / tau) for a in others)
        total = sum(math.log(math.exp(_dot(zs[i], zs[p]) / tau) / denom) for p in positives)
        losses.append(-total / len(positives))
    if not losses:
        return 0.0
    return sum(losses) if reduction == "sum" else sum(losses) / len(losses)


def ref_info_nce(z: torch.Tensor, z_pos: torch.Tensor, tau: float, reduction: str) -> float:
    """Eq. 6 written out over Z~ = [z; z_pos], j(i) the partner of i."""
    zs = _unit_rows(torch.cat([z, z_pos]))
    n2 = len(zs)
    n = n2 // 2
    losses = []
    for i in range(n2):
        j = i + n if i < n else i - n
        denom = sum(math.exp(_dot(zs[i], zs[a]) / tau) for a in range(n2) if a != i)
        losses.append(-math.log(math.exp(_dot(zs[i], zs[j]) / tau) / denom))
    return sum(losses) if reduction == "sum" else sum(losses) / len(losses)


@pytest.mark.parametrize("reduction", ["mean", "sum"])
@pytest.mark.parametrize("tau", [TAU, 0.5])
def test_supervised_contrastive_matches_equation(reduction, tau):
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(10, 4, 8, generator=gen, dtype=torch.float64)
    labels = [0, 0, 0, 1, 1, 2, 3, 3, 3, 3]  # class 2 is a singleton: its anchor is skipped
    got = supervised_contrastive_loss(z, torch.tensor(labels), tau, reduction)
    assert got.item() == pytest.approx(ref_supcon(z, labels, tau, reduction), abs=1e-5, rel=1e-5)


@pytest.mark.parametrize("reduction", ["mean", "sum"])
@pytest.mark.parametrize("tau", [TAU, 0.5])
def test_info_nce_matches_equation(reduction, tau):
    gen = torch.Generator().manual_seed(1)
    z = torch.randn(6, 4, 8, generator=gen, dtype=torch.float64)
    z_pos = z + 0.3 * torch.randn(6, 4, 8, generator=gen, dtype=torch.float64)
    got = info_nce_loss(z, z_pos, tau, reduction)
    assert got.item() == pytest.approx(ref_info_nce(z, z_pos, tau, reduction), abs=1e-5, rel=1e-5)


def test_supervised_contrastive_singletons_give_no_nan():
    z = torch.randn(5, 4, 8, requires_grad=True)
    loss = supervised_contrastive_loss(z, torch.tensor([0, 0, 1, 2, 3]))  # three singletons
    loss.backward()
    assert torch.isfinite(loss) and loss > 0
    assert torch.isfinite(z.grad).all()


def test_supervised_contrastive_all_singletons_is_zero_with_finite_grads():
    for n in (1, 4):
        z = torch.randn(n, 4, 8, requires_grad=True)
        for reduction in ("mean", "sum"):
            loss = supervised_contrastive_loss(z, torch.arange(n), reduction=reduction)
            assert loss.item() == 0.0
            (grad,) = torch.autograd.grad(loss, z)
            assert torch.isfinite(grad).all() and (grad == 0).all()


def test_losses_are_float32_and_finite_for_bf16_inputs():
    z = torch.randn(8, 4, 64).bfloat16()
    labels = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    for loss in (supervised_contrastive_loss(z, labels), info_nce_loss(z, z.flip(0))):
        assert loss.dtype == torch.float32 and torch.isfinite(loss)


def test_bad_arguments_are_rejected():
    z = torch.randn(4, 8)
    with pytest.raises(ValueError, match="reduction"):
        supervised_contrastive_loss(z, torch.zeros(4), reduction="max")
    with pytest.raises(ValueError, match="labels"):
        supervised_contrastive_loss(z, torch.zeros(3))
    with pytest.raises(ValueError, match="z_pos"):
        info_nce_loss(z, torch.randn(3, 8))


def test_reconstruction_loss_is_mse():
    pred, target = torch.rand(2, 3, 8, 8), torch.rand(2, 3, 8, 8)
    assert reconstruction_loss(pred, target).item() == pytest.approx(((pred - target) ** 2).mean().item())


def test_change_weighted_loss_weighs_the_pixels_that_change():
    source = torch.zeros(1, 3, 8, 8)
    target = source.clone()
    target[..., 2, 3] = 1.0  # one pixel changes, as where an object arrives
    # weight 0 is plain MSE, and an error spread evenly costs the same at any weight
    pred = torch.rand(1, 3, 8, 8)
    assert change_weighted_loss(pred, target, source, 0.0).item() == pytest.approx(
        reconstruction_loss(pred, target).item()
    )
    even = target + 0.1
    assert change_weighted_loss(even, target, source, 4.0).item() == pytest.approx(0.01, rel=1e-5)
    # the same error costs far more on the changed pixel than on a still one
    on_change, elsewhere = target.clone(), target.clone()
    on_change[..., 2, 3] -= 0.5
    elsewhere[..., 5, 5] += 0.5
    assert reconstruction_loss(on_change, target) == reconstruction_loss(elsewhere, target)
    ratio = change_weighted_loss(on_change, target, source, 4.0) / change_weighted_loss(
        elsewhere, target, source, 4.0
    )
    assert ratio.item() == pytest.approx(1 + 4 * 64, rel=1e-5)  # the pixel is 64x the mean change
    # frames that do not change at all leave every weight at 1 + weight: plain MSE again
    assert change_weighted_loss(pred, source, source, 4.0).item() == pytest.approx(
        reconstruction_loss(pred, source).item()
    )


def test_stage1_losses_train_on_the_change_weighted_term_and_log_plain_mse(outputs):
    out = outputs["reverse"]
    plain = stage1_losses(out, LABELS, 0, LossWeights(warmup_steps=10))
    weighted = stage1_losses(out, LABELS, 0, LossWeights(warmup_steps=10, change_weight=4.0))
    assert weighted["mse"] == plain["mse"]
    expected = change_weighted_loss(out.pred, out.target, out.source, 4.0)
    assert weighted["mse_weighted"].item() == pytest.approx(expected.item())
    assert weighted["total"].item() == pytest.approx(
        (weighted["mse_weighted"] + weighted["vq"]).item(), rel=1e-6
    )
    assert "mse_weighted" not in plain


# ----------------------------------------------------------------------------- stage1_losses


LABELS = torch.tensor([0, 0, 1, 1])


@pytest.fixture(scope="module")
def outputs():
    torch.manual_seed(0)
    frames = torch.rand(2, 4, 3, 64, 64)
    conla = LatentActionModel(lam_config("debug"))
    lapa = LatentActionModel(lam_config("debug", disentangle=False))
    return {
        "reverse": conla(*frames, reverse=True),
        "forward_only": conla(*frames),
        "lapa": lapa(*frames, reverse=True),
    }


def test_contrastive_terms_switch_on_at_warmup(outputs):
    out = outputs["reverse"]
    w = LossWeights(warmup_steps=100)
    before = stage1_losses(out, LABELS, 99, w)
    assert before["action"].item() == 0.0 and before["visual"].item() == 0.0
    assert before["total"].item() == pytest.approx((before["mse"] + before["vq"]).item(), rel=1e-6)
    for step in (100, 101):
        after = stage1_losses(out, LABELS, step, w)
        assert after["action"] > 0 and after["visual"] > 0
        expected = after["mse"] + after["vq"] + after["action"] + after["visual"]
        assert after["total"].item() == pytest.approx(expected.item(), rel=1e-6)
    assert set(after) == {"total", "mse", "vq", "codebook", "commitment", "action", "visual"}


def test_weights_scale_and_zero_weights_switch_terms_off(outputs):
    out = outputs["reverse"]
    base = stage1_losses(out, LABELS, 10, LossWeights(warmup_steps=0))
    off = stage1_losses(out, LABELS, 10, LossWeights(action=0.0, visual=0.0, warmup_steps=0))
    assert off["action"].item() == 0.0 and off["visual"].item() == 0.0
    assert off["total"].item() == pytest.approx((base["mse"] + base["vq"]).item(), rel=1e-6)
    half = stage1_losses(out, LABELS, 10, LossWeights(action=0.5, visual=2.0, warmup_steps=0))
    expected = base["mse"] + base["vq"] + 0.5 * base["action"] + 2.0 * base["visual"]
    assert half["total"].item() == pytest.approx(expected.item(), rel=1e-6)


def test_missing_inputs_or_lapa_give_zero_contrastive_terms(outputs):
    w = LossWeights(warmup_steps=0)
    no_labels = stage1_losses(outputs["reverse"], None, 10, w)
    assert no_labels["action"].item() == 0.0 and no_labels["visual"] > 0
    no_pos = stage1_losses(outputs["forward_only"], LABELS, 10, w)
    assert no_pos["visual"].item() == 0.0 and no_pos["action"] > 0
    lapa = stage1_losses(outputs["lapa"], LABELS, 10, w)
    assert lapa["action"].item() == 0.0 and lapa["visual"].item() == 0.0
    assert lapa["total"].item() == pytest.approx((lapa["mse"] + lapa["vq"]).item(), rel=1e-6)


def test_contrastive_losses_ignore_a_bf16_autocast_region():
    gen = torch.Generator().manual_seed(2)
    z, z_pos = torch.randn(8, 4, 64, generator=gen), torch.randn(8, 4, 64, generator=gen)
    labels = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    ref = supervised_contrastive_loss(z, labels), info_nce_loss(z, z_pos)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = supervised_contrastive_loss(z, labels), info_nce_loss(z, z_pos)
    for a, b in zip(got, ref, strict=True):
        assert a.item() == pytest.approx(b.item(), rel=1e-5)


# ----------------------------------------------------------------------------- uncertain pairs

UNCERTAIN = 7


def test_uncertain_anchors_have_no_positives_but_stay_negatives_by_hand():
    # Three unit vectors at angles 0, 60 and 90 degrees: a, b of class 0, u uncertain.
    a, b, u = [1.0, 0.0], [0.5, math.sqrt(3) / 2], [0.0, 1.0]
    z = torch.tensor([a, b, u, u], dtype=torch.float64)
    labels = torch.tensor([0, 0, UNCERTAIN, UNCERTAIN])
    tau = 0.5
    s = {k: _dot(*v) / tau for k, v in {"ab": (a, b), "au": (a, u), "bu": (b, u), "uu": (u, u)}.items()}
    # Default: only a and b are anchors; each has the other as positive and both u's as negatives.
    anchor_a = -math.log(math.exp(s["ab"]) / (math.exp(s["ab"]) + 2 * math.exp(s["au"])))
    anchor_b = -math.log(math.exp(s["ab"]) / (math.exp(s["ab"]) + 2 * math.exp(s["bu"])))
    no_positive = labels == UNCERTAIN
    got = supervised_contrastive_loss(z, labels, tau, no_positive=no_positive)
    assert got.item() == pytest.approx((anchor_a + anchor_b) / 2, rel=1e-9)
    got_sum = supervised_contrastive_loss(z, labels, tau, "sum", no_positive=no_positive)
    assert got_sum.item() == pytest.approx(anchor_a + anchor_b, rel=1e-9)
    # As a class, the two u's are anchors too, each the other's positive.
    anchor_u = -math.log(math.exp(s["uu"]) / (math.exp(s["au"]) + math.exp(s["bu"]) + math.exp(s["uu"])))
    as_class = supervised_contrastive_loss(z, labels, tau)
    assert as_class.item() == pytest.approx((anchor_a + anchor_b + 2 * anchor_u) / 4, rel=1e-9)


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_uncertain_pairs_count_as_singletons(reduction):
    gen = torch.Generator().manual_seed(3)
    z = torch.randn(10, 4, 8, generator=gen, dtype=torch.float64)
    labels = [0, 0, UNCERTAIN, 1, 1, UNCERTAIN, UNCERTAIN, 2, 2, 2]
    # No positives of their own, in every denominator: the same as a label of its own each.
    singletons = [-(i + 1) if c == UNCERTAIN else c for i, c in enumerate(labels)]
    t = torch.tensor(labels)
    got = supervised_contrastive_loss(z, t, TAU, reduction, no_positive=t == UNCERTAIN)
    assert got.item() == pytest.approx(ref_supcon(z, singletons, TAU, reduction), rel=1e-9)
    assert got.item() != pytest.approx(ref_supcon(z, labels, TAU, reduction), rel=1e-3)


def test_stage1_losses_mask_uncertain_unless_configured_as_a_class(outputs):
    out = outputs["reverse"]
    labels = torch.tensor([0, 0, UNCERTAIN, UNCERTAIN])
    default = stage1_losses(out, labels, 10, LossWeights(warmup_steps=0, uncertain_id=UNCERTAIN))
    zn = torch.nn.functional.normalize(out.z_a.detach().flatten(1).double(), dim=1)
    logits = zn @ zn.t() / TAU
    # Anchors 0 and 1 (class 0): positive the other, denominator the other and both uncertain pairs.
    expected = (
        sum(
            -(logits[i, 1 - i] - torch.logsumexp(logits[i, [j for j in range(4) if j != i]], 0)).item()
            for i in (0, 1)
        )
        / 2
    )
    assert default["action"].item() == pytest.approx(expected, rel=1e-5)
    as_class = LossWeights(warmup_steps=0, uncertain_id=UNCERTAIN, uncertain_as_class=True)
    old = stage1_losses(out, labels, 10, as_class)
    assert old["action"].item() == pytest.approx(
        supervised_contrastive_loss(out.z_a, labels).item(), rel=1e-6
    )
    assert old["action"].item() != pytest.approx(default["action"].item(), rel=1e-3)
    # No uncertain id known (no classes.json): every label is an ordinary class.
    unknown = stage1_losses(out, labels, 10, LossWeights(warmup_steps=0))
    assert unknown["action"].item() == pytest.approx(old["action"].item(), rel=1e-6)


def test_no_positive_mask_must_match_the_batch():
    with pytest.raises(ValueError, match="no_positive"):
        supervised_contrastive_loss(
            torch.randn(4, 8), torch.zeros(4), no_positive=torch.zeros(3, dtype=torch.bool)
        )


def test_stage1_losses_gather_fn_sees_each_embedding_once_per_step(outputs):
    # An identity "gather" over one rank gives the ungathered losses; it is called once for the
    # embeddings (z_a, z_v, z_v_pos fused into one collective) and once for the labels.
    out = outputs["reverse"]
    calls = []

    def gather(t):
        calls.append(tuple(t.shape))
        return t

    w = LossWeights(warmup_steps=0)
    plain, gathered = stage1_losses(out, LABELS, 10, w), stage1_losses(out, LABELS, 10, w, gather)
    for key in ("total", "action", "visual"):
        assert gathered[key].item() == pytest.approx(plain[key].item(), rel=1e-6)
    per_sample = out.z_a[0].numel() + out.z_v[0].numel() + out.z_v_pos[0].numel()
    assert calls == [(4, per_sample), (4,)]
    calls.clear()
    stage1_losses(out, LABELS, 10, LossWeights(warmup_steps=100), gather)  # warm-up: no collective
    assert calls == []


def test_centred_losses_ignore_what_every_sample_shares():
    gen = torch.Generator().manual_seed(2)
    z = torch.randn(8, 4, 8, generator=gen, dtype=torch.float64)
    z_pos = z + 0.3 * torch.randn(8, 4, 8, generator=gen, dtype=torch.float64)
    labels = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    shared = 50 * torch.randn(1, 4, 8, generator=gen, dtype=torch.float64)  # far larger than the spread
    for centred in (True, False):
        supcon = [supervised_contrastive_loss(x, labels, center=centred).item() for x in (z, z + shared)]
        nce = [
            info_nce_loss(x, x_pos, center=centred).item()
            for x, x_pos in ((z, z_pos), (z + shared, z_pos + shared))
        ]
        if centred:
            assert supcon[1] == pytest.approx(supcon[0], rel=1e-9) and nce[1] == pytest.approx(
                nce[0], rel=1e-9
            )
        else:  # Eq. 4 and 6: the shared part pulls every pair together, to the one-point value log(B - 1)
            assert supcon[1] == pytest.approx(math.log(7), abs=0.05) and abs(supcon[1] - supcon[0]) > 0.1
            assert nce[1] == pytest.approx(math.log(15), abs=0.05)
    # centred, the loss of the centred embeddings is Eq. 4's
    centred = z - z.mean(0, keepdim=True)
    assert supervised_contrastive_loss(z, labels, center=True).item() == pytest.approx(
        ref_supcon(centred, labels.tolist(), TAU, "mean"), rel=1e-6
    )


@pytest.mark.parametrize("center", [False, True])
def test_only_the_centred_loss_keeps_embeddings_apart_that_cannot_tell_the_classes(center):
    """Why stage 1's Z_a collapses when the contrastive terms start (docs/ablation.md): a head whose
    inputs say nothing of the class, trained on Eq. 4 with Adam, lowers the loss by putting every
    sample at one point (the loss's value there, log(B - 1), is below that of any spread); centred,
    the one point is out of reach and the embeddings stay apart."""
    torch.manual_seed(0)
    head = torch.nn.Sequential(torch.nn.Linear(16, 32), torch.nn.GELU(), torch.nn.Linear(32, 32))
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    labels = torch.arange(4).repeat_interleave(4)
    for _ in range(300):
        loss = supervised_contrastive_loss(head(torch.randn(16, 16)), labels, center=center)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        z = torch.nn.functional.normalize(head(torch.randn(64, 16)), dim=1)
        cosine = float(((z @ z.t()).sum() - 64) / (64 * 63))
    if center:
        assert cosine < 0.7
    else:
        assert cosine > 0.9 and loss.item() == pytest.approx(math.log(15), abs=0.1)


def test_stage1_losses_centre_both_contrastive_terms_when_asked(outputs):
    out = outputs["reverse"]
    plain = stage1_losses(out, LABELS, 100, LossWeights(warmup_steps=0))
    centred = stage1_losses(out, LABELS, 100, LossWeights(warmup_steps=0, center=True))
    assert centred["action"].item() == pytest.approx(
        supervised_contrastive_loss(out.z_a, LABELS, center=True).item(), rel=1e-6
    )
    assert centred["visual"].item() == pytest.approx(
        info_nce_loss(out.z_v, out.z_v_pos, center=True).item(), rel=1e-6
    )
    assert centred["action"].item() != pytest.approx(plain["action"].item(), rel=1e-3)
