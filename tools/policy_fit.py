"""Does the debug policy learn more than the marginal of the action bins from a prepared robot dataset?
Stage 3's model and loss in a plain PyTorch loop (no Ray, no DeepSpeed), scored on the rows it
trains on, so that a policy that predicts one action for every frame is told apart from a pipeline
that feeds it wrong.

    python tools/policy_fit.py outputs/prepare/sim_pickcube                      # Table 1's budget
    python tools/policy_fit.py outputs/prepare/sim_pickcube --steps 8000 --train-vision
    python tools/policy_fit.py outputs/prepare/sim_pickcube --rows 32 --steps 200  # can it memorise 32?
    python tools/policy_fit.py outputs/prepare/sim_pickcube --decoding parallel     # no token fed back

Every ``--steps / 10`` steps it prints, on 256 rows drawn from the training rows: the teacher-forced
token accuracy (each token given the true ones before it, as in training) against always predicting
each position's most common bin, the same for the first token alone (which has no earlier token to
lean on: it must come from the image), and for 64 of them the L1 of the six deltas of the greedy-decoded
action against predicting the median, how many distinct actions greedy decoding gives, and where the
action slots look: the share of their attention on the image tokens, averaged over the language
model's layers and heads, against the share that uniform attention would give.

``--probe`` trains, in place of the language model, a two-layer MLP (256 units) on the frozen vision
tower's image features (the layer and tokens LLaVA hands to its projector), one 256-way softmax per
action dimension, with the same steps, batch, optimizer and rows: can the image features alone be
fitted at this budget? The features get one common scale, or with ``--standardize`` each is
standardised over the rows (for the policy, ``--standardize`` does the same before its projector);
``--held-out 0.2`` holds out clips as stage 3 does and scores them as well. The probe's action bins
are fitted on all rows, its median on the training rows.

    python tools/policy_fit.py outputs/prepare/sim_pickcube --probe --standardize --held-out 0.2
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
from conla.train.policy_data import load_rows, split_clips


def load(data_dir: str) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """Every row's frame, 7-D action, instruction and clip, as stage 3 and the reference read them."""
    try:
        rows = load_rows(pairs_path(data_dir), None, set(), ACTION_COLUMN, 10**9)
    except ConfigError as err:
        raise SystemExit(str(err)) from None
    actions = np.stack([np.asarray(a) for a in rows["target"]])
    return rows["frame"], actions, list(rows["instruction"]), list(rows["clip_id"])


class AttentionShare:
    """The share of the action slots' attention on the image tokens, read from each attention layer of
    the language model during one forward pass (eager attention returns the weights)."""

    def __init__(self, policy: ConLAPolicy) -> None:
        self.policy, self.weights = policy, []
        self.layers = [m for name, m in policy.language_model.named_modules() if name.endswith("self_attn")]

    def __call__(self, inputs: dict, targets: torch.Tensor) -> tuple[float, float]:
        self.weights.clear()
        hooks = [
            m.register_forward_hook(lambda _m, _a, out: self.weights.append(out[1])) for m in self.layers
        ]
        implementation = self.policy.vlm.config._attn_implementation
        self.policy.vlm.set_attn_implementation("eager")
        try:
            self.policy(**inputs, targets=targets)
        finally:
            self.policy.vlm.set_attn_implementation(implementation)
            for hook in hooks:
                hook.remove()
        k = self.policy.spec.num_tokens
        image = (inputs["input_ids"] == self.policy.spec.image_token_id).float()  # (B, L)
        slots = torch.stack([w[:, :, -k:, :] for w in self.weights])  # (layers, B, heads, k, L)
        share = (slots * image[None, :, None, None, :]).sum(-1).mean()
        uniform = (image.sum(-1) / inputs["attention_mask"].sum(-1)).mean()
        return float(share), float(uniform)


def image_features(policy: ConLAPolicy, frames: np.ndarray) -> torch.Tensor:
    """(N, tokens, width): the vision tower's features that LLaVA hands to its projector."""
    layer = policy.vlm.config.vision_feature_layer
    with torch.no_grad():
        return torch.cat(
            [
                policy.vision_tower(
                    pixel_values=policy.pixel_values(frames[i : i + 256]), output_hidden_states=True
                ).hidden_states[layer][:, 1:]
                for i in range(0, len(frames), 256)
            ]
        )


def standardize_projector_input(policy: ConLAPolicy, frames: np.ndarray) -> None:
    """Every image feature (token, channel) standardised with its mean and spread over ``frames``
    before the projector: the frozen tower's features, fixed, as the probe sees them."""
    features = image_features(policy, frames)
    mean, std = features.mean(0), features.std(0) + 1e-6
    policy.vlm.model.multi_modal_projector.register_forward_pre_hook(lambda _m, a: ((a[0] - mean) / std,))


