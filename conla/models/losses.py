"""Stage-1 losses: reconstruction (MSE), supervised contrastive (paper Eq. 4), InfoNCE (Eq. 6), and
their combination with the warmup schedule.

The contrastive losses flatten each sample's tokens into one vector and L2-normalise it (SPEC), and
compute in at least float32 so bf16 training does not round the ``1/temperature``-scaled logits.
Under data parallelism ``stage1_losses`` takes an injected ``gather_fn`` (this package imports no
``torch.distributed``; conla/train/distributed.py has the real one) and computes both losses over the
global batch: every rank gathers the embeddings (with gradients) and the labels, and computes the same
loss over all of them, so 8 ranks x 12 pairs behave like one batch of 96.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

if TYPE_CHECKING:
    from conla.models.lam import LAMOutput

REDUCTIONS = ("mean", "sum")

# ``gather_fn(t)``: ``t`` of every data-parallel rank concatenated along dim 0 in rank order (the same
# result on every rank), differentiable for tensors that require grad.
Gather = Callable[[Tensor], Tensor]


def _check_reduction(reduction: str) -> None:
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction: must be one of {', '.join(REDUCTIONS)}; got {reduction!r}")


def _normalized(z: Tensor, center: bool = False) -> Tensor:
    z = z.flatten(1)
    z = z.to(torch.promote_types(z.dtype, torch.float32))
    if center:  # the part every sample shares carries nothing the loss compares
        z = z - z.mean(dim=0, keepdim=True)
    return F.normalize(z, dim=1)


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


def change_weighted_loss(pred: Tensor, target: Tensor, source: Tensor, weight: float) -> Tensor:
    """Squared error weighted per pixel by how much the pixel changes from ``source`` (O_t) to
    ``target`` (O_{t+k}), our addition (``loss.change_weight``).

    Each pixel's weight is ``1 + weight * d / mean(d)``, with ``d`` the absolute change averaged over
    the colour channels and ``mean(d)`` taken over that image; each image's weighted error is divided
    by its mean weight (``1 + weight``, or 1 where nothing changes), so an error spread evenly costs
    what plain MSE does, and ``weight=0`` is plain MSE. The places an object leaves and reaches weigh
    more than a still background, whatever the scene's overall amount of change.
    """
    pred, target, source = pred.float(), target.float(), source.float()
    change = (target - source).abs().mean(dim=1, keepdim=True)  # (B, 1, H, W)
    relative = change / change.mean(dim=(2, 3), keepdim=True).clamp_min(1e-12)
    w = 1.0 + weight * relative
    per_image = (w * (pred - target).square()).mean(dim=(1, 2, 3)) / w.mean(dim=(1, 2, 3))
    return per_image.mean()


def supervised_contrastive_loss(
    z: Tensor,
    labels: Tensor,
    temperature: float = 0.07,
    reduction: str = "mean",
    no_positive: Tensor | None = None,
    center: bool = False,
) -> Tensor:
    """Supervised contrastive loss (Khosla et al. 2020; paper Eq. 4) over the batch ``z`` (B, ...).

    For anchor ``i``: ``A(i)`` = every other sample, ``P(i)`` = the others with the same label;
    ``loss_i = -1/|P(i)| * sum_p log softmax_{a in A(i)}(z_i . z_a / t)[p]``. Anchors without a
    positive are skipped. ``sum`` is Eq. 4 literally (over the anchors that have positives), ``mean``
    averages over those anchors. With no anchor having a positive the result is a zero that keeps the
    graph, so backward still works.

    ``no_positive`` (bool, (B,)): samples that are nobody's positive and have none of their own (pairs
    whose instruction got no label), though they stay in every ``A(i)`` as negatives; the loss is then
    the one of the same batch with each such sample given a label of its own.

    ``center`` (our addition; False: Eq. 4): the batch's mean embedding is subtracted before the
    normalisation (see :func:`stage1_losses`).
    """
    _check_reduction(reduction)
    n = z.shape[0]
    if labels.shape != (n,):
        raise ValueError(f"labels: expected shape ({n},) to match z, got {tuple(labels.shape)}")
    if no_positive is not None and no_positive.shape != (n,):
        raise ValueError(f"no_positive: expected shape ({n},) to match z, got {tuple(no_positive.shape)}")
    zero = z.sum() * 0.0
    if n < 2:
        return zero
    logits = _similarities(_normalized(z, center), temperature)
    eye = torch.eye(n, dtype=torch.bool, device=z.device)
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)  # stable: logsumexp subtracts the max
    positives = (labels[:, None] == labels[None, :]) & ~eye
    if no_positive is not None:
        keep = ~no_positive.to(device=z.device, dtype=torch.bool)
        positives = positives & keep[:, None] & keep[None, :]
    n_pos = positives.sum(1)
    has_pos = (n_pos > 0).to(log_prob.dtype)
    # where() rather than multiply: the masked diagonal is -inf and -inf * 0 would be NaN.
    per_anchor = -torch.where(positives, log_prob, torch.zeros_like(log_prob)).sum(1) / n_pos.clamp_min(1)
    # Anchors without a positive weigh 0 (a mask, not indexing: no device-to-host sync in the step).
    total = (per_anchor * has_pos).sum()
    return total if reduction == "sum" else total / has_pos.sum().clamp_min(1)


def info_nce_loss(
    z: Tensor, z_pos: Tensor, temperature: float = 0.07, reduction: str = "mean", center: bool = False
) -> Tensor:
    """InfoNCE / NT-Xent (paper Eq. 6) over ``[z; z_pos]`` (2N samples), each row's partner its positive.

    The denominator runs over every other of the 2N samples. ``sum`` is Eq. 6 literally, ``mean``
    averages over the 2N anchors. ``center`` (our addition; False: Eq. 6): the mean of the 2N
    embeddings is subtracted before the normalisation.
    """
    _check_reduction(reduction)
    if z.shape != z_pos.shape:
        raise ValueError(f"z_pos: expected the shape of z {tuple(z.shape)}, got {tuple(z_pos.shape)}")
    n = z.shape[0]
    if n == 0:
        return z.sum() * 0.0
    logits = _similarities(_normalized(torch.cat([z, z_pos]), center), temperature)
    partner = torch.cat([torch.arange(n, 2 * n), torch.arange(n)]).to(z.device)
    per_anchor = F.cross_entropy(logits, partner, reduction="none")  # -log softmax at the partner
    return per_anchor.sum() if reduction == "sum" else per_anchor.mean()


@dataclass
class LossWeights:
    action: float = 1.0
    visual: float = 1.0
    temperature: float = 0.07
    warmup_steps: int = 5000
    # The class id of pairs whose instruction could not be labeled (classes.json ``uncertain_id``):
    # anchors without positives and negatives for everyone else, unless ``uncertain_as_class``.
    uncertain_id: int | None = None
    uncertain_as_class: bool = False
    # ``change_weighted_loss``'s weight in place of plain MSE (0: the paper's MSE).
    change_weight: float = 0.0
    # Both contrastive losses on embeddings minus their batch mean (False: the paper's Eq. 4 and 6).
    center: bool = False


def _gather_all(gather_fn: Gather, tensors: list[Tensor]) -> list[Tensor]:
    """``gather_fn`` over several (B, ...) tensors in one collective: flattened per sample and
    concatenated along the features, gathered, split again (one latency instead of one per tensor)."""
    dtype = tensors[0].dtype
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    flat = [t.flatten(1).to(dtype) for t in tensors]
    gathered = gather_fn(torch.cat(flat, dim=1) if len(flat) > 1 else flat[0])
    return list(gathered.split([f.shape[1] for f in flat], dim=1))


def stage1_losses(
    out: LAMOutput,
    labels: Tensor | None,
    step: int,
    weights: LossWeights,
    gather_fn: Gather | None = None,
) -> dict[str, Tensor]:
    """``total = mse + vq + w_action * action + w_visual * visual`` and each term, for logging.

    With ``weights.change_weight > 0`` the reconstruction term of ``total`` is ``change_weighted_loss``
    (needs ``out.source``), logged as ``mse_weighted``; ``mse`` stays the plain MSE.

    ``action``/``visual`` are exact zeros before ``warmup_steps`` (paper Alg. 1: reconstruction first,
    contrastive terms could collapse an untrained encoder), when the weight is 0, when the model does
    not disentangle, or when their input is missing (``labels`` None / ``out.z_v_pos`` None).
    ``total`` also carries ``0 * z_v.sum()`` so that the visual head gets a (zero) gradient on every
    step: data-parallel wrappers that expect every parameter to get a gradient then do not stall.

    ``gather_fn`` (default: none, this batch only) makes ``action`` and ``visual`` global-batch losses:
    ``z_a``, ``z_v``, ``z_v_pos`` (reversed pair or second view) and the labels of every rank are
    gathered first and every rank computes the same loss over all of them. Its backward must sum each
    rank's gradient for this rank's slice (a reduce-scatter): with the data-parallel average of the
    gradients that gives exactly the gradient of one process on the concatenated batch (``mse``/``vq``
    stay per-rank means, whose average is the global mean). Every rank must call this with the same
    ``step``, ``weights`` and kinds of input, since the gathers are collectives.
    """
    mse = reconstruction_loss(out.pred, out.target)
    recon = mse
    if weights.change_weight > 0:
        if out.source is None:
            raise ValueError("change_weight: the model output carries no source frame (O_t)")
        recon = change_weighted_loss(out.pred, out.target, out.source, weights.change_weight)
    vq = out.quant.loss.float()
    zero = mse.new_zeros(())
    action = visual = zero
    active = step >= weights.warmup_steps
    use_action = active and weights.action > 0 and out.z_v is not None and labels is not None
    use_visual = active and weights.visual > 0 and out.z_v is not None and out.z_v_pos is not None
    z_a, z_v, z_v_pos = out.z_a, out.z_v, out.z_v_pos
    if gather_fn is not None and (use_action or use_visual):
        wanted = ([z_a] if use_action else []) + ([z_v, z_v_pos] if use_visual else [])
        gathered = _gather_all(gather_fn, wanted)
        if use_action:
            z_a = gathered.pop(0)
            labels = gather_fn(labels)
        if use_visual:
            z_v, z_v_pos = gathered
    if use_action:
        no_positive = None
        if weights.uncertain_id is not None and not weights.uncertain_as_class:
            no_positive = labels == weights.uncertain_id
        action = supervised_contrastive_loss(
            z_a, labels, weights.temperature, no_positive=no_positive, center=weights.center
        )
    if use_visual:
        visual = info_nce_loss(z_v, z_v_pos, weights.temperature, center=weights.center)
    total = recon + vq + weights.action * action + weights.visual * visual
    if out.z_v is not None:
        total = total + 0.0 * out.z_v.float().sum()
    terms = {"mse_weighted": recon.detach()} if weights.change_weight > 0 else {}
    return {
        "total": total,
        "mse": mse.detach(),
        **terms,
        "vq": vq.detach(),
        "codebook": out.quant.codebook_loss.detach().float(),
        "commitment": out.quant.commitment_loss.detach().float(),
        "action": action.detach(),
        "visual": visual.detach(),
    }
