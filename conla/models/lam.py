"""The latent action model (LAM) of stage 1: encoder (inverse dynamics), disentanglement heads,
quantizer, decoder (forward dynamics), with its config and presets.

Architecture (paper Sec. 3.1, SPEC "Stage 1"):

- Encoder, C-ViViT style: a shared conv patch embedding with learned spatial positions; a spatial
  transformer over each frame's patches; a temporal transformer across the two frames at each patch
  position, causal as in C-ViViT and with *learned temporal positions*; both make it order-sensitive
  (``encode(b, a) != encode(a, b)``), the causal mask clearly so from initialisation; then the
  second frame's tokens (which have seen both frames) are average-pooled over the patch grid into
  ``num_tokens`` regions (2x2 for 4 tokens, as LAPA's quantizer downsamples the grid), followed by a
  linear layer and LayerNorm. Output ``Z``: (B, num_tokens, width). Pooling was chosen over learned
  query tokens with cross-attention: on a toy task the query version kept an input-independent ``Z``
  for hundreds of steps (its cross-attention branch starts near zero, leaving only the shared
  queries), while pooled patch tokens depend on the input from the first step.
- Contrastive disentanglement module (``disentangle``): ``Z`` is split in halves per token; the first
  half goes through the action head, the second through the visual head (two layers each,
  width/2 -> width -> width, GELU). With ``disentangle=False`` (LAPA) ``Z`` goes to the quantizer
  directly and there is no visual embedding.
- Quantizer: :class:`~conla.models.quantizer.VectorQuantizer` on ``Z_a``.
- Decoder: its own patch embedding of ``O_t``, blocks of self-attention over the patches plus
  cross-attention to the quantized tokens (with learned token positions, since cross-attention alone
  would not tell the token positions apart and the codebook is shared by them), and a linear head to
  patch pixels. The output is plain (no sigmoid): MSE against targets in [0, 1] keeps its gradient
  where a sigmoid would saturate; clamp to [0, 1] for display.

Frames enter as float (B, 3, H, W) in [0, 1] and are mapped to [-1, 1] before the patch embeddings.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from conla.models.quantizer import QUANTIZERS, Collective, QuantizeOutput, VectorQuantizer

# ----------------------------------------------------------------------------- config


def pool_shape(num_tokens: int) -> tuple[int, int]:
    """The most square (rows, cols) grid with ``num_tokens`` cells: 4 -> (2, 2), 8 -> (2, 4), 3 -> (1, 3)."""
    rows = max(r for r in range(1, math.isqrt(num_tokens) + 1) if num_tokens % r == 0)
    return rows, num_tokens // rows


@dataclass
class LAMConfig:
    image_size: int = 256
    patch_size: int = 32
    width: int = 1024
    heads: int = 16
    spatial_layers: int = 8  # encoder spatial transformer, per frame
    temporal_layers: int = 8  # encoder temporal transformer, across the 2 frames
    decoder_layers: int = 8
    mlp_ratio: float = 4.0
    num_tokens: int = 4  # latent action sequence length
    codebook_size: int = 8
    code_dim: int = 32
    disentangle: bool = True  # False = LAPA: no split / heads; Z goes straight to the quantizer
    quantizer: str = "vq"  # "vq" | "nsvq"
    commitment: float = 0.25
    # During warmup, codes whose usage EMA is below this fraction are replaced by batch encoder outputs.
    dead_code_threshold: float = 0.03
    # Decay of the per-code usage EMA: at 0.9 a code unused for ~15 steps counts as dead.
    usage_decay: float = 0.9
    dropout: float = 0.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError('<field>: <what is wrong>; <how to fix it>')."""
        for name in ("image_size", "patch_size", "width", "heads", "num_tokens", "codebook_size", "code_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("spatial_layers", "decoder_layers"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.temporal_layers < 1:
            raise ValueError(
                f"temporal_layers: must be >= 1 (it is where the two frames meet), got {self.temporal_layers}"
            )
        if self.image_size % self.patch_size:
            raise ValueError(
                f"image_size: {self.image_size} is not a multiple of patch_size {self.patch_size}; "
                "pick sizes such as 256/32 or 64/16"
            )
        rows, cols = pool_shape(self.num_tokens)
        if cols > self.grid:
            raise ValueError(
                f"num_tokens: {self.num_tokens} tokens pool the {self.grid}x{self.grid} patch grid into "
                f"{rows}x{cols} regions, more than it has; use fewer tokens or smaller patches"
            )
        if self.width % self.heads:
            raise ValueError(f"width: {self.width} is not divisible by heads {self.heads}; change either")
        if self.disentangle and self.width % 2:
            raise ValueError(
                f"width: must be even when disentangle is on (it is split in halves), got {self.width}"
            )
        if self.quantizer not in QUANTIZERS:
            raise ValueError(f"quantizer: must be one of {', '.join(QUANTIZERS)}; got {self.quantizer!r}")
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio: must be > 0, got {self.mlp_ratio}")
        if self.commitment < 0:
            raise ValueError(f"commitment: must be >= 0, got {self.commitment}")
        if not 0.0 < self.usage_decay < 1.0:
            raise ValueError(f"usage_decay: must be in (0, 1), got {self.usage_decay}")
        if not 0.0 <= self.dead_code_threshold < 1.0:
            raise ValueError(f"dead_code_threshold: must be in [0, 1), got {self.dead_code_threshold}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout: must be in [0, 1), got {self.dropout}")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


LAM_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "debug": dict(
        image_size=64, patch_size=16, width=64, heads=4, spatial_layers=2, temporal_layers=2, decoder_layers=2
    ),
    "mid": dict(
        image_size=128,
        patch_size=16,
        width=256,
        heads=8,
        spatial_layers=4,
        temporal_layers=4,
        decoder_layers=4,
    ),
}


