"""Building blocks of the latent action model: attention, MLP, transformer blocks (self-attention, and
self- plus cross-attention), LAPA's patch embedding and its conv stack from the patch grid to the token
grid. Pure PyTorch; :mod:`conla.models.lam` assembles them."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


class Attention(nn.Module):
    """Multi-head attention via ``scaled_dot_product_attention``; self-attention when ``context`` is None."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor | None = None, causal: bool = False) -> Tensor:
        context = x if context is None else context
        b, n, d = x.shape
        m = context.shape[1]
        q = self.q(x).view(b, n, self.heads, d // self.heads).transpose(1, 2)
        k, v = self.kv(context).view(b, m, 2, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.dropout if self.training else 0.0, is_causal=causal
        )
        return F.dropout(self.proj(out.transpose(1, 2).reshape(b, n, d)), self.dropout, self.training)


class Mlp(nn.Sequential):
    def __init__(self, dim: int, hidden: int, out: int | None = None, dropout: float = 0.0) -> None:
        super().__init__(
            nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, out or dim)
        )


class Block(nn.Module):
    """Pre-norm transformer block: self-attention (optionally causal), MLP."""

    def __init__(
        self, dim: int, heads: int, mlp_ratio: float, dropout: float = 0.0, causal: bool = False
    ) -> None:
        super().__init__()
        self.causal = causal
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dropout=dropout)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x), causal=self.causal)
        return x + self.mlp(self.norm2(x))


class CrossBlock(nn.Module):
    """Pre-norm block: self-attention, cross-attention to ``context``, MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout)
        self.norm_q = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(dim)
        self.cross = Attention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dropout=dropout)

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        x = x + self.cross(self.norm_q(x), self.norm_context(context))
        return x + self.mlp(self.norm2(x))


def patchify(frames: Tensor, patch_size: int) -> Tensor:
    """Frames (N, 3, H, W) in [0, 1] -> flattened patches (N, P, 3 * patch_size**2) in [-1, 1], rows
    first, channel-major within a patch."""
    return F.unfold(frames * 2 - 1, patch_size, stride=patch_size).transpose(1, 2)


class PatchEmbed(nn.Module):
    """Frames (N, 3, H, W) in [0, 1] -> patch embeddings (N, P, width): LayerNorm -> Linear -> LayerNorm
    over each flattened patch (channel-major), as LAPA's ``to_patch_emb_first_frame``.

    ``norm_in=False`` leaves out the first LayerNorm. That LayerNorm sets each patch's pixels to zero
    mean and unit variance, so the embedding no longer holds the patch's brightness or contrast, and a
    flat patch comes out the same whatever its colour."""

    def __init__(self, patch_size: int, width: int, norm_in: bool = True) -> None:
        super().__init__()
        self.patch_size = patch_size
        pixels = 3 * patch_size**2
        self.norm_in = nn.LayerNorm(pixels) if norm_in else nn.Identity()
        self.proj = nn.Linear(pixels, width)
        self.norm_out = nn.LayerNorm(width)

    def forward(self, frames: Tensor) -> Tensor:
        return self.norm_out(self.proj(self.norm_in(patchify(frames, self.patch_size))))


class GridConv2d(nn.Conv2d):
    """A convolution over a small token grid. On the CPU it runs as an unfold and one matrix product:
    oneDNN's kernel re-lays out the weight at every call, which on the paper preset's 1024-channel
    8x8 -> 4x4 -> 2x2 stack made it 2.5x slower than the product (docs/performance.md). Same
    parameters and state-dict keys as :class:`torch.nn.Conv2d`, the same outputs to float rounding
    (tests/models/test_blocks.py); other devices keep the library's kernel."""

    def forward(self, x: Tensor) -> Tensor:
        if (
            x.device.type != "cpu"
            or self.groups != 1
            or isinstance(self.padding, str)
            or self.padding_mode != "zeros"
        ):
            return super().forward(x)
        n, _, h, w = x.shape
        (kh, kw), (sh, sw), (ph, pw), (dh, dw) = self.kernel_size, self.stride, self.padding, self.dilation
        rows = (h + 2 * ph - dh * (kh - 1) - 1) // sh + 1
        cols = (w + 2 * pw - dw * (kw - 1) - 1) // sw + 1
        patches = F.unfold(x, self.kernel_size, self.dilation, self.padding, self.stride)  # (N, C*kh*kw, L)
        y = self.weight.view(self.out_channels, -1) @ patches
        if self.bias is not None:
            y = y + self.bias.view(1, -1, 1)
        return y.view(n, self.out_channels, rows, cols)


class Downsample(nn.Sequential):
    """The patch grid (N, C, g, g) -> the token grid (N, C, rows, cols), LAPA's ``NSVQ.cnn_encoder``:
    a 3x3 stride-2 convolution, ReLU, then a valid convolution whose kernel brings the grid to the
    token grid (8x8 -> 4x4 -> 2x2 at the paper preset, exactly LAPA's stack for 4 tokens). The stride-2
    step is left out where it would undershoot the token grid, and a grid that already has the token
    grid's size after it needs no second convolution (the debug preset's 4x4 -> 2x2)."""

    def __init__(self, channels: int, grid: int, shape: tuple[int, int]) -> None:
        rows, cols = shape
        layers: list[nn.Module] = []
        size = grid
        if (size + 1) // 2 >= max(rows, cols):
            layers.append(GridConv2d(channels, channels, 3, stride=2, padding=1))
            size = (size + 1) // 2
        if size != rows or size != cols or not layers:
            if layers:
                layers.append(nn.ReLU())
            layers.append(GridConv2d(channels, channels, (size - rows + 1, size - cols + 1)))
        super().__init__(*layers)
