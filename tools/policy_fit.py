"""Does the debug policy learn more than the marginal of the action bins from a prepared robot dataset?
Stage 3's model and loss in a plain PyTorch loop (no Ray, no DeepSpeed), scored on the rows it
trains on, so that a policy that predicts one action for every frame is told apart from a pipeline
that feeds it wrong.

    python tools/policy_fit.py outputs/prepare/sim_pickcube                      # Table 1's budget
    python tools/policy_fit.py outputs/prepare/sim_pickcube --steps 8000 --train-vision
    python tools/policy_fit.py outputs/prepare/sim_pickcube --rows 32 --steps 200  # can it memorise 32?

Every ``--steps / 10`` steps it prints, on 256 rows drawn from the training rows: the teacher-forced
token accuracy (each token given the true ones before it, as in training) against always predicting
each position's most common bin, the same for the first token alone (which has no earlier token to
lean on: it must come from the image), and for 64 of them the L1 of the six deltas of the greedy-decoded
action against predicting the median, and how many distinct actions greedy decoding gives.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F

from conla.config import ConfigError
from conla.data.tables import ACTION_COLUMN, pairs_path
from conla.models.actions import ActionBins
from conla.models.policy import ConLAPolicy
from conla.train.policy_data import load_rows


def load(data_dir: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Every row's frame, 7-D action and instruction, as stage 3 and the reference read them."""
    try:
        rows = load_rows(pairs_path(data_dir), None, set(), ACTION_COLUMN, 10**9)
    except ConfigError as err:
        raise SystemExit(str(err)) from None
    return rows["frame"], np.stack([np.asarray(a) for a in rows["target"]]), list(rows["instruction"])


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "data", help="a `conla prepare` output with actions (e.g. outputs/prepare/sim_pickcube)"
    )
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--bins", type=int, default=256)
    parser.add_argument("--rows", type=int, default=0, help="train on this many rows only (0: all)")
    parser.add_argument("--train-vision", action="store_true", help="train the vision tower too")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    frames, actions, instructions = load(args.data)
    rng = np.random.default_rng(args.seed)
    if args.rows:
        keep = rng.choice(len(frames), args.rows, replace=False)
        frames, actions, instructions = frames[keep], actions[keep], [instructions[i] for i in keep]
    bins = ActionBins.fit(actions, args.bins, "quantile")
    targets = torch.from_numpy(bins.encode(actions).astype(np.int64))
    n = len(frames)
    policy = ConLAPolicy.build("debug")
    policy.set_action_head(bins)
    if not args.train_vision:
        policy.freeze_vision()
    policy.train()
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=args.lr, weight_decay=0.0)
    per_token = [np.bincount(targets[:, j].numpy()).max() / n for j in range(targets.shape[1])]
    majority, first_majority = float(np.mean(per_token)), float(per_token[0])
    median = np.median(actions[:, :6], axis=0)
    start, last = time.perf_counter(), {}
    for step in range(1, args.steps + 1):
        idx = rng.integers(0, n, args.batch)
        inputs = policy.inputs(frames[idx], [instructions[i] for i in idx], "cpu")
        logits = policy(**inputs, targets=targets[idx])
        loss = F.cross_entropy(logits.float().reshape(-1, logits.shape[-1]), targets[idx].reshape(-1))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % max(1, args.steps // 10) and step != args.steps:
            continue
        policy.eval()
        with torch.no_grad():
            ev = rng.integers(0, n, 256)
            texts = [instructions[i] for i in ev]
            forced = policy(**policy.inputs(frames[ev], texts, "cpu"), targets=targets[ev])
            hits = forced.argmax(-1) == targets[ev]
            accuracy, first = float(hits.float().mean()), float(hits[:, 0].float().mean())
            greedy = policy.predict_actions(frames[ev[:64]], texts[:64])
        policy.train()
        last = {
            "step": step,
            "teacher_forced_accuracy": accuracy,
            "majority": majority,
            "first_token_accuracy": first,  # no earlier token to lean on: from the image and prompt alone
            "first_token_majority": first_majority,
            "greedy_l1": float(np.abs(greedy[:, :6] - actions[ev[:64], :6]).mean()),
            "median_l1": float(np.abs(median - actions[ev[:64], :6]).mean()),
            "distinct_actions": len({tuple(r) for r in greedy.round(6)}),
        }
        print(
            f"step {step}: cross-entropy {loss.item():.3f}, teacher-forced accuracy {accuracy:.3f} "
            f"(majority {majority:.3f}), first token {first:.3f} (majority {first_majority:.3f}), greedy L1 {last['greedy_l1']:.4f} (median {last['median_l1']:.4f}), "
            f"{last['distinct_actions']}/64 distinct actions ({time.perf_counter() - start:.0f} s)",
            flush=True,
        )
    return last


if __name__ == "__main__":
    main()
