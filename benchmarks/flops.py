"""Matmul FLOPs of one stage-1 training step of the latent action model, from its shapes alone.

MFU (model FLOPs utilization) on a GPU is ``lam_step_flops(cfg, batch) / step_seconds / peak``. The
count is the usual one: every matrix product ``(m x k) @ (k x n)`` costs ``2 m k n`` FLOPs (the patch
embeddings are convolutions with stride = kernel, i.e. matmuls too), attention costs ``QK^T`` plus
``AV`` at full (unmasked) size, and the training step is three forward passes (the backward pass costs
about twice the forward). Norms, activations, softmax, pooling and the optimizer are left out: they are
memory-bound and a few percent of the work at the paper preset.

``forward_flops`` is checked against ``torch.utils.flop_counter.FlopCounterMode`` on small presets
(tests/test_benchmarks.py) and, in ``benchmarks/gpu_bench.py --dry-run``, on the paper preset on the
meta device.

Where each forward's work goes (B pairs, reverse=True as ConLA trains after warm-up: the reversed
pair goes through the encoder's temporal part with the original, so it sees E = 2B pairs; its patch
embeddings and spatial tokens are those of the forward pair's frames, so 2B frames are embedded and
go through the spatial transformer either way):

- encoder: patch embedding of 2B frames; ``spatial_layers`` blocks over 2B sequences of P patches;
  ``temporal_layers`` causal blocks over E*P sequences of 2 frames; the projection to ``action_dim``
  (LAPA: width -> code_dim) and the conv stack down to the T tokens, on 2E frames' tokens
- heads: action head on B x T tokens (d/2 -> d -> d), visual head on E x T tokens
- quantizer: action_dim -> code_dim (none when they are equal, LAPA), the distance to the codebook,
  code_dim -> d on B x T tokens
- decoder: ``decoder_layers`` blocks of self-attention over the P patch embeddings of O_t,
  cross-attention to the T tokens and an MLP; a linear head to patch pixels
- losses: the B x B (supervised contrastive) and 2B x 2B (InfoNCE) similarity products
"""

from __future__ import annotations

from typing import Any


def _block(n: int, s: int, d: int, hidden: int) -> int:
    """A pre-norm self-attention block over ``n`` sequences of ``s`` tokens of width ``d``."""
    tokens = n * s
    linear = 2 * tokens * d * (d + 2 * d + d)  # q, kv, proj
    attention = 2 * 2 * n * s * s * d  # QK^T and AV, all heads together
    mlp = 2 * 2 * tokens * d * hidden
    return linear + attention + mlp


