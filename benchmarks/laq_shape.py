"""A model with the shapes and layer types of LAPA's latent action quantization model (LAQ), for timing
our stage-1 step beside it in one process. Not LAPA's code: written from the architecture its public
repository describes (``laq/laq_model``: the model, its attention module and NSVQ), so that the
comparison of issue 18 (LAQ 463 GFLOP and 0.352 samples/s a step, fp32, batch 2, 256 px) can be
rerun on one machine without LAPA installed.

What it has, per LAPA's training script (``dim=1024, quant_dim=32, codebook_size=8, patch_size=32,
spatial_depth=8, temporal_depth=8, dim_head=64, heads=16, code_seq_len=4``):

- one patch embedding for both frames: LayerNorm over the patch pixels, a linear layer, LayerNorm;
- an encoder of ``spatial_depth`` blocks over each frame's patches, then ``temporal_depth`` blocks
  over each patch position's two frames. Every block: a depthwise 3x3x3 convolution over (time,
  rows, columns), causal in time, added to its input; self-attention on l2-normalised queries and keys
  (a learned scale per channel, a fixed temperature of 8), bias-free projections; a gated-GELU MLP of
  ``4 * 2/3`` the width, bias-free. The spatial blocks add a relative position bias, a two-layer MLP
  of the log-scaled patch offsets, recomputed at each call;
- NSVQ: both frames' tokens projected to ``quant_dim``, a conv stack from the 8 x 8 grid down to 2 x 2
  (the 4 latent tokens), the last frame's minus the first's; the nearest of the 8 codes, and in
  training the input plus noise of the quantization error's norm in place of the code; projected back;
- a decoder of ``spatial_depth`` blocks over the first frame's (detached) patch embeddings that also
  cross-attend to the 4 tokens (with two learned null keys and values), then a linear layer to pixels;
- the loss: MSE against the second frame. No contrastive terms, no reversed pair.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class LAQShape:
    dim: int = 1024
    quant_dim: int = 32
    codebook_size: int = 8
    image_size: int = 256
    patch_size: int = 32
    spatial_depth: int = 8
    temporal_depth: int = 8
    dim_head: int = 64
    heads: int = 16
    tokens: int = 4

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size


class FixedBiasNorm(nn.Module):
    """LayerNorm with a learned gain and no learned bias."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gain = nn.Parameter(torch.ones(dim))
        self.register_buffer("zero", torch.zeros(dim))

    def forward(self, x: Tensor) -> Tensor:
        return F.layer_norm(x, x.shape[-1:], self.gain, self.zero)


class GatedMLP(nn.Module):
    def __init__(self, dim: int, mult: float = 4.0) -> None:
        super().__init__()
        hidden = int(mult * 2 / 3 * dim)
        self.norm = nn.LayerNorm(dim)
        self.up = nn.Linear(dim, 2 * hidden, bias=False)
        self.down = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        value, gate = self.up(self.norm(x)).chunk(2, dim=-1)
        return self.down(value * F.gelu(gate))


