"""Vector quantization of the latent action tokens: VQ-VAE (straight-through) or LAPA's NSVQ.

One codebook of ``codebook_size`` codes of ``code_dim`` is shared by every token position, so a
sequence of 4 tokens over 8 codes gives 8^4 latent actions. Inputs of ``dim`` are projected to
``code_dim`` for the nearest-code search (no projection when they are already ``code_dim``: LAPA
projects before its conv stack) and projected to ``out_dim`` (default ``dim``) afterwards.

- ``vq``: ``loss = ||sg[z_e] - q||^2 + commitment * ||z_e - sg[q]||^2`` with straight-through gradients.
- ``nsvq`` (noise substitution, Vali & Backstrom 2022, as used by LAPA): in training the quantized
  vector is ``z_e + ||z_e - q|| * n / ||n||`` with Gaussian ``n``; the codebook and the encoder both get
  gradients through that expression, so there is no codebook/commitment loss. In eval the hard code
  ``q`` is used.
- ``none`` (a diagnostic of ours, not a model of the paper's): the decoder reads ``z_e`` itself, in
  training and in eval, so nothing is lost to the codes. The codebook still follows ``z_e`` through
  the codebook term alone (no commitment term, so the encoder feels no pull towards the codes) and
  the nearest codes are still reported, so code statistics stay measurable; they are what a
  quantizer would have had to carry, not what the decoder used (``conla label-latents`` refuses
  such an export).

Usage statistics (batch usage, perplexity, and the usage EMA that decides which codes are dead) come
from per-code counts summed with an injected ``all_reduce_fn`` so that every data-parallel rank sees
the same numbers without this module importing ``torch.distributed`` itself. Collectives run only in
training mode, so eval/labeling on a single process never waits for peers.

Unused codes are replaced in one of two ways (``CODE_REPLACEMENTS``; the trainer decides when):

- ``ema``: codes whose usage EMA is below ``dead_code_threshold`` are re-drawn from vectors of the
  current batch (:meth:`VectorQuantizer.replace_dead_codes`), every few steps (the trainer's
  ``loss.dead_codes``: the whole run, or warm-up only).
- ``lapa``: LAPA's ``NSVQ.replace_unused_codebooks`` (``laq/laq_model/nsvq.py``), called by
  ``LatentActionQuantization.forward`` at steps 10, 20, ..., 90, 100, 200, ..., 900 and 1000, 1500,
  ..., 4500 (:func:`lapa_replacement_due`) with ``num_batches`` = the batch size: codes used fewer
  than ``0.1 x batch`` times since the last replacement take the value of a used code plus ``1e-12``
  Gaussian noise, and the counts restart (:meth:`VectorQuantizer.replace_unused_codes`). This is
  the version of LAPA's public code after its fix for index collapse (LAPA issue #17; the earlier
  version replaced at steps 1, 101, ... against a fixed 0.01 x 896 uses). LAPA counts on each
  process against its own batch; here the counts are summed over ranks and compared with the
  global batch of one forward, and the picks come from rank 0, so the replicas stay identical. In
  float32 the noise is below the resolution of the codes, so a replaced code starts as an exact
  copy, which ``argmin`` picks only once the original has moved away: LAPA's rule, kept as it is.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, get_args

import torch
import torch.nn.functional as F
from torch import Tensor, nn

Collective = Callable[[Tensor], Tensor]

QuantizerMode = Literal["vq", "nsvq", "none"]
CodeReplacement = Literal["ema", "lapa"]
QUANTIZERS: tuple[str, ...] = get_args(QuantizerMode)
CODE_REPLACEMENTS: tuple[str, ...] = get_args(CodeReplacement)
# LAPA's NSVQ(discarding_threshold=0.1).replace_unused_codebooks(num_batches=batch size): a code is
# unused when it was picked fewer than this fraction of the batch size since the last replacement.
LAPA_DISCARD_THRESHOLD = 0.1
LAPA_REPLACE_NOISE = 1e-12


def lapa_replacement_due(step: int) -> bool:
    """LAPA's schedule (``LatentActionQuantization.forward``): every 10 steps below 100, every 100
    below 1,000, every 500 below 5,000; never after."""
    return step > 0 and (
        (step % 10 == 0 and step < 100)
        or (step % 100 == 0 and step < 1000)
        or (step % 500 == 0 and step < 5000)
    )


def _identity(t: Tensor) -> Tensor:
    return t


def _no_autocast(device: torch.device) -> contextlib.AbstractContextManager:
    # Inside a bf16 autocast region a float32 matmul would still run in bf16; the meta device has no autocast.
    if device.type in ("cpu", "cuda", "xpu", "mps"):
        return torch.autocast(device.type, enabled=False)
    return contextlib.nullcontext()


@dataclass
class QuantizeOutput:
    quantized: Tensor  # (B, T, dim): projected back, with the gradient path of the chosen mode
    indices: Tensor  # (B, T) int64 code ids
    loss: Tensor  # codebook_loss + commitment * commitment_loss (0 for nsvq)
    codebook_loss: Tensor
    commitment_loss: Tensor
    usage: Tensor  # fraction of the codes used in this (global) batch, detached
    perplexity: Tensor  # exp(entropy of the batch code histogram), in [1, codebook_size], detached
    z_e: Tensor  # (B, T, code_dim) pre-quantization vectors, what replace_dead_codes samples from


class VectorQuantizer(nn.Module):
    def __init__(
        self,
        dim: int,
        code_dim: int,
        codebook_size: int,
        *,
        out_dim: int | None = None,
        mode: str = "vq",
        commitment: float = 0.25,
        dead_code_threshold: float = 0.03,
        usage_decay: float = 0.99,
        all_reduce_fn: Collective | None = None,
        broadcast_fn: Collective | None = None,
    ) -> None:
        super().__init__()
        if mode not in QUANTIZERS:
            raise ValueError(f"quantizer: must be one of {', '.join(QUANTIZERS)}; got {mode!r}")
        self.mode = mode
        self.codebook_size = codebook_size
        self.commitment = commitment
        self.dead_code_threshold = dead_code_threshold
        self.usage_decay = usage_decay
        self.project_in = nn.Linear(dim, code_dim) if dim != code_dim else nn.Identity()
        self.codebook = nn.Parameter(torch.randn(codebook_size, code_dim))
        self.project_out = nn.Linear(code_dim, out_dim or dim)
        # Starts uniform so no code counts as dead before it has had a chance to be used.
        self.register_buffer("usage_ema", torch.full((codebook_size,), 1.0 / codebook_size))
        # Uses of each code (over all ranks) since the last LAPA-style replacement.
        self.register_buffer("use_counts", torch.zeros(codebook_size))
        self.set_collectives(all_reduce_fn, broadcast_fn)

    def set_collectives(
        self, all_reduce_fn: Collective | None, broadcast_fn: Collective | None = None
    ) -> None:
        """``all_reduce_fn(t)`` returns the sum of ``t`` over ranks; ``broadcast_fn(t)`` returns rank 0's ``t``.

        Both default to the identity (one process). The trainer sets them once the process group exists.
        """
        self.all_reduce_fn = all_reduce_fn or _identity
        self.broadcast_fn = broadcast_fn or _identity

    # ------------------------------------------------------------------ lookup

    def nearest(self, z_e: Tensor) -> Tensor:
        """Index of the nearest code (Euclidean) for each vector of ``z_e`` (..., code_dim)."""
        # float32 even under bf16 so near-ties between codes are not decided by rounding.
        with _no_autocast(z_e.device):
            z = z_e.float()
            cb = self.codebook.float()
            dist = z.pow(2).sum(-1, keepdim=True) - 2 * z @ cb.t() + cb.pow(2).sum(-1)
            return dist.argmin(-1)

    @torch.no_grad()
    def indices(self, z: Tensor) -> Tensor:
        """Code ids (B, T) for inputs ``z`` (B, T, dim); no statistics, no collectives (for labeling)."""
        return self.nearest(self.project_in(z))

    def embed(self, indices: Tensor) -> Tensor:
        """Codes for ``indices`` projected to ``dim``: what the decoder sees for those latent actions."""
        return self.project_out(self.codebook[indices])

    # ------------------------------------------------------------------ forward

    def forward(self, z: Tensor) -> QuantizeOutput:
        z_e = self.project_in(z)
        indices = self.nearest(z_e)
        q = self.codebook[indices].to(z_e.dtype)
        zero = z_e.new_zeros((), dtype=torch.float32)
        if self.mode == "vq":
            codebook_loss = F.mse_loss(q.float(), z_e.detach().float())
            commitment_loss = F.mse_loss(z_e.float(), q.detach().float())
            loss = codebook_loss + self.commitment * commitment_loss
            q_out = z_e + (q - z_e).detach()  # straight-through: value q, gradient to z_e
        elif self.mode == "none":
            codebook_loss = loss = F.mse_loss(q.float(), z_e.detach().float())
            commitment_loss = zero
            q_out = z_e
        else:
            codebook_loss = commitment_loss = loss = zero
            if self.training:
                noise = torch.randn_like(z_e)
                err = (z_e - q).norm(dim=-1, keepdim=True)
                q_out = z_e + err * noise / noise.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            else:
                q_out = q
        usage, perplexity = self._statistics(indices)
        return QuantizeOutput(
            quantized=self.project_out(q_out),
            indices=indices,
            loss=loss,
            codebook_loss=codebook_loss,
            commitment_loss=commitment_loss,
            usage=usage,
            perplexity=perplexity,
            z_e=z_e,
        )

    @torch.no_grad()
    def _statistics(self, indices: Tensor) -> tuple[Tensor, Tensor]:
        flat = indices.reshape(-1)
        # scatter_add rather than bincount: fixed output size, so it also runs on the meta device.
        counts = torch.zeros(self.codebook_size, device=flat.device, dtype=torch.float32)
        counts.scatter_add_(0, flat, torch.ones_like(flat, dtype=torch.float32))
        if self.training:
            counts = self.all_reduce_fn(counts)
        probs = counts / counts.sum().clamp_min(1.0)
        usage = (counts > 0).float().mean()
        perplexity = torch.exp(-(probs * probs.clamp_min(1e-12).log()).sum())
        if self.training:
            if self.usage_ema.dtype != torch.float32:
                # A bf16 cast of the module (DeepSpeed bf16) would round away the 1% EMA updates.
                self.usage_ema = self.usage_ema.float()
            self.usage_ema.mul_(self.usage_decay).add_(
                probs.to(self.usage_ema.dtype), alpha=1 - self.usage_decay
            )
            if self.use_counts.dtype != torch.float32:
                self.use_counts = self.use_counts.float()
            self.use_counts.add_(counts)
        return usage, perplexity

    # ------------------------------------------------------------------ dead codes

    @torch.no_grad()
    def dead_codes(self) -> Tensor:
        """Boolean mask (codebook_size,) of codes whose usage EMA is below the threshold."""
        return self.usage_ema < self.dead_code_threshold

    @torch.no_grad()
    def replace_dead_codes(self, z_e_batch: Tensor) -> int:
        """Reinitialise dead codes from random vectors of ``z_e_batch`` (..., code_dim); returns how many.

        The trainer calls this every few steps (of the run, or of warm-up only). The dead set comes from the all-reduced EMA, so it
        is the same on every rank, and the new codes are taken from rank 0 via ``broadcast_fn`` so the
        replicas stay identical. Replaced codes restart at uniform usage so they get time to be picked.
        """
        dead = self.dead_codes()
        n_dead = int(dead.sum())
        if n_dead == 0:
            return 0
        pool = z_e_batch.detach().reshape(-1, z_e_batch.shape[-1]).to(self.codebook.dtype)
        if pool.shape[0] >= n_dead:
            pick = torch.randperm(pool.shape[0], device=pool.device)[:n_dead]
        else:
            pick = torch.randint(pool.shape[0], (n_dead,), device=pool.device)
        new = self.broadcast_fn(pool[pick].contiguous())
        self.codebook[dead] = new.to(self.codebook.device)
        self.usage_ema[dead] = 1.0 / self.codebook_size
        return n_dead

    @torch.no_grad()
    def replace_unused_codes(self, batch_size: int) -> int:
        """LAPA's replacement (``NSVQ.replace_unused_codebooks(num_batches=batch_size)``): codes used
        fewer than ``LAPA_DISCARD_THRESHOLD x batch_size`` times since the last call take the value of
        a used code (plus ``LAPA_REPLACE_NOISE`` Gaussian noise); the counts restart. Returns how many
        were replaced. ``batch_size``: pairs in one forward over all ranks (the counts are summed over
        ranks).

        The trainer calls this on LAPA's schedule (:func:`lapa_replacement_due`). Every rank finds
        the same unused set from the summed counts; the new codes come from rank 0 through
        ``broadcast_fn``. When no code is used enough LAPA adds the noise to every code, which
        changes nothing in float32; here nothing is replaced.
        """
        unused = self.use_counts < LAPA_DISCARD_THRESHOLD * batch_size
        n_unused, n_used = int(unused.sum()), int((~unused).sum())
        self.use_counts.zero_()
        if n_unused == 0 or n_used == 0:
            return 0
        used = self.codebook[~unused]
        # As LAPA: the first used codes in order when there are enough, else the used codes repeated
        # and shuffled.
        pick = torch.arange(n_unused, device=used.device)
        if n_used < n_unused:
            repeated = torch.arange(n_used, device=used.device).repeat(n_unused // n_used + 1)
            pick = repeated[torch.randperm(repeated.numel(), device=used.device)][:n_unused]
        new = used[pick] + LAPA_REPLACE_NOISE * torch.randn_like(used[pick])
        new = self.broadcast_fn(new.contiguous())
        self.codebook[unused] = new.to(self.codebook.dtype)
        return n_unused
