"""What the contrastive terms do to stage 1 when they switch on after warm-up: the checks of
docs/ablation.md, "Why the contrastive decoders ignore their latent".

    python tools/contrastive_switch_on.py                              # conla, weights 1, warm-up 300
    python tools/contrastive_switch_on.py --warmup 1000                # a longer warm-up
    python tools/contrastive_switch_on.py --weight 0.01                # both contrastive weights 0.01
    python tools/contrastive_switch_on.py --preset action --batch 96 --classes-per-batch 8

Trains the study's model (configs/study/stage1.yaml: the debug LAM at 64 px without the patch
LayerNorm and with O_t's pixels in the decoder, AdamW at a constant 3e-4, betas 0.9/0.99, gradient
clipping at 0.5, class-aware batches) in this process on one core, on prepared pairs
(default: the hidden-cue study data), for ``--steps`` steps. Every 10 steps around the switch-on it
prints the batch's ``latent/z_a_cosine`` (stage 1's own diagnostic) split into same-class and
other-class pairs; every ``--every`` steps the gradient norm of each loss term on each part of the
model (taken before the step's own backward) and the held-out reconstruction as a share of copying
O_t, with the pair's own tokens and with another pair's. A replica of stage 1's step without Ray or
DeepSpeed, for looking inside one step; ``conla stage1`` logs the same two diagnostics.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from conla.data.frames import decode_pairs, pair_tensors
from conla.data.tables import pairs_path, parquet_files
from conla.models.lam import LatentActionModel, lam_config
from conla.models.losses import (
    LossWeights,
    info_nce_loss,
    reconstruction_loss,
    stage1_losses,
    supervised_contrastive_loss,
)
from conla.models.quantizer import lapa_replacement_due
from conla.train.data import class_aware_draw
from conla.train.stage1 import DEAD_CODE_EVERY, latent_diagnostics

COLUMNS = ("frame_t", "frame_tk", "encoding", "height", "width", "class_id")
WEIGHTS = {"lapa": (0.0, 0.0), "action": (1.0, 0.0), "conla": (1.0, 1.0)}


def load_pairs(data_dir: str):
    table = pa.concat_tables(
        [pq.read_table(f, columns=list(COLUMNS)) for f in parquet_files(pairs_path(data_dir))]
    )
    batch = {name: np.array(table.column(name).to_pylist(), dtype=object) for name in COLUMNS}
    batch["class_id"] = batch["class_id"].astype(np.int64)
    return pair_tensors(decode_pairs(batch), "cpu")


def build_model(preset: str, seed: int) -> LatentActionModel:
    options = dict(patch_norm=False, decoder_pixels=True, seed=seed)
    if preset == "lapa":
        options.update(disentangle=False, quantizer="nsvq", code_replacement="lapa", token_positions=False)
    torch.manual_seed(seed)
    return LatentActionModel(lam_config("debug", **options))


def grad_norms(model: LatentActionModel, term: torch.Tensor) -> dict[str, float]:
    """The gradient norm of one loss term on each part of the model."""
    parts = {
        "encoder": [model.encoder],
        "heads": [m for m in (model.action_head, model.visual_head) if m is not None],
        "quantizer": [model.quantizer],
        "decoder": [model.decoder],
    }
    model.zero_grad()
    term.backward(retain_graph=True)
    norms = {}
    for name, modules in parts.items():
        squares = [p.grad.pow(2).sum() for m in modules for p in m.parameters() if p.grad is not None]
        norms[name] = round(float(torch.stack(squares).sum().sqrt()), 5) if squares else 0.0
    model.zero_grad()
    return norms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(WEIGHTS), default="conla")
    parser.add_argument(
        "--weight", type=float, default=None, help="both contrastive weights (default: the preset's)"
    )
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--temperature", type=float, default=0.07)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--classes-per-batch", type=int, default=4)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--every", type=int, default=250)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train", default="outputs/study/prepare-train-hidden")
    parser.add_argument("--heldout", default="outputs/study/prepare-heldout-hidden")
    args = parser.parse_args()
    torch.set_num_threads(1)

    train, heldout = load_pairs(args.train), load_pairs(args.heldout)
    model = build_model(args.preset, args.seed)
    action, visual = WEIGHTS[args.preset]
    if args.weight is not None:
        action, visual = action and args.weight, visual and args.weight
    weights = LossWeights(
        action=action, visual=visual, temperature=args.temperature, warmup_steps=args.warmup
    )
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, betas=(0.9, 0.99), weight_decay=0.0)
    rng = np.random.default_rng(args.seed)
    labels = train[2].numpy()
    lapa = args.preset == "lapa"
    batches: list[np.ndarray] = []

    def heldout_shares() -> tuple[float, float]:
        o_t, o_tk = heldout[0][:256], heldout[1][:256]
        model.eval()
        with torch.no_grad():
            out = model(o_t, o_tk)
            other = latent_diagnostics(model, o_t, o_tk, out)["loss/mse_other_latent"]
            copy = float(reconstruction_loss(o_t, o_tk))
            own = float(reconstruction_loss(out.pred, o_tk))
        model.train()
        return round(own / copy, 3), round(other / copy, 3)

    for step in range(args.steps + 1):
        if not batches:
            batches = class_aware_draw(labels, args.batch, args.classes_per_batch, rng)[::-1]
        rows = torch.from_numpy(batches.pop())
        o_t, o_tk, y = train[0][rows], train[1][rows], train[2][rows]
        contrastive = step >= args.warmup
        out = model(o_t, o_tk, reverse=args.preset == "conla" and contrastive and visual > 0)
        if step == 0 and not lapa:  # stage 1's data-dependent codebook start
            model.quantizer.usage_ema.zero_()
            model.replace_dead_codes(out.quant.z_e.detach())
            out = model(o_t, o_tk)
        losses = stage1_losses(out, y, step, weights)
        record = None
        if step % args.every == 0:
            record = {"step": step, "mse": grad_norms(model, reconstruction_loss(out.pred, out.target))}
            if float(losses["action"]) > 0:
                record["action"] = grad_norms(
                    model, action * supervised_contrastive_loss(out.z_a, y, args.temperature)
                )
            if float(losses["visual"]) > 0:
                record["visual"] = grad_norms(
                    model, visual * info_nce_loss(out.z_v, out.z_v_pos, args.temperature)
                )
        optimizer.zero_grad()
        losses["total"].backward()
        total_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5)
        optimizer.step()
        if lapa:
            if lapa_replacement_due(step):
                model.quantizer.replace_unused_codes(args.batch)
        elif step % DEAD_CODE_EVERY == 0:  # loss.dead_codes=always
            model.replace_dead_codes(out.quant.z_e.detach())
        near = args.warmup - 10 <= step <= args.warmup + 200
        if near and step % 10 == 0 or record is not None:
            zn = torch.nn.functional.normalize(out.z_a.detach().flatten(1), dim=1)
            cos = zn @ zn.t()
            other = ~torch.eye(len(zn), dtype=torch.bool)
            same = (y[:, None] == y[None, :]) & other
            print(
                f"step {step}: Z_a cosine {float(cos[other].mean()):.3f} (same class {float(cos[same].mean()):.3f}, "
                f"other classes {float(cos[other & ~same].mean()):.3f}), action loss {float(losses['action']):.3f}, "
                f"visual loss {float(losses['visual']):.3f}, grad norm {float(total_norm):.3g}",
                flush=True,
            )
        if record is not None:
            record["heldout_mse_share"], record["heldout_mse_share_other_latent"] = heldout_shares()
            record["perplexity"] = round(float(out.quant.perplexity), 2)
            print(json.dumps(record), flush=True)


if __name__ == "__main__":
    main()
