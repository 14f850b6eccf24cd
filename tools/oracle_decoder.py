"""Can the study's decoder draw the object's move at all, when it is told the move? The LAM's decoder
(the study config's: the same sizes, queries and pixel head), trained on the generator's record of
each pair's changes instead of a learned latent.

    python tools/oracle_decoder.py                          # every recorded change, 6,000 steps
    python tools/oracle_decoder.py --changes object --steps 6000 --out /tmp/oracle-object.json

The recorded changes between ``O_t`` and ``O_{t+k}`` (:func:`latent_content.changes`: the object's
move and log scale, the hand's move, the camera shake, the background's drift, the log illumination
gain, the first distractor's move; standardised on the training pairs) go through one linear layer
to the 4 context tokens the decoder's cross-attention reads, in place of the quantized latent. The
patch embedding, the decoder and that layer are trained with the LAM's reconstruction loss, the
study's batch, learning rate and steps, on the training pairs; on the held-out pairs it reports the
MSE with each pair's own changes and with another pair's, against copying ``O_t``, and, as
``conla evaluate`` does for a LAM, how often the prediction shows the object (located) and moves it
the recorded way (direction).

If this decoder, told the move exactly, does not draw it, a latent cannot make it: the decoder (its
size, its pixel head, the budget) bounds the transplant. If it does, the encoder and quantizer do.

``--export DIR`` writes a stage-1 export of a LAM whose patch embedding and decoder are the trained
ones (its other parts as initialised), so that ``conla stage1 init.from=DIR
init.parts=[encoder.patch_embed,decoder] init.freeze=[encoder.patch_embed,decoder]`` trains an
encoder and quantizer into a decoder that can already draw the move.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

from latent_content import FACTORS, changes  # noqa: E402

from conla.data.frames import frames_to_tensor, tensor_to_frames  # noqa: E402
from conla.eval.data import iter_frames, read_pairs  # noqa: E402
from conla.eval.motion import agreement, locate, measured_direction, true_motion  # noqa: E402
from conla.models.io import LAM_KIND, save_export  # noqa: E402
from conla.models.lam import LatentActionModel, lam_config  # noqa: E402


def load(data_dir: str, size: int, factors: tuple[str, ...], max_pairs: int = 10**9):
    """Frames (uint8, N x H x W x 3, twice), changes (N x C) and recorded motions of the pairs with a motion."""
    pairs = read_pairs(data_dir, max_pairs, 0)
    first, second = {}, {}
    for pos, a, b in iter_frames(data_dir, pairs, 256):
        for j, p in enumerate(pos.tolist()):
            first[p], second[p] = a[j], b[j]
    keep, rows, motions = [], [], []
    for p in sorted(first):
        t, tk = int(pairs.index_t[p]), int(pairs.index_tk[p])
        c = changes(pairs.motion_path[p], t, tk, size)
        m = true_motion(pairs.motion_path[p], t, tk, size)
        if c is not None and m is not None:
            keep.append(p)
            rows.append(np.concatenate([np.asarray(c[f], dtype=np.float32) for f in factors]))
            motions.append(m)
    a = np.stack([first[p] for p in keep])
    b = np.stack([second[p] for p in keep])
    return a, b, np.stack(rows), motions


class OracleDecoder(torch.nn.Module):
    def __init__(self, n_changes: int, **model: object) -> None:
        super().__init__()
        lam = LatentActionModel(lam_config("debug", **model))
        self.cfg = lam.cfg
        self.encoder, self.decoder = lam.encoder, lam.decoder  # the encoder for its patch embedding only
        self.tokens = torch.nn.Linear(n_changes, self.cfg.num_tokens * self.cfg.width)

    def forward(self, o_t: torch.Tensor, change: torch.Tensor) -> torch.Tensor:
        context = self.tokens(change).view(len(change), self.cfg.num_tokens, self.cfg.width)
        return self.decoder(self.encoder.embed(o_t), context, o_t)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train", default="outputs/study/prepare-train-hidden")
    parser.add_argument("--heldout", default="outputs/study/prepare-heldout-hidden")
    parser.add_argument("--changes", default=",".join(FACTORS), help=f"comma-separated, of {FACTORS}")
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--residual", action="store_true", help="model.residual=true")
    parser.add_argument(
        "--model", nargs="*", default=[], metavar="FIELD=VALUE", help="LAM config fields, e.g. patch_size=8"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="write the result as JSON here")
    parser.add_argument("--export", metavar="DIR", help="write the trained decoder as a stage-1 export here")
    args = parser.parse_args(argv)
    factors = tuple(f.strip() for f in args.changes.split(",") if f.strip())
    unknown = sorted(set(factors) - set(FACTORS))
    if unknown:
        parser.error(f"--changes: unknown {', '.join(unknown)}; choose from {', '.join(FACTORS)}")
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    study = {"patch_norm": False, "decoder_pixels": True, "residual": args.residual}
    for item in args.model:
        key, _, value = item.partition("=")
        study[key] = yaml.safe_load(value)
    size = lam_config("debug", **study).image_size
    a_tr, b_tr, c_tr, _ = load(args.train, size, factors)
    a_te, b_te, c_te, motions = load(args.heldout, size, factors)
    mean, std = c_tr.mean(0), c_tr.std(0) + 1e-6
    c_tr, c_te = (c_tr - mean) / std, (c_te - mean) / std
    model = OracleDecoder(c_tr.shape[1], **study)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr)
    rng = np.random.default_rng(args.seed)
    start = time.perf_counter()
    for step in range(1, args.steps + 1):
        idx = rng.integers(0, len(a_tr), args.batch)
        o_t, o_tk = frames_to_tensor(a_tr[idx], "cpu"), frames_to_tensor(b_tr[idx], "cpu")
        loss = F.mse_loss(model(o_t, torch.from_numpy(c_tr[idx])), o_tk)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 1000 == 0 or step == args.steps:
            print(f"step {step}/{args.steps}: mse {loss.item():.4f} ({time.perf_counter() - start:.0f} s)")

    model.eval()
    own, other, seen = [], [], []
    offsets: list[torch.Tensor] = []  # with warp: the offsets of each batch, told its own changes
    flow_out: dict[str, torch.Tensor] = {}  # the flow head's last output
    if model.decoder.flow is not None:
        model.decoder.flow.register_forward_hook(lambda _m, _i, out: flow_out.update(last=out))
    shuffled = np.roll(c_te, len(c_te) // 2, axis=0)  # another clip's changes
    with torch.no_grad():
        for s in range(0, len(a_te), 64):
            o_t, o_tk = frames_to_tensor(a_te[s : s + 64], "cpu"), frames_to_tensor(b_te[s : s + 64], "cpu")
            pred = model(o_t, torch.from_numpy(c_te[s : s + 64]))
            if flow_out:
                offsets.append(model.decoder.to_image(flow_out["last"], 2))
            own.append(((pred - o_tk) ** 2).mean(dim=(1, 2, 3)).numpy())
            wrong = model(o_t, torch.from_numpy(shuffled[s : s + 64]))
            other.append(((wrong - o_tk) ** 2).mean(dim=(1, 2, 3)).numpy())
            for j, frame in enumerate(tensor_to_frames(pred)):
                seen.append(measured_direction(a_te[s + j], frame, motions[s + j]))
    copy = float((((a_te.astype(np.float32) - b_te.astype(np.float32)) / 255.0) ** 2).mean())
    direction = agreement(seen, [m.direction for m in motions])
    result = {
        "changes": list(factors),
        "steps": args.steps,
        "residual": args.residual,
        "model": dict(study),
        "train_pairs": len(a_tr),
        "heldout_pairs": len(a_te),
        "mse": float(np.concatenate(own).mean()),
        "mse_other_changes": float(np.concatenate(other).mean()),
        "copy_mse": copy,
        "located": float(np.mean([s != "lost" for s in seen])),
        "direction": direction["accuracy"],
        "direction_chance_marginal": direction["chance_marginal"],
        "seconds": round(time.perf_counter() - start, 1),
    }
    print(
        f"held out ({len(a_te)} pairs): MSE {result['mse']:.4f} with the pair's changes, "
        f"{result['mse_other_changes']:.4f} with another pair's, copy O_t {copy:.4f}; "
        f"object located {result['located']:.2f}, moved the recorded way {result['direction']:.2f} "
        f"(chance with its marginals {result['direction_chance_marginal']:.2f})"
    )
    if offsets:
        result.update(offset_at_object(torch.cat(offsets).numpy(), b_te, motions))
        print(
            f"offsets: median {result['offset_median']:.2f} px over the frame, "
            f"{result['offset_at_object']:.2f} px where the object is in O_t+k (its move: median "
            f"{result['move_median']:.2f} px); cosine with the way back to it {result['offset_cosine']:.2f}"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    if args.export:
        export(model, args.export, result)
        print(f"export: {args.export} (encoder.patch_embed and decoder trained, the rest as initialised)")
    return result


def offset_at_object(offsets: np.ndarray, second: np.ndarray, motions: list) -> dict:
    """With warp: how far the decoder reads ``O_t`` from, over the frame and where the object is in
    ``O_{t+k}`` (located by colour), and whether it reads from where the object came (the cosine of the
    offset there with minus the recorded move, over pairs that move at least 2 px)."""
    norms = np.hypot(offsets[:, 0], offsets[:, 1])
    at, cos, moves = [], [], []
    for j, m in enumerate(motions):
        blob = locate(second[j], m.rgb, m.gain)
        if blob is None:
            continue
        y = min(max(int(round(blob.y)), 0), offsets.shape[2] - 1)
        x = min(max(int(round(blob.x)), 0), offsets.shape[3] - 1)
        off = offsets[j, :, y, x]
        at.append(float(np.hypot(*off)))
        move = np.hypot(m.dx, m.dy)
        moves.append(move)
        if move >= 2.0:
            cos.append(float(-(off[0] * m.dx + off[1] * m.dy) / (np.hypot(*off) * move + 1e-9)))
    return {
        "offset_median": float(np.median(norms)),
        "offset_at_object": float(np.median(at)) if at else float("nan"),
        "move_median": float(np.median(moves)) if moves else float("nan"),
        "offset_cosine": float(np.mean(cos)) if cos else float("nan"),
    }


def export(model: OracleDecoder, directory: str, result: dict) -> None:
    """A stage-1 export of a LAM with ``model``'s patch embedding and decoder."""
    lam = LatentActionModel(model.cfg)
    lam.encoder.patch_embed.load_state_dict(model.encoder.patch_embed.state_dict())
    lam.decoder.load_state_dict(model.decoder.state_dict())
    meta = {
        "source": "tools/oracle_decoder.py",
        "trained": ["encoder.patch_embed", "decoder"],
        "oracle": result,
    }
    save_export(directory, LAM_KIND, lam.cfg, lam.state_dict(), meta)


if __name__ == "__main__":
    main()
