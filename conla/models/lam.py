"""The latent action model (LAM) of stage 1: encoder (inverse dynamics), disentanglement heads,
quantizer, decoder (forward dynamics); its config and presets are in :mod:`conla.models.lam_config`.

Every variant of Table 3 shares LAPA's latent action model, as ConLA builds on it (paper Sec. 3.1,
SPEC "Stage 1"); each part names what it mirrors in LAPA's public code
(``laq/laq_model/latent_action_quantization.py``, ``LatentActionQuantization``, and
``laq/laq_model/nsvq.py``, ``NSVQ``):

- Patch embedding (:class:`PatchEmbed`): LayerNorm -> Linear -> LayerNorm over each flattened patch,
  shared by both frames (``to_patch_emb_first_frame``).
- Encoder (:class:`Encoder`), C-ViViT style (``LatentActionQuantization.encode``): a spatial
  transformer over each frame's patches, then a temporal transformer across the two frames at each
  patch position, causal as in C-ViViT, giving per-frame patch tokens ("first" and "last").
  Deviation: LAPA positions tokens with a continuous position bias and a causal PEG convolution; we
  use learned spatial positions and no temporal position. Causality alone orders the frames (the
  first frame's tokens never see the second frame, so ``encode(b, a) != encode(a, b)``), and for two
  identical frames both frames' tokens are exactly equal, so "no motion" is a zero difference below.
  The spatial transformer sees one frame at a time, so ConLA's reversed pair ``[O_{t+k}, O_t]``
  reuses the forward pair's spatial tokens and runs only the temporal transformer again.
- Action tokens (:meth:`Encoder.action_tokens`, ``NSVQ.encode`` and the difference in
  ``NSVQ.forward``): each frame's tokens are projected to ``action_dim`` channels, the patch grid is
  downsampled to the ``num_tokens`` grid by a small conv stack (:class:`Downsample`,
  ``NSVQ.cnn_encoder``: 8x8 -> 4x4 -> 2x2 at the paper preset), and the latent action input is the
  last frame's downsampled tokens minus the first frame's. Without the disentanglement module
  (``lapa``) ``action_dim`` is ``code_dim`` (32), so the projection is LAPA's ``project_in`` and the
  difference goes straight to the quantizer. With it (the ConLA variants) the difference is taken at
  full width: that is ``Z`` (B, num_tokens, width), which the module splits before quantization.
- Contrastive disentanglement module (ConLA only, paper Eq. 2-3): ``Z`` is split in halves per
  token; the first half goes through the action head, the second through the visual head (two
  layers each, width/2 -> width -> width, GELU).
- Quantizer: :class:`~conla.models.quantizer.VectorQuantizer` on ``Z_a`` (the difference itself for
  ``lapa``), with its ``project_out`` back to the width (``NSVQ.decode``).
- Decoder (:class:`Decoder`, ``LatentActionQuantization.decode``): a spatial transformer whose
  queries are the first frame's patch embeddings, detached (``first_frame_tokens.detach()``), with
  cross-attention to the quantized tokens, and a linear head to patch pixels
  (``to_pixels_first_frame``). ``token_positions`` adds learned positions to the 4 tokens (our
  addition: LAPA's cross-attention cannot tell two tokens with the same code apart; ``lapa`` turns it
  off). The output is plain (no sigmoid): MSE against targets in [0, 1]. ``residual`` (our addition,
  off by default) adds ``O_t`` to the output, so the decoder predicts the change and copying the
  first frame costs nothing to learn (docs/ablation.md measures what it does on held-out clips).
  ``warp`` (our addition, off by default, with ``residual``): a second linear head gives every output
  pixel an offset into ``O_t``, and the change is added to ``O_t`` resampled there (:func:`warp`), so
  the decoder can move an object's pixels instead of drawing the object again where it went;
  ``warp_reach`` blurs the image the offsets take their gradient from, so that they can find an
  object several pixels away.
- Two more additions of ours, off by default, for what the patch embedding hides: LAPA normalises each
  input patch (LayerNorm over its pixels), so neither the encoder nor the decoder's queries know a
  patch's brightness or contrast; ``patch_norm=False`` drops that LayerNorm, and ``decoder_pixels``
  adds a linear projection of ``O_t``'s raw patch pixels to the decoder's queries. The learning study
  (configs/study/stage1.yaml, docs/ablation.md) turns both on for every variant.
- ``light`` (our addition, off by default): the prediction is scaled per colour channel by
  :func:`light_ratio`, the ratio of ``O_{t+k}``'s mean to ``O_t``'s. On the study's scenes the
  4 codes otherwise spend their 12 bits on the scene's brightness change (docs/ablation.md, "What
  the 4 codes hold"); these 3 numbers carry it instead, and they cannot say where anything moved.
  ``decode`` without ``light_from`` keeps ``O_t``'s light (ratio 1), as a transplant wants.

Frames enter as float (B, 3, H, W) in [0, 1] and are mapped to [-1, 1] before the patch embedding.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from conla.models.blocks import Block, CrossBlock, Downsample, Mlp, PatchEmbed, patchify
from conla.models.lam_config import LABELS, LAMConfig, lam_config, pool_shape
from conla.models.quantizer import Collective, QuantizeOutput, VectorQuantizer

__all__ = [
    "LABELS",
    "Decoder",
    "EncodeOutput",
    "Encoder",
    "LAMConfig",
    "LAMOutput",
    "LatentActionModel",
    "lam_config",
    "pool_shape",
    "warp",
]


def light_ratio(o_t: Tensor, light_from: Tensor, eps: float = 1e-3) -> Tensor:
    """(B, 3, 1, 1): per colour channel, the mean of ``light_from`` over the mean of ``o_t``."""
    return (light_from.mean(dim=(2, 3), keepdim=True) + eps) / (o_t.mean(dim=(2, 3), keepdim=True) + eps)


def _check_frames(name: str, x: Tensor, size: int) -> None:
    if x.dim() != 4 or x.shape[1] != 3 or x.shape[2] != size or x.shape[3] != size:
        raise ValueError(f"{name}: expected frames of shape (B, 3, {size}, {size}), got {tuple(x.shape)}")


# ----------------------------------------------------------------------------- encoder / decoder


class Encoder(nn.Module):
    """Inverse dynamics: two frames -> the latent action input (B, num_tokens, action_dim)."""

    def __init__(self, cfg: LAMConfig) -> None:
        super().__init__()
        d, p = cfg.width, cfg.grid**2
        self.grid = cfg.grid
        self.patch_embed = PatchEmbed(cfg.patch_size, d, norm_in=cfg.patch_norm)
        self.spatial_pos = nn.Parameter(torch.zeros(1, p, d))
        self.spatial = nn.ModuleList(
            Block(d, cfg.heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.spatial_layers)
        )
        # Causal in time as in C-ViViT: the first frame's tokens do not see the second frame. That
        # alone makes swapping the frames change the output; no temporal position is added, so two
        # identical frames give identical per-frame tokens (a zero difference: no motion).
        self.temporal = nn.ModuleList(
            Block(d, cfg.heads, cfg.mlp_ratio, cfg.dropout, causal=True) for _ in range(cfg.temporal_layers)
        )
        self.norm = nn.LayerNorm(d)
        # LAPA's NSVQ.project_in, applied to each frame's tokens before the conv stack.
        self.project = nn.Linear(d, cfg.action_dim) if cfg.action_dim != d else nn.Identity()
        self.downsample = Downsample(cfg.action_dim, cfg.grid, pool_shape(cfg.num_tokens))

    def embed(self, frames: Tensor) -> Tensor:
        """Patch embeddings (N, P, width) of frames (N, 3, H, W); the decoder reads the first frame's."""
        return self.patch_embed(frames)

    def spatial_tokens(self, embedded: Tensor) -> Tensor:
        """Patch embeddings (N, P, width) -> tokens after the spatial transformer, which sees one frame
        at a time: a frame's spatial tokens are the same in whichever pair, and at whichever place."""
        x = embedded + self.spatial_pos
        for blk in self.spatial:
            x = blk(x)
        return x

    def temporal_tokens(self, first: Tensor, second: Tensor) -> tuple[Tensor, Tensor]:
        """Two frames' spatial tokens (B, P, width) -> per-frame patch tokens (B, P, width) after the
        causal temporal transformer: the first frame's and the last frame's."""
        b, p, d = first.shape
        # (B, P, 2, D) -> (B*P, 2, D): attend across time at each patch position.
        x = torch.stack([first, second], dim=2).reshape(b * p, 2, d)
        for blk in self.temporal:
            x = blk(x)
        x = self.norm(x).view(b, p, 2, d)
        return x[:, :, 0], x[:, :, 1]

    def frame_tokens(self, first: Tensor, second: Tensor) -> tuple[Tensor, Tensor]:
        """Per-frame patch tokens (B, P, width) of two frames' patch embeddings (B, P, width) after the
        spatial and the causal temporal transformer: the first frame's and the last frame's."""
        b = first.shape[0]
        x = self.spatial_tokens(torch.cat([first, second]))  # one pass for both frames
        return self.temporal_tokens(x[:b], x[b:])

    def action_tokens(self, tokens: Tensor) -> Tensor:
        """Per-frame patch tokens (N, P, width) -> downsampled tokens (N, num_tokens, action_dim), rows first."""
        x = self.project(tokens)
        n, p, c = x.shape
        x = self.downsample(x.transpose(1, 2).reshape(n, c, self.grid, self.grid))
        return x.flatten(2).transpose(1, 2)

    def difference(self, first_tokens: Tensor, last_tokens: Tensor) -> Tensor:
        """The latent action input: downsampled last-frame tokens minus downsampled first-frame tokens."""
        b = first_tokens.shape[0]
        both = self.action_tokens(torch.cat([first_tokens, last_tokens]))  # one conv pass for both
        return both[b:] - both[:b]

    def forward_embedded(self, first: Tensor, second: Tensor) -> Tensor:
        return self.difference(*self.frame_tokens(first, second))

    def forward(self, first: Tensor, second: Tensor) -> Tensor:
        b = first.shape[0]
        emb = self.embed(torch.cat([first, second]))
        return self.forward_embedded(emb[:b], emb[b:])


