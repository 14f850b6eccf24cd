"""Stage-1 losses: reconstruction (MSE), supervised contrastive (paper Eq. 4), InfoNCE (Eq. 6), and
their combination with the warmup schedule.

The contrastive losses flatten each sample's tokens into one vector and L2-normalise it (SPEC), and
compute in at least float32 so bf16 training does not round the ``1/temperature``-scaled logits.
They see only the batch they are given: under data parallelism that is the local batch unless the
caller gathers embeddings first, so a class-aware sampler must put positives on every rank.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

if TYPE_CHECKING:
    from conla.models.lam import LAMOutput

REDUCTIONS = ("mean", "sum")


def _check_reduction(reduction: str) -> None:
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction: must be one of {', '.join(REDUCTIONS)}; got {reduction!r}")


def _normalized(z: Tensor) -> Tensor:
    z = z.flatten(1)
    return F.normalize(z.to(torch.promote_types(z.dtype, torch.float32)), dim=1)


def _no_autocast(device: torch.device) -> contextlib.AbstractContextManager:
    # Inside a bf16 autocast region the similarity matmul would run in bf16 despite the float32 inputs.
    if device.type in ("cpu", "cuda", "xpu", "mps"):
        return torch.autocast(device.type, enabled=False)
    return contextlib.nullcontext()


def _similarities(zn: Tensor, temperature: float) -> Tensor:
    """Cosine similarities / temperature with the diagonal (self-pairs) masked to -inf."""
    with _no_autocast(zn.device):
        logits = zn @ zn.t() / temperature
    eye = torch.eye(zn.shape[0], dtype=torch.bool, device=zn.device)
    return logits.masked_fill(eye, float("-inf"))


def reconstruction_loss(pred: Tensor, target: Tensor) -> Tensor:
    return F.mse_loss(pred.float(), target.float())


def supervised_contrastive_loss(
    z: Tensor, labels: Tensor, temperature: float = 0.07, reduction: str = "mean"
) -> Tensor:
    """Supervised contrastive loss (Khosla et al. 2020; paper Eq. 4) over the batch ``z`` (B, ...).

    For anchor ``i``: ``A(i)`` = every other sample, ``P(i)`` = the others with the same label;
    ``loss_i = -1/|P(i)| * sum_p log softmax_{a in A(i)}(z_i . z_a / t)[p]``. Anchors without a
    positive are skipped. ``sum`` is Eq. 4 literally (over the anchors that have positives), ``mean``
    averages over those anchors. With no anchor having a positive the result is a zero that keeps the
    graph, so backward still works.
    """
    _check_reduction(reduction)
    n = z.shape[0]
    if labels.shape != (n,):
        raise ValueError(f"labels: expected shape ({n},) to match z, got {tuple(labels.shape)}")
    zero = z.sum() * 0.0
    if n < 2:
        return zero
    logits = _similarities(_normalized(z), temperature)
    eye = torch.eye(n, dtype=torch.bool, device=z.device)
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)  # stable: logsumexp subtracts the max
    positives = (labels[:, None] == labels[None, :]) & ~eye
    n_pos = positives.sum(1)
    has_pos = (n_pos > 0).to(log_prob.dtype)
    # where() rather than multiply: the masked diagonal is -inf and -inf * 0 would be NaN.
    per_anchor = -torch.where(positives, log_prob, torch.zeros_like(log_prob)).sum(1) / n_pos.clamp_min(1)
    # Anchors without a positive weigh 0 (a mask, not indexing: no device-to-host sync in the step).
    total = (per_anchor * has_pos).sum()
    return total if reduction == "sum" else total / has_pos.sum().clamp_min(1)


def info_nce_loss(z: Tensor, z_pos: Tensor, temperature: float = 0.07, reduction: str = "mean") -> Tensor:
    """InfoNCE / NT-Xent (paper Eq. 6) over ``[z; z_pos]`` (2N samples), each row's partner its positive.

    The denominator runs over every other of the 2N samples. ``sum`` is Eq. 6 literally, ``mean``
    averages over the 2N anchors.
    """
    _check_reduction(reduction)
    if z.shape != z_pos.shape:
        raise ValueError(f"z_pos: expected the shape of z {tuple(z.shape)}, got {tuple(z_pos.shape)}")
    n = z.shape[0]
    if n == 0:
        return z.sum() * 0.0
    logits = _similarities(_normalized(torch.cat([z, z_pos])), temperature)
    partner = torch.cat([torch.arange(n, 2 * n), torch.arange(n)]).to(z.device)
    per_anchor = F.cross_entropy(logits, partner, reduction="none")  # -log softmax at the partner
    return per_anchor.sum() if reduction == "sum" else per_anchor.mean()


@dataclass
class LossWeights:
    action: float = 1.0
    visual: float = 1.0
    temperature: float = 0.07
    warmup_steps: int = 5000


def stage1_losses(
    out: LAMOutput, labels: Tensor | None, step: int, weights: LossWeights
) -> dict[str, Tensor]:
    """``total = mse + vq + w_action * action + w_visual * visual`` and each term, for logging.

    ``action``/``visual`` are exact zeros before ``warmup_steps`` (paper Alg. 1: reconstruction first,
    contrastive terms could collapse an untrained encoder), when the weight is 0, when the model does
    not disentangle, or when their input is missing (``labels`` None / ``out.z_v_pos`` None).
    ``total`` also carries ``0 * z_v.sum()`` so that the visual head gets a (zero) gradient on every
    step: data-parallel wrappers that expect every parameter to get a gradient then do not stall.
    """
    mse = reconstruction_loss(out.pred, out.target)
    vq = out.quant.loss.float()
    zero = mse.new_zeros(())
    action = visual = zero
    active = step >= weights.warmup_steps
    if active and weights.action > 0 and out.z_v is not None and labels is not None:
        action = supervised_contrastive_loss(out.z_a, labels, weights.temperature)
    if active and weights.visual > 0 and out.z_v is not None and out.z_v_pos is not None:
        visual = info_nce_loss(out.z_v, out.z_v_pos, weights.temperature)
    total = mse + vq + weights.action * action + weights.visual * visual
    if out.z_v is not None:
        total = total + 0.0 * out.z_v.float().sum()
    return {
        "total": total,
        "mse": mse.detach(),
        "vq": vq.detach(),
        "codebook": out.quant.codebook_loss.detach().float(),
        "commitment": out.quant.commitment_loss.detach().float(),
        "action": action.detach(),
        "visual": visual.detach(),
    }
