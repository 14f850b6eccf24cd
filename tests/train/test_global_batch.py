"""Global-batch contrastive losses on 2 real gloo ranks: each rank encodes its half of a fixed batch,
gathers the embeddings and labels (conla.train.distributed.gather_fn), backpropagates, and averages
the gradients over the ranks as DeepSpeed and DDP do. The losses and every gradient must equal those
of one process given the whole batch, so the gather's backward needs no extra world-size factor.
With ``loss.center`` the mean the embeddings are centred on is the global batch's, not a rank's."""

from __future__ import annotations

import copy
import socket
from datetime import timedelta
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

WORLD = 2
N = 8  # the whole batch; 4 pairs a rank
UNCERTAIN = 9
# Rank 0 gets classes 0 1 2 9, rank 1 gets 0 1 9 2: no rank has a positive of its own, so the
# supervised loss is zero without the gather and positive with it; the two 9s get no positives.
LABELS = [0, 1, 2, UNCERTAIN, 0, 1, UNCERTAIN, 2]
TOL = 1e-5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _batch():
    gen = torch.Generator().manual_seed(1)
    o_t = torch.rand(N, 3, 64, 64, generator=gen)
    o_tk = (o_t + 0.2 * torch.rand(N, 3, 64, 64, generator=gen)).clamp(0, 1)
    return o_t, o_tk, torch.tensor(LABELS)


def _step(model, o_t, o_tk, labels, gather, center):
    from conla.models import LossWeights, stage1_losses

    weights = LossWeights(warmup_steps=0, uncertain_id=UNCERTAIN, center=center)
    model.zero_grad(set_to_none=True)
    losses = stage1_losses(model(o_t, o_tk, reverse=True), labels, 10, weights, gather)
    losses["total"].backward()
    grads = {k: p.grad.detach().clone() for k, p in model.named_parameters() if p.grad is not None}
    return {k: v.detach().clone() for k, v in losses.items()}, grads


def _worker(rank: int, port: int, out: str, center: bool) -> None:
    import torch.distributed as dist

    from conla.models import LatentActionModel, lam_config
    from conla.train.distributed import gather_fn

    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo",
        init_method=f"tcp://127.0.0.1:{port}",
        rank=rank,
        world_size=WORLD,
        timeout=timedelta(seconds=60),
    )
    try:
        torch.manual_seed(0)  # the same weights on both ranks, as after DeepSpeed's broadcast
        model = LatentActionModel(lam_config("debug"))
        reference_model = copy.deepcopy(model)
        o_t, o_tk, labels = _batch()
        half = slice(rank * N // WORLD, (rank + 1) * N // WORLD)
        local = (o_t[half], o_tk[half], labels[half])

        losses, grads = _step(model, *local, gather_fn(WORLD), center)
        for g in grads.values():  # the data-parallel average of the gradients
            dist.all_reduce(g)
            g /= WORLD
        for v in losses.values():  # mse/vq are per-rank means: their average is the global one
            dist.all_reduce(v)
            v /= WORLD
        alone, _ = _step(copy.deepcopy(reference_model), *local, None, center)  # this rank's slice alone
        ref_losses, ref_grads = _step(reference_model, o_t, o_tk, labels, None, center)
        torch.save(
            {
                "losses": losses,
                "grads": grads,
                "ref_losses": ref_losses,
                "ref_grads": ref_grads,
                "alone": alone,
            },
            Path(out) / f"rank{rank}.pt",
        )
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module", params=[False, True], ids=["eq4-6", "centred"])
def results(request, tmp_path_factory):
    out = tmp_path_factory.mktemp("global_batch")
    args = (_free_port(), str(out), request.param)
    mp.start_processes(_worker, args=args, nprocs=WORLD, start_method="spawn")
    return [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(WORLD)]


def test_losses_equal_one_process_on_the_whole_batch(results):
    for r in results:
        for key in ("total", "mse", "vq", "action", "visual"):
            assert r["losses"][key].item() == pytest.approx(r["ref_losses"][key].item(), abs=TOL, rel=TOL), (
                key
            )
        assert r["losses"]["action"] > 0 and r["losses"]["visual"] > 0
        # Without the gather no rank has a positive of its own: the supervised term vanishes.
        assert r["alone"]["action"].item() == 0.0


def test_gradients_equal_one_process_on_the_whole_batch(results):
    for r in results:
        assert r["grads"].keys() == r["ref_grads"].keys()
        assert any(k.startswith("encoder.") for k in r["grads"])
        for k, g in r["grads"].items():
            ref = r["ref_grads"][k]
            assert torch.allclose(g, ref, atol=TOL, rtol=TOL), (k, (g - ref).abs().max().item())
    # Both ranks end with the same averaged gradient (the optimizer steps stay in lockstep).
    for k, g in results[0]["grads"].items():
        assert torch.equal(g, results[1]["grads"][k]), k


def test_the_comparison_would_catch_a_missing_gather(results):
    # The same comparison against the losses of a rank's slice alone fails: the test has teeth.
    r = results[0]
    assert abs(r["alone"]["visual"].item() - r["ref_losses"]["visual"].item()) > 100 * TOL