class Decoder(nn.Module):
    """Forward dynamics: ``O_t``'s patch embeddings and the quantized tokens -> predicted ``O_{t+k}``."""

    def __init__(self, cfg: LAMConfig) -> None:
        super().__init__()
        d = cfg.width
        self.patch_size, self.grid = cfg.patch_size, cfg.grid
        self.pos = nn.Parameter(torch.zeros(1, cfg.grid**2, d))
        self.token_pos = nn.Parameter(torch.zeros(1, cfg.num_tokens, d)) if cfg.token_positions else None
        self.blocks = nn.ModuleList(
            CrossBlock(d, cfg.heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.decoder_layers)
        )
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, 3 * cfg.patch_size**2)
        self.pixels = nn.Linear(3 * cfg.patch_size**2, d) if cfg.decoder_pixels else None
        self.residual = cfg.residual
        # With warp, a second head gives each output pixel an offset (dx, dy) in pixels into O_t; the
        # LAM zeroes it at initialisation, so training starts from the residual decoder.
        self.flow = nn.Linear(d, 2 * cfg.patch_size**2) if cfg.warp else None
        self.warp_reach = cfg.warp_reach

    def forward(self, first_embed: Tensor, quantized: Tensor, o_t: Tensor | None = None) -> Tensor:
        """The predicted ``O_{t+k}``. ``o_t`` (B, 3, H, W) is required with ``decoder_pixels`` and
        ``residual`` and not read otherwise. With ``residual`` the head's output is added to ``O_t``,
        and with ``warp`` to ``O_t`` resampled at the predicted offsets (:func:`warp`)."""
        for flag, on in (("decoder_pixels", self.pixels is not None), ("residual", self.residual)):
            if on and o_t is None:
                raise ValueError(f"Decoder: {flag} is on, so forward needs o_t")
        x = first_embed + self.pos
        if self.pixels is not None:
            x = x + self.pixels(patchify(o_t, self.patch_size))
        context = quantized if self.token_pos is None else quantized + self.token_pos
        for blk in self.blocks:
            x = blk(x, context)
        x = self.norm(x)
        out = self.to_image(self.head(x), 3)
        if not self.residual:
            return out
        base = o_t if self.flow is None else warp(o_t, self.to_image(self.flow(x), 2), self.warp_reach)
        return out + base.to(out.dtype)

    def to_image(self, x: Tensor, channels: int) -> Tensor:
        """(B, P, channels*p*p), channel-major within a patch -> (B, channels, H, W)."""
        b, g, ps = x.shape[0], self.grid, self.patch_size
        x = x.view(b, g, g, channels, ps, ps).permute(0, 3, 1, 4, 2, 5)
        return x.reshape(b, channels, g * ps, g * ps)