class CausalDepthwiseConv(nn.Module):
    """A depthwise 3x3x3 convolution over (time, rows, columns), padded so frame t sees t-2..t."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = nn.Conv3d(dim, dim, 3, groups=dim)

    def forward(self, x: Tensor, video: tuple[int, int, int, int]) -> Tensor:
        shape = x.shape
        v = x.reshape(*video, -1).permute(0, 4, 1, 2, 3)  # (B, D, T, H, W)
        v = self.conv(F.pad(v, (1, 1, 1, 1, 2, 0)))
        return v.permute(0, 2, 3, 4, 1).reshape(shape)


class CosineAttention(nn.Module):
    def __init__(self, dim: int, dim_head: int, heads: int, null_kv: int = 0) -> None:
        super().__init__()
        inner = dim_head * heads
        self.heads = heads
        self.norm, self.context_norm = FixedBiasNorm(dim), FixedBiasNorm(dim)
        self.q = nn.Linear(dim, inner, bias=False)
        self.kv = nn.Linear(dim, 2 * inner, bias=False)
        self.out = nn.Linear(inner, dim, bias=False)
        self.q_scale, self.k_scale = nn.Parameter(torch.ones(dim_head)), nn.Parameter(torch.ones(dim_head))
        self.null = nn.Parameter(torch.randn(2, heads, null_kv, dim_head)) if null_kv else None

    def forward(self, x: Tensor, context: Tensor | None = None, bias: Tensor | None = None) -> Tensor:
        x = self.norm(x)
        source = x if context is None else self.context_norm(context)
        b, n, _ = x.shape
        q = self.q(x).view(b, n, self.heads, -1).transpose(1, 2)
        k, v = (
            t.view(b, source.shape[1], self.heads, -1).transpose(1, 2) for t in self.kv(source).chunk(2, -1)
        )
        if self.null is not None:
            k = torch.cat([self.null[0].expand(b, -1, -1, -1), k], dim=2)
            v = torch.cat([self.null[1].expand(b, -1, -1, -1), v], dim=2)
        q, k = F.normalize(q, dim=-1) * self.q_scale, F.normalize(k, dim=-1) * self.k_scale
        scores = 8.0 * q @ k.transpose(-2, -1)
        if bias is not None:
            scores = scores + bias
        out = scores.softmax(-1) @ v
        return self.out(out.transpose(1, 2).reshape(b, n, -1))


class LAQBlock(nn.Module):
    def __init__(self, cfg: LAQShape, cross: bool) -> None:
        super().__init__()
        self.position = CausalDepthwiseConv(cfg.dim)
        self.attn = CosineAttention(cfg.dim, cfg.dim_head, cfg.heads)
        self.cross = CosineAttention(cfg.dim, cfg.dim_head, cfg.heads, null_kv=2) if cross else None
        self.mlp = GatedMLP(cfg.dim)

    def forward(self, x, video, bias=None, context=None):
        x = x + self.position(x, video)
        x = x + self.attn(x, bias=bias)
        if self.cross is not None:
            x = x + self.cross(x, context=context)
        return x + self.mlp(x)


class Stack(nn.Module):
    def __init__(self, cfg: LAQShape, depth: int, cross: bool = False) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(LAQBlock(cfg, cross) for _ in range(depth))
        self.norm = FixedBiasNorm(cfg.dim)

    def forward(self, x, video, bias=None, context=None):
        for block in self.blocks:
            x = block(x, video, bias, context)
        return self.norm(x)


class RelativeBias(nn.Module):
    """Attention bias per head from the log-scaled (row, column) offsets of two patches, by an MLP."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(2, dim),
            nn.LeakyReLU(0.1),
            nn.Linear(dim, dim),
            nn.LeakyReLU(0.1),
            nn.Linear(dim, heads),
        )

    def forward(self, grid: int, device) -> Tensor:
        ij = torch.stack(torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij"), -1).view(
            -1, 2
        )
        offset = (ij[:, None] - ij[None]).float().to(device)
        offset = torch.sign(offset) * torch.log1p(offset.abs())
        return self.net(offset).permute(2, 0, 1)  # (heads, P, P)


