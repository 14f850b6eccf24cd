"""The data-parallel collectives that the models take as injected functions (conla/models imports no
``torch.distributed``): the quantizer's codebook all-reduce and broadcast, and the gather that makes
the contrastive losses global-batch losses.

All of them act on the default process group (the one Ray Train / DeepSpeed set up), and every rank
must call them in the same order with tensors of the same shape.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.distributed as dist
from torch import Tensor

Collective = Callable[[Tensor], Tensor]


def quantizer_collectives(world_size: int) -> tuple[Collective | None, Collective | None]:
    """(all_reduce_fn, broadcast_fn) for the quantizer's codebook statistics and dead-code picks;
    ``(None, None)`` on one rank."""
    if world_size == 1:
        return None, None

    def all_reduce(t: Tensor) -> Tensor:
        dist.all_reduce(t)
        return t

    def broadcast(t: Tensor) -> Tensor:
        dist.broadcast(t, src=0)
        return t

    return all_reduce, broadcast


# torch 2.13 deprecates the *_into_tensor / *_tensor names for the *_single ones; older torch (a GPU
# cluster's own build) has only the former.
_all_gather_single = getattr(dist, "all_gather_single", None) or dist.all_gather_into_tensor
_reduce_scatter_single = getattr(dist, "reduce_scatter_single", None) or dist.reduce_scatter_tensor


def _gathered(t: Tensor) -> Tensor:
    t = t.contiguous()
    out = t.new_empty((dist.get_world_size() * t.shape[0], *t.shape[1:]))
    _all_gather_single(out, t)
    return out


class _GatherWithGrad(torch.autograd.Function):
    """All-gather along dim 0 whose backward is a sum reduce-scatter: this rank's slice gets the sum of
    every rank's gradient for it, since every rank's loss depends on every rank's embeddings."""

    @staticmethod
    def forward(ctx, t: Tensor) -> Tensor:  # type: ignore[override]
        return _gathered(t)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        grad = grad.contiguous()
        out = grad.new_empty((grad.shape[0] // dist.get_world_size(), *grad.shape[1:]))
        _reduce_scatter_single(out, grad)
        return out


def all_gather(t: Tensor) -> Tensor:
    """``t`` of every rank concatenated along dim 0 in rank order, the same on every rank;
    differentiable when ``t`` requires grad (labels and other integer tensors take a plain gather)."""
    return _GatherWithGrad.apply(t) if t.requires_grad else _gathered(t)


def gather_fn(world_size: int) -> Collective | None:
    """The ``gather_fn`` of ``conla.models.losses.stage1_losses``: None (no collective) on one rank.

    Gradient scale: every rank computes the same global loss ``L`` from the gathered embeddings, and
    the backward sums the ``W`` ranks' (equal) gradients for each slice, so rank ``r``'s encoder gets
    ``W * dL/dz_r``; the data-parallel average over the ``W`` ranks (DeepSpeed, DDP) then gives
    ``sum_r dL/dz_r * dz_r/dtheta = dL/dtheta``, one process's gradient on the concatenated batch, with
    no extra factor (tests/train/test_global_batch.py checks it on real gloo process groups).
    """
    return all_gather if world_size > 1 else None