def warp(image: Tensor, offset: Tensor, reach: float = 0.0) -> Tensor:
    """``image`` (B, C, H, W) resampled bilinearly: output pixel (x, y) reads ``image`` at (x + dx, y + dy),
    ``offset`` (B, 2, H, W) holding (dx, dy) in pixels; outside the frame the border pixel is read.

    Bilinear sampling gives an offset the gradient of the image one pixel around where it reads, so
    from a zero offset it cannot find an object that moved further. With ``reach`` > 0 the value is
    the same, but the offsets' gradient is that of the image blurred by a Gaussian of that standard
    deviation in pixels (:func:`gaussian_blur`): it sees an object about ``2 * reach`` pixels away."""
    if reach <= 0:
        return _resample(image, offset)
    soft = _resample(gaussian_blur(image, reach), offset)
    return _resample(image, offset.detach()) + (soft - soft.detach())


def _resample(image: Tensor, offset: Tensor) -> Tensor:
    _, _, h, w = image.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, device=image.device, dtype=torch.float32),
        torch.arange(w, device=image.device, dtype=torch.float32),
        indexing="ij",
    )
    px = xs + offset[:, 0].float()
    py = ys + offset[:, 1].float()
    # grid_sample's coordinates with align_corners=False: pixel centres at (2i + 1) / size - 1
    grid = torch.stack([(2 * px + 1) / w - 1, (2 * py + 1) / h - 1], dim=-1)
    out = F.grid_sample(image.float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.to(image.dtype)


def gaussian_blur(image: Tensor, sigma: float) -> Tensor:
    """``image`` (B, C, H, W) blurred by a separable Gaussian of ``sigma`` pixels (3 sigma each side,
    the border pixels repeated)."""
    k = max(1, int(3 * sigma))
    t = torch.arange(-k, k + 1, device=image.device, dtype=torch.float32)
    g = torch.exp(-0.5 * (t / sigma) ** 2)
    g = (g / g.sum()).to(image.dtype)
    c = image.shape[1]
    x = F.pad(image, (k, k, k, k), mode="replicate")
    x = F.conv2d(x, g.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    return F.conv2d(x, g.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)


# ----------------------------------------------------------------------------- the model


@dataclass
class EncodeOutput:
    z: Tensor  # (B, T, action_dim) the latent action input: downsampled last minus first frame tokens
    z_a: Tensor  # (B, T, action_dim) action embedding (== z without disentangle)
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
    source: Tensor | None = None  # O_t, for losses that compare the two frames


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
            cfg.action_dim,
            cfg.code_dim,
            cfg.codebook_size,
            out_dim=d,
            mode=cfg.quantizer,
            commitment=cfg.commitment,
            dead_code_threshold=cfg.dead_code_threshold,
            usage_decay=cfg.usage_decay,
            all_reduce_fn=all_reduce_fn,
            broadcast_fn=broadcast_fn,
        )
        self.decoder = Decoder(cfg)
        self.apply(self._init_weights)
        if self.decoder.flow is not None:  # no offset at the start: the residual decoder
            nn.init.zeros_(self.decoder.flow.weight)
            nn.init.zeros_(self.decoder.flow.bias)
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

    def _heads(self, z: Tensor) -> tuple[Tensor, Tensor | None]:
        """``(Z_a, Z_v)`` of ``Z``: the split halves through the two heads; ``(Z, None)`` for LAPA."""
        if self.action_head is None:
            return z, None
        half = self.cfg.width // 2
        return self.action_head(z[..., :half]), self.visual_head(z[..., half:])

    def encode(self, o_t: Tensor, o_tk: Tensor) -> EncodeOutput:
        _check_frames("o_t", o_t, self.cfg.image_size)
        _check_frames("o_tk", o_tk, self.cfg.image_size)
        z = self.encoder(o_t, o_tk)
        z_a, z_v = self._heads(z)
        return EncodeOutput(z=z, z_a=z_a, z_v=z_v)

    def quantize(self, z_a: Tensor) -> QuantizeOutput:
        return self.quantizer(z_a)

    def decode(self, o_t: Tensor, quantized: Tensor, light_from: Tensor | None = None) -> Tensor:
        """Predicted ``O_{t+k}`` from ``O_t`` and quantized tokens (B, T, width), e.g. another pair's.
        With ``light``, ``light_from`` (the pair's ``O_{t+k}``) gives the prediction's light; None
        keeps ``O_t``'s. Without ``light`` it is not read."""
        return self._predict(o_t, self.encoder.embed(o_t).detach(), quantized, light_from)

    def _predict(
        self, o_t: Tensor, first_embed: Tensor, quantized: Tensor, light_from: Tensor | None = None
    ) -> Tensor:
        out = self.decoder(first_embed, quantized, o_t)
        if self.cfg.light and light_from is not None:
            out = out * light_ratio(o_t, light_from).to(out.dtype)
        return out

    @torch.no_grad()
    def start_codebook(self, o_t: Tensor, o_tk: Tensor) -> None:
        """Every code set to a quantizer input of these pairs (drawn with torch's generator), as stage 1
        starts its codebook on the first batch. A random model's codes lie far from its inputs and
        give every pair the same latent action; a model started this way tells pairs apart."""
        z_e = self.quantizer.project_in(self.encode(o_t, o_tk).z_a).flatten(0, 1)
        size = self.cfg.codebook_size
        pick = torch.randperm(len(z_e))[:size] if len(z_e) >= size else torch.randint(len(z_e), (size,))
        self.quantizer.codebook.copy_(z_e[pick])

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
        The reversed pair holds the forward pair's frames, so it reuses their patch embeddings and
        spatial tokens (which see one frame at a time) and re-runs only the temporal transformer, where
        the order matters. Without disentangle there is no visual embedding, so neither extra pass is run.
        """
        if reverse and second_view is not None:
            raise ValueError("forward: give either reverse=True or second_view, not both")
        _check_frames("o_t", o_t, self.cfg.image_size)
        _check_frames("o_tk", o_tk, self.cfg.image_size)
        n = o_t.shape[0]
        extra = self.visual_head is not None and (reverse or second_view is not None)
        frames = [o_t, o_tk]
        if extra and second_view is not None:
            _check_frames("second_view[0]", second_view[0], self.cfg.image_size)
            _check_frames("second_view[1]", second_view[1], self.cfg.image_size)
            frames += list(second_view)
        emb = self.encoder.embed(torch.cat(frames))
        emb_t = emb[:n]
        spatial = self.encoder.spatial_tokens(emb)  # (len(frames) * n, P, D)
        s_t, s_tk = spatial[:n], spatial[n : 2 * n]
        if not extra:
            first, second = s_t, s_tk
        elif second_view is not None:
            first, second = torch.cat([s_t, spatial[2 * n : 3 * n]]), torch.cat([s_tk, spatial[3 * n :]])
        else:  # the reversed pair [O_{t+k}, O_t]
            first, second = torch.cat([s_t, s_tk]), torch.cat([s_tk, s_t])
        z = self.encoder.difference(*self.encoder.temporal_tokens(first, second))
        z_a, z_v = self._heads(z[:n])
        z_v_pos = None
        if extra:  # only the visual embedding of the second pair is used
            z_v_pos = self.visual_head(z[n:, :, self.cfg.width // 2 :])
        quant = self.quantizer(z_a)
        # LAPA's decoder reads the first frame's patch embeddings detached: reconstruction does not
        # train the patch embedding through this shortcut, only through the encoder.
        pred = self._predict(o_t, emb_t.detach(), quant.quantized, o_tk)
        return LAMOutput(
            pred=pred,
            target=o_tk,
            z=z[:n],
            z_a=z_a,
            z_v=z_v,
            z_v_pos=z_v_pos,
            indices=quant.indices,
            quant=quant,
            source=o_t,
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