class NoiseSubstitutionVQ(nn.Module):
    def __init__(self, cfg: LAQShape) -> None:
        super().__init__()
        q = cfg.quant_dim
        self.grid, self.quant_dim = cfg.grid, q
        self.codebook = nn.Parameter(torch.randn(cfg.codebook_size, q))
        self.project_in, self.project_out = nn.Linear(cfg.dim, q), nn.Linear(q, cfg.dim)
        # 8 x 8 -> 4 x 4 -> 2 x 2 for 4 tokens
        self.down = nn.Sequential(nn.Conv2d(q, q, 3, 2, 1), nn.ReLU(), nn.Conv2d(q, q, 3, 1, 0))

    def _encode(self, tokens: Tensor) -> Tensor:
        b = tokens.shape[0]
        x = self.project_in(tokens).transpose(1, 2).reshape(b, self.quant_dim, self.grid, self.grid)
        return self.down(x).flatten(2).transpose(1, 2)  # (B, T, q)

    def forward(self, first: Tensor, last: Tensor) -> tuple[Tensor, Tensor]:
        z = self._encode(last) - self._encode(first)
        flat = z.reshape(-1, self.quant_dim)
        indices = torch.cdist(flat, self.codebook).argmin(-1)
        code = self.codebook[indices]
        noise = torch.randn_like(flat)
        error = (flat - code).norm(dim=-1, keepdim=True) / noise.norm(dim=-1, keepdim=True)
        quantized = (flat + error * noise) if self.training else code
        return self.project_out(quantized.view_as(z)), indices.view(z.shape[:2])


class LAQShapedModel(nn.Module):
    def __init__(self, cfg: LAQShape = LAQShape()) -> None:
        super().__init__()
        self.cfg = cfg
        pixels = 3 * cfg.patch_size**2
        self.embed = nn.Sequential(nn.LayerNorm(pixels), nn.Linear(pixels, cfg.dim), nn.LayerNorm(cfg.dim))
        self.bias = RelativeBias(cfg.dim, cfg.heads)
        self.spatial = Stack(cfg, cfg.spatial_depth)
        self.temporal = Stack(cfg, cfg.temporal_depth)
        self.vq = NoiseSubstitutionVQ(cfg)
        self.decoder = Stack(cfg, cfg.spatial_depth, cross=True)
        self.to_pixels = nn.Linear(cfg.dim, pixels)

    def _patches(self, frames: Tensor) -> Tensor:
        b, c, p, g = frames.shape[0], 3, self.cfg.patch_size, self.cfg.grid
        x = frames.view(b, c, g, p, g, p).permute(0, 2, 4, 1, 3, 5).reshape(b, g * g, c * p * p)
        return self.embed(x)

    def forward(self, o_t: Tensor, o_tk: Tensor) -> Tensor:
        """The training loss: MSE of the predicted ``o_tk``."""
        b, g, p = o_t.shape[0], self.cfg.grid, self.cfg.patch_size
        first, last = self._patches(o_t), self._patches(o_tk)
        bias = self.bias(g, o_t.device)
        x = self.spatial(torch.cat([first, last]), (2 * b, 1, g, g), bias)  # each frame alone
        x = x.view(2, b, g * g, -1).permute(1, 2, 0, 3).reshape(b * g * g, 2, -1)  # (B*P, 2, D)
        x = self.temporal(x, (b, 2, g, g))
        x = x.view(b, g * g, 2, -1)
        actions, _ = self.vq(x[:, :, 0], x[:, :, 1])
        y = self.decoder(first.detach(), (b, 1, g, g), self.bias(g, o_t.device), actions)
        y = self.to_pixels(y).view(b, g, g, 3, p, p).permute(0, 3, 1, 4, 2, 5).reshape_as(o_tk)
        return F.mse_loss(y, o_tk)


def step_flops(cfg: LAQShape = LAQShape(), batch: int = 2) -> float:
    """Three times the forward's FLOPs as torch's counter sees them, on the meta device."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.device("meta"):
        model = LAQShapedModel(cfg)
        frames = (
            torch.rand(batch, 3, cfg.image_size, cfg.image_size),
            torch.rand(batch, 3, cfg.image_size, cfg.image_size),
        )
    with FlopCounterMode(display=False) as counter:
        model(*frames)
    return 3.0 * counter.get_total_flops()


if __name__ == "__main__":
    print(f"LAQ-shaped step at batch 2: {step_flops() / 1e9:.0f} GFLOP (issue 18: 463 for LAQ's own code)")
    print(f"parameters: {sum(p.numel() for p in LAQShapedModel().parameters()) / 1e6:.1f} M")
    assert math.isfinite(step_flops(LAQShape(dim=64, heads=2, dim_head=16), 1))