def probe(frames, targets, bins: ActionBins, actions, held_out: np.ndarray, args) -> dict:
    """A two-layer MLP on the frozen random vision tower's image features, trained like the policy on
    the rows not ``held_out``; scored on those rows and, where there are any, on the held-out ones."""
    policy = ConLAPolicy.build("debug")
    features = image_features(policy, frames).flatten(1)
    if args.standardize:
        features = (features - features.mean(0)) / (features.std(0) + 1e-6)
    else:
        features = features / features.std()  # one scale for all: the offsets of each feature stay
    dims, size = targets.shape[1], bins.bins
    net = torch.nn.Sequential(
        torch.nn.Linear(features.shape[1], 256),
        torch.nn.GELU(),
        torch.nn.Linear(256, 256),
        torch.nn.GELU(),
        torch.nn.Linear(256, dims * size),
    )
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=0.0)
    rng = np.random.default_rng(args.seed)
    train = np.flatnonzero(~held_out)
    median = np.median(actions[train, :6], axis=0)
    for _ in range(args.steps):
        idx = train[rng.integers(0, len(train), args.batch)]
        logits = net(features[idx]).view(-1, size)
        loss = F.cross_entropy(logits, targets[idx].reshape(-1))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        tokens = net(features).view(len(frames), dims, size).argmax(-1)
    predicted = bins.decode(tokens.numpy())

    def scores(rows: np.ndarray) -> dict:
        return {
            "token_accuracy": float((tokens[rows] == targets[rows]).float().mean()),
            "first_token_accuracy": float((tokens[rows, 0] == targets[rows, 0]).float().mean()),
            "greedy_l1": float(np.abs(predicted[rows, :6] - actions[rows, :6]).mean()),
            "median_l1": float(np.abs(median - actions[rows, :6]).mean()),
            "distinct_actions": len({tuple(r) for r in predicted[rows].round(6)}),
        }

    result = scores(train)
    parts = [("training rows", result)]
    if held_out.any():
        result["held_out"] = scores(np.flatnonzero(held_out))
        parts.append(("held-out clips", result["held_out"]))
    scaling = "each feature standardised" if args.standardize else "one scale for all features"
    for name, r in parts:
        print(
            f"MLP on the frozen tower's features ({scaling}), {args.steps} steps of {args.batch}, {name}: token "
            f"accuracy {r['token_accuracy']:.3f}, first token {r['first_token_accuracy']:.3f}, greedy L1 "
            f"{r['greedy_l1']:.4f} (median {r['median_l1']:.4f}), {r['distinct_actions']} distinct actions",
            flush=True,
        )
    return result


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
    parser.add_argument(
        "--decoding",
        choices=("autoregressive", "parallel"),
        default="autoregressive",
        help="parallel: every action token from the image and prompt alone, none fed back (model.decoding)",
    )
    parser.add_argument(
        "--max-prompt-tokens",
        type=int,
        default=64,
        help="prompt tokens kept after the image tokens (stage 3's model.max_prompt_tokens; the debug tokenizer's are bytes)",
    )
    parser.add_argument(
        "--standardize",
        action="store_true",
        help="standardise each image feature over the rows before the projector (frozen tower only)",
    )
    parser.add_argument(
        "--held-out",
        type=float,
        default=0.0,
        help="--probe only: hold out this share of the clips as stage 3 does (data.val_fraction, hashed with --seed)",
    )
    parser.add_argument(
        "--probe",
        action="store_true",
        help="an MLP on the frozen tower's image features instead of the policy",
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    frames, actions, instructions, clips = load(args.data)
    rng = np.random.default_rng(args.seed)
    if args.rows:
        keep = rng.choice(len(frames), args.rows, replace=False)
        frames, actions, instructions = frames[keep], actions[keep], [instructions[i] for i in keep]
        clips = [clips[i] for i in keep]
    bins = ActionBins.fit(actions, args.bins, "quantile")
    targets = torch.from_numpy(bins.encode(actions).astype(np.int64))
    n = len(frames)
    if args.probe:
        held_out = split_clips(clips, args.held_out, args.seed) if args.held_out else set()
        return probe(frames, targets, bins, actions, np.array([c in held_out for c in clips]), args)
    policy = ConLAPolicy.build("debug", decoding=args.decoding, max_prompt_tokens=args.max_prompt_tokens)
    if args.standardize:
        if args.train_vision:
            parser.error("--standardize needs the frozen tower (its statistics are taken once)")
        standardize_projector_input(policy, frames)
    attention = AttentionShare(policy)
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
            share, uniform = attention(policy.inputs(frames[ev[:64]], texts[:64], "cpu"), targets[ev[:64]])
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
            "image_attention": share,  # the action slots' attention on the image tokens
            "uniform_image_attention": uniform,  # what attending to every token alike gives
        }
        print(
            f"step {step}: cross-entropy {loss.item():.3f}, teacher-forced accuracy {accuracy:.3f} "
            f"(majority {majority:.3f}), first token {first:.3f} (majority {first_majority:.3f}), greedy L1 {last['greedy_l1']:.4f} (median {last['median_l1']:.4f}), "
            f"{last['distinct_actions']}/64 distinct actions, attention on the image {share:.3f} (uniform {uniform:.3f}) "
            f"({time.perf_counter() - start:.0f} s)",
            flush=True,
        )
    return last


if __name__ == "__main__":
    main()
