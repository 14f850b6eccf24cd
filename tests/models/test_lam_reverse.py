"""The reversed pair reuses the forward pair's spatial tokens: the same losses and gradients as
encoding it from scratch (the computation before the reuse, which the stage-1 benchmark times against
the reuse), on the same weights and batch."""

from __future__ import annotations

import copy

import pytest
import torch

from benchmarks.bench_stage1 import forward_from_scratch
from conla.models import LatentActionModel, LossWeights, lam_config, stage1_losses


def _losses_and_grads(model, o_t, o_tk, labels, forward):
    torch.manual_seed(7)  # the same NSVQ noise in both
    losses = stage1_losses(forward(model, o_t, o_tk), labels, 1, LossWeights(warmup_steps=0))
    losses["total"].backward()
    grads = {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}
    return {k: v.detach() for k, v in losses.items() if torch.is_tensor(v)}, grads


@pytest.mark.parametrize(
    "preset, batch, overrides",
    [
        ("debug", 4, {}),
        ("debug", 4, {"quantizer": "nsvq", "residual": True, "decoder_pixels": True}),
        ("mid", 2, {}),
        # The paper preset's shapes (256 px, 8x8 patches of 32 px, 16 heads) with fewer and narrower
        # layers, so that two steps take seconds on a CPU.
        ("paper", 2, {"width": 256, "spatial_layers": 2, "temporal_layers": 2, "decoder_layers": 1}),
    ],
)
def test_reversed_pair_reusing_spatial_tokens_gives_the_same_losses_and_gradients(preset, batch, overrides):
    torch.manual_seed(0)
    model = LatentActionModel(lam_config(preset, **overrides))
    size = model.cfg.image_size
    gen = torch.Generator().manual_seed(1)
    o_t, o_tk = (
        torch.rand(batch, 3, size, size, generator=gen),
        torch.rand(batch, 3, size, size, generator=gen),
    )
    labels = torch.arange(batch) % max(1, batch // 2)
    reference = copy.deepcopy(model)

    new_losses, new_grads = _losses_and_grads(model, o_t, o_tk, labels, lambda m, a, b: m(a, b, reverse=True))
    old_losses, old_grads = _losses_and_grads(reference, o_t, o_tk, labels, forward_from_scratch)

    assert new_losses.keys() == old_losses.keys()
    assert new_losses["visual"] > 0  # the reversed pair's InfoNCE term is in the step
    for name in old_losses:
        torch.testing.assert_close(new_losses[name], old_losses[name], atol=1e-6, rtol=1e-6, msg=name)
    assert new_grads.keys() == old_grads.keys()
    assert any(n.startswith("encoder.spatial") for n in new_grads)  # the reused part is trained
    for name in old_grads:
        torch.testing.assert_close(new_grads[name], old_grads[name], atol=1e-6, rtol=1e-5, msg=name)