def _downsample(cfg: Any) -> int:
    """FLOPs of the conv stack on one frame's token grid: ``2 x out positions x C_out x C_in x kernel``."""
    import torch

    from conla.models.blocks import Downsample
    from conla.models.lam import pool_shape

    with torch.device("meta"):
        stack = Downsample(cfg.action_dim, cfg.grid, pool_shape(cfg.num_tokens))
    flops, size = 0, (cfg.grid, cfg.grid)
    for conv in (m for m in stack if isinstance(m, torch.nn.Conv2d)):
        (kh, kw), (sh, sw), (ph, pw) = conv.kernel_size, conv.stride, conv.padding
        size = ((size[0] + 2 * ph - kh) // sh + 1, (size[1] + 2 * pw - kw) // sw + 1)
        flops += 2 * size[0] * size[1] * conv.out_channels * conv.in_channels * kh * kw
    return flops


def forward_flops(
    cfg: Any,
    batch: int,
    reverse: bool = True,
    losses: bool = True,
    detail: bool = False,
    reuse_spatial: bool = True,
) -> int | dict[str, int]:
    """Matmul FLOPs of one forward pass of ``LatentActionModel(cfg)`` on ``batch`` pairs.

    ``reverse``: the ConLA step (also encode the reversed pair); it only matters with ``cfg.disentangle``
    (without a visual head the model never encodes a second pair). ``losses``: add the contrastive
    similarity products of ``stage1_losses`` (on only when the contrastive terms are). ``detail``:
    return the parts by name (and ``total``) instead of the total. ``reuse_spatial=False``: the count
    before the reversed pair reused the forward pair's spatial tokens (its frames through the spatial
    transformer a second time), for comparison.
    """
    d, ps, t = cfg.width, cfg.patch_size, cfg.num_tokens
    c = cfg.action_dim
    p = (cfg.image_size // ps) ** 2
    hidden = int(d * cfg.mlp_ratio)
    patch = 3 * ps * ps
    b = batch
    extra = cfg.disentangle and reverse
    e = 2 * b if extra else b  # pairs through the encoder
    parts = {
        "encoder.patch_embed": 2 * (2 * b) * p * patch * d,
        "encoder.spatial": cfg.spatial_layers * _block(2 * (b if reuse_spatial else e), p, d, hidden),
        "encoder.temporal": cfg.temporal_layers * _block(e * p, 2, d, hidden),
        "encoder.project": 2 * (2 * e) * p * d * c if c != d else 0,
        "encoder.downsample": 2 * e * _downsample(cfg),
    }
    if cfg.disentangle:
        head = d // 2 * d + d * d  # Mlp(d/2 -> d -> d)
        parts["action_head"] = 2 * b * t * head
        parts["visual_head"] = 2 * e * t * head
    project_in = c * cfg.code_dim if c != cfg.code_dim else 0
    parts["quantizer"] = 2 * b * t * (project_in + cfg.code_dim * cfg.codebook_size + cfg.code_dim * d)
    cross = 2 * b * p * d * d * 2 + 2 * b * t * d * 2 * d + 2 * 2 * b * p * t * d  # q+proj, kv, QK^T+AV
    parts["decoder.blocks"] = cfg.decoder_layers * (_block(b, p, d, hidden) + cross)
    parts["decoder.head"] = 2 * b * p * d * patch
    if losses and cfg.disentangle:
        flat = t * d
        parts["losses"] = 2 * b * b * flat + (2 * (2 * b) * (2 * b) * flat if extra else 0)
    total = sum(parts.values())
    return {**parts, "total": total} if detail else total


def lam_step_flops(cfg: Any, batch: int, reverse: bool = True) -> int:
    """FLOPs of one training step (forward + backward = 3 x forward) on ``batch`` pairs."""
    return 3 * forward_flops(cfg, batch, reverse=reverse, losses=True)


def counted_flops(cfg: Any, batch: int, reverse: bool = True, device: str = "cpu", backward: bool = False):
    """What ``FlopCounterMode`` counts for the same forward (and, with ``backward``, forward + backward).

    On ``device="meta"`` no arithmetic runs (shapes only): the paper preset is counted in seconds. The
    losses need real numbers (they branch on the labels), so on meta only the model's forward is
    counted; compare with ``forward_flops(..., losses=False)`` there.
    """
    import contextlib

    import torch
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    from conla.models.lam import LatentActionModel
    from conla.models.losses import LossWeights, stage1_losses

    torch.manual_seed(0)
    with torch.device(device):
        model = LatentActionModel(cfg)
        o_t = torch.rand(batch, 3, cfg.image_size, cfg.image_size)
        o_tk = torch.rand(batch, 3, cfg.image_size, cfg.image_size)
        labels = torch.arange(batch) % max(1, batch // 2)
    counter = FlopCounterMode(display=False)
    # The counter has no formula for the fused CPU attention kernel: the math backend spells it out.
    kernel = sdpa_kernel(SDPBackend.MATH) if device == "cpu" else contextlib.nullcontext()
    with counter, kernel:
        out = model(o_t, o_tk, reverse=reverse)
        if device != "meta":
            total = stage1_losses(out, labels, 1, LossWeights(warmup_steps=0))["total"]
            if backward:
                total.backward()
    return counter.get_total_flops()


def paper_step_summary(batch: int) -> dict[str, Any]:
    """The paper preset's FLOPs per step at ``batch`` pairs, by part (for docs and the GPU script)."""
    from conla.models.lam import lam_config

    cfg = lam_config("paper")
    parts = forward_flops(cfg, batch, reverse=True, losses=True, detail=True)
    return {"batch": batch, "forward": parts, "step_flops": 3 * parts["total"]}


if __name__ == "__main__":  # python benchmarks/flops.py: the paper preset's count at batch 96
    summary = paper_step_summary(96)
    for name, value in summary["forward"].items():
        print(f"{name:>22}: {value / 1e9:10.1f} GFLOP")
    print(
        f"{'step (3 x forward)':>22}: {summary['step_flops'] / 1e12:10.3f} TFLOP at batch {summary['batch']}"
    )