def lam_config(preset: str = "paper", **overrides: Any) -> LAMConfig:
    """The named preset with ``overrides`` applied (field names of :class:`LAMConfig`)."""
    if preset not in LAM_PRESETS:
        raise ValueError(f"unknown LAM preset {preset!r}; choose one of: {', '.join(LAM_PRESETS)}")
    fields = {f.name for f in dataclasses.fields(LAMConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(
            f"unknown LAMConfig field(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}"
        )
    return LAMConfig(**{**LAM_PRESETS[preset], **overrides})


# ----------------------------------------------------------------------------- building blocks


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


def _check_frames(name: str, x: Tensor, size: int) -> None:
    if x.dim() != 4 or x.shape[1] != 3 or x.shape[2] != size or x.shape[3] != size:
        raise ValueError(f"{name}: expected frames of shape (B, 3, {size}, {size}), got {tuple(x.shape)}")


# ----------------------------------------------------------------------------- encoder / decoder


class Encoder(nn.Module):
    """Inverse dynamics: two frames -> ``Z`` (B, num_tokens, width)."""

    def __init__(self, cfg: LAMConfig) -> None:
        super().__init__()
        d, p = cfg.width, cfg.grid**2
        self.patch_embed = nn.Conv2d(3, d, cfg.patch_size, stride=cfg.patch_size)
        self.spatial_pos = nn.Parameter(torch.zeros(1, p, d))
        self.temporal_pos = nn.Parameter(torch.zeros(1, 2, d))
        self.spatial = nn.ModuleList(
            Block(d, cfg.heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.spatial_layers)
        )
        # Causal in time as in C-ViViT: the first frame's tokens do not see the second frame. With the
        # learned temporal positions this makes swapping the frames change Z clearly from the start.
        self.temporal = nn.ModuleList(
            Block(d, cfg.heads, cfg.mlp_ratio, cfg.dropout, causal=True) for _ in range(cfg.temporal_layers)
        )
        self.norm = nn.LayerNorm(d)
        self.pool_shape = pool_shape(cfg.num_tokens)
        self.proj = nn.Linear(d, d)
        self.out_norm = nn.LayerNorm(d)

    def forward(self, first: Tensor, second: Tensor) -> Tensor:
        b = first.shape[0]
        x = torch.stack([first, second], 1).flatten(0, 1) * 2 - 1  # (B*2, 3, H, W)
        x = self.patch_embed(x).flatten(2).transpose(1, 2) + self.spatial_pos  # (B*2, P, D)
        for blk in self.spatial:
            x = blk(x)
        p, d = x.shape[1], x.shape[2]
        # (B, 2, P, D) -> (B*P, 2, D): attend across time at each patch position.
        x = x.view(b, 2, p, d).transpose(1, 2).reshape(b * p, 2, d) + self.temporal_pos
        for blk in self.temporal:
            x = blk(x)
        x = self.norm(x).view(b, p, 2, d)[:, :, 1]  # second frame: causal, so it has seen both
        g = int(math.isqrt(p))
        x = F.adaptive_avg_pool2d(x.transpose(1, 2).reshape(b, d, g, g), self.pool_shape)
        return self.out_norm(self.proj(x.flatten(2).transpose(1, 2)))  # (B, num_tokens, D), row-major regions


class Decoder(nn.Module):
    """Forward dynamics: ``O_t`` and the quantized tokens -> predicted ``O_{t+k}`` (B, 3, H, W)."""

    def __init__(self, cfg: LAMConfig) -> None:
        super().__init__()
        d = cfg.width
        self.patch_size, self.grid = cfg.patch_size, cfg.grid
        self.patch_embed = nn.Conv2d(3, d, cfg.patch_size, stride=cfg.patch_size)
        self.pos = nn.Parameter(torch.zeros(1, cfg.grid**2, d))
        self.token_pos = nn.Parameter(torch.zeros(1, cfg.num_tokens, d))
        self.blocks = nn.ModuleList(
            CrossBlock(d, cfg.heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.decoder_layers)
        )
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, 3 * cfg.patch_size**2)

    def forward(self, o_t: Tensor, quantized: Tensor) -> Tensor:
        b = o_t.shape[0]
        x = self.patch_embed(o_t * 2 - 1).flatten(2).transpose(1, 2) + self.pos
        context = quantized + self.token_pos
        for blk in self.blocks:
            x = blk(x, context)
        x = self.head(self.norm(x))  # (B, P, 3*p*p), channel-major within a patch
        g, ps = self.grid, self.patch_size
        x = x.view(b, g, g, 3, ps, ps).permute(0, 3, 1, 4, 2, 5)
        return x.reshape(b, 3, g * ps, g * ps)


# ----------------------------------------------------------------------------- the model


@dataclass
class EncodeOutput:
    z: Tensor  # (B, T, width) encoder output
    z_a: Tensor  # (B, T, width) action embedding (== z without disentangle)
    z_v: Tensor | None  # (B, T, width) visual embedding, None without disentangle


@dataclass
class LAMOutput:
    pred: Tensor  # (B, 3, H, W) predicted O_{t+k}
    target: Tensor  # O_{t+k}
    z: Tensor
    z_a: Tensor
    z_v: Tensor | None
    z_v_pos: Tensor | None  # visual embedding of the reversed pair / second view, when asked for
    indices: Tensor  # (B, T)
    quant: QuantizeOutput


class LatentActionModel(nn.Module):
    # Models declare their repeated blocks as data (activation checkpointing, sharding wrap policy).
    block_classes: tuple[type[nn.Module], ...] = (Block, CrossBlock)

    def __init__(
        self,
        cfg: LAMConfig,
        *,
        all_reduce_fn: Collective | None = None,
        broadcast_fn: Collective | None = None,
    ) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        d = cfg.width
        self.encoder = Encoder(cfg)
        if cfg.disentangle:
            self.action_head: nn.Module | None = Mlp(d // 2, d, d)
            self.visual_head: nn.Module | None = Mlp(d // 2, d, d)
        else:
            self.action_head = self.visual_head = None
        self.quantizer = VectorQuantizer(
            d,
            cfg.code_dim,
            cfg.codebook_size,
            mode=cfg.quantizer,
            commitment=cfg.commitment,
            dead_code_threshold=cfg.dead_code_threshold,
            usage_decay=cfg.usage_decay,
            all_reduce_fn=all_reduce_fn,
            broadcast_fn=broadcast_fn,
        )
        self.decoder = Decoder(cfg)
        self.apply(self._init_weights)
        for name, param in self.named_parameters():
            if name.endswith("_pos"):
                nn.init.trunc_normal_(param, std=0.02)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)

    def set_collectives(
        self, all_reduce_fn: Collective | None, broadcast_fn: Collective | None = None
    ) -> None:
        """Inject the data-parallel collectives for the codebook statistics (see the quantizer)."""
        self.quantizer.set_collectives(all_reduce_fn, broadcast_fn)

    # ------------------------------------------------------------------ parts

    def _split(self, z: Tensor) -> tuple[Tensor, Tensor]:
        half = self.cfg.width // 2
        return z[..., :half], z[..., half:]

    def encode(self, o_t: Tensor, o_tk: Tensor) -> EncodeOutput:
        _check_frames("o_t", o_t, self.cfg.image_size)
        _check_frames("o_tk", o_tk, self.cfg.image_size)
        z = self.encoder(o_t, o_tk)
        if self.action_head is None:
            return EncodeOutput(z=z, z_a=z, z_v=None)
        z_a_in, z_v_in = self._split(z)
        return EncodeOutput(z=z, z_a=self.action_head(z_a_in), z_v=self.visual_head(z_v_in))

    def quantize(self, z_a: Tensor) -> QuantizeOutput:
        return self.quantizer(z_a)

    def decode(self, o_t: Tensor, quantized: Tensor) -> Tensor:
        return self.decoder(o_t, quantized)

    def replace_dead_codes(self, z_e_batch: Tensor) -> int:
        """Warmup-only dead-code replacement; pass ``out.quant.z_e``. Returns the number replaced."""
        return self.quantizer.replace_dead_codes(z_e_batch)

    # ------------------------------------------------------------------ forward

    def forward(
        self,
        o_t: Tensor,
        o_tk: Tensor,
        *,
        reverse: bool = False,
        second_view: tuple[Tensor, Tensor] | None = None,
    ) -> LAMOutput:
        """Reconstruct ``O_{t+k}``; with ``reverse`` (or ``second_view``) also the positive visual embedding.

        ``reverse=True`` encodes ``[O_{t+k}, O_t]`` (ConLA); ``second_view=(a, b)`` encodes that pair
        instead (the ``action_visual_noinv`` variant). Both pairs go through the encoder as one batch.
        Without disentangle there is no visual embedding, so neither extra pass is run.
        """
        if reverse and second_view is not None:
            raise ValueError("forward: give either reverse=True or second_view, not both")
        _check_frames("o_t", o_t, self.cfg.image_size)
        _check_frames("o_tk", o_tk, self.cfg.image_size)
        extra = None
        if self.visual_head is not None:
            extra = (o_tk, o_t) if reverse else second_view
        n = o_t.shape[0]
        if extra is None:
            z = self.encoder(o_t, o_tk)
        else:
            _check_frames("second_view[0]", extra[0], self.cfg.image_size)
            _check_frames("second_view[1]", extra[1], self.cfg.image_size)
            z = self.encoder(torch.cat([o_t, extra[0]]), torch.cat([o_tk, extra[1]]))
        z_v = z_v_pos = None
        if self.action_head is None:
            z_a = z
        else:
            z_a_in, z_v_in = self._split(z)
            z_a = self.action_head(z_a_in[:n])  # the second pair's action embedding is not used
            z_v_all = self.visual_head(z_v_in)
            z_v, z_v_pos = z_v_all[:n], (z_v_all[n:] if extra is not None else None)
            z = z[:n]
        quant = self.quantizer(z_a)
        pred = self.decoder(o_t, quant.quantized)
        return LAMOutput(
            pred=pred, target=o_tk, z=z, z_a=z_a, z_v=z_v, z_v_pos=z_v_pos, indices=quant.indices, quant=quant
        )

    @torch.no_grad()
    def latent_actions(self, o_t: Tensor, o_tk: Tensor) -> Tensor:
        """(B, num_tokens) int64 code ids of the pair, for latent labeling; no statistics or collectives."""
        return self.quantizer.indices(self.encode(o_t, o_tk).z_a)

    def param_groups_info(self) -> dict[str, int]:
        """Parameter counts per part (and the total)."""
        parts = {
            "encoder": self.encoder,
            "action_head": self.action_head,
            "visual_head": self.visual_head,
            "quantizer": self.quantizer,
            "decoder": self.decoder,
        }
        info = {k: sum(p.numel() for p in m.parameters()) if m is not None else 0 for k, m in parts.items()}
        info["total"] = sum(p.numel() for p in self.parameters())
        return info
