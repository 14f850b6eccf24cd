"""Where a transplanted latent action paints its change, and what bounds the transplant test: the
checks of docs/ablation.md, "What bounds the transplant".

    python tools/transplant_where.py outputs/study/pool/conla-grid-seed0/export
    python tools/transplant_where.py EXPORT --data outputs/study/prepare-heldout-hidden --pairs 60

Takes ``--pairs`` source pairs and as many target pairs (one per clip, every one with a recorded
motion) from the held-out pairs, decodes every source's quantized latent on every target's ``O_t``
(the transplant of ``conla evaluate``, on a larger grid: 60 x 60 = 3,600 decodes instead of 6 x 8)
and reports, for all of them and split by where the two objects are:

- ``located``: the share of decodes in which the object locator finds the target's object at all,
  and ``match``: the share whose measured direction is the source's; the same two for each source
  decoded on its own ``O_t`` (its reconstruction), which a transplant cannot beat;
- the mean absolute change of the decode against the target's ``O_t`` (0-255) within 8 px of where
  the source's object was, of where the target's object is, and elsewhere.

The token grid of LAPA's model gives each of the 4 latent tokens a region of the frame. If a latent
carried its change to the source object's place, ``same quadrant`` would locate and match more often
than ``other quadrant``, and the change would be largest at the source's place.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from conla.data.frames import frames_to_tensor, tensor_to_frames
from conla.eval.data import iter_frames, read_pairs
from conla.eval.encode import pair_motions
from conla.eval.motion import Blob, locate, measured_direction
from conla.models.io import load_lam

RADIUS = 8  # px around an object's centre at 64 px: about its size in the study's scenes


def one_pair_per_clip(pairs, motions, n: int, seed: int) -> list[int]:
    rng = np.random.default_rng(seed)
    seen, chosen = set(), []
    for i in rng.permutation([i for i, m in enumerate(motions) if m is not None]).tolist():
        if pairs.clip_id[i] not in seen:
            seen.add(pairs.clip_id[i])
            chosen.append(i)
    return chosen[:n]


def near(blob: Blob, size: int) -> np.ndarray:
    yy, xx = np.mgrid[:size, :size]
    return (xx - blob.x) ** 2 + (yy - blob.y) ** 2 <= RADIUS**2


def quadrant(blob: Blob, size: int) -> tuple[int, int]:
    return int(blob.x >= size / 2), int(blob.y >= size / 2)


def summarise(rows: list[dict], name: str) -> dict:
    seen = np.array([r["seen"] for r in rows])
    wanted = np.array([r["wanted"] for r in rows])

    def mean_of(key):
        values = [r[key] for r in rows if r[key] is not None]
        return float(np.mean(values)) if values else None

    return {
        "group": name,
        "n": len(rows),
        "located": float(np.mean(seen != "lost")),
        "match": float(np.mean(seen == wanted)),
        "change_at_source": mean_of("change_at_source"),
        "change_at_target": mean_of("change_at_target"),
        "change_elsewhere": mean_of("change_elsewhere"),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("export", help="a stage-1 export folder")
    parser.add_argument("--data", default="outputs/study/prepare-heldout-hidden", help="prepared pairs")
    parser.add_argument("--pairs", type=int, default=60, help="sources, and as many targets")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="write the summary (and every decode's row) as JSON here")
    args = parser.parse_args(argv)

    model = load_lam(args.export).eval()
    size = model.cfg.image_size
    pairs = read_pairs(args.data, 10**9, args.seed)
    motions = pair_motions(pairs, size)
    chosen = one_pair_per_clip(pairs, motions, 2 * args.pairs, args.seed)
    if len(chosen) < 4:
        raise SystemExit(f"{args.data}: {len(chosen)} clips with a recorded motion; need at least 4")
    sources, targets = chosen[: len(chosen) // 2], chosen[len(chosen) // 2 :]
    wanted = set(chosen)
    frames = {}
    for pos, a, b in iter_frames(args.data, pairs, 64):
        frames.update({p: (a[j], b[j]) for j, p in enumerate(pos.tolist()) if p in wanted})

    with torch.no_grad():
        src_t = frames_to_tensor(np.stack([frames[s][0] for s in sources]), "cpu")
        src_tk = frames_to_tensor(np.stack([frames[s][1] for s in sources]), "cpu")
        latents = model.quantize(model.encode(src_t, src_tk).z_a).quantized
        tgt_t = np.stack([frames[t][0] for t in targets])
        tgt = frames_to_tensor(tgt_t, "cpu")
        decodes = [
            tensor_to_frames(model.decode(tgt, q[None].expand(len(targets), *q.shape))) for q in latents
        ]
        own = tensor_to_frames(model.decode(src_t, latents, src_tk))  # in O_t+k's light (model.light)

    def blob(i):
        return locate(frames[i][0], motions[i].rgb, motions[i].gain)

    areas = [b.area for b in (blob(i) for i in chosen) if b is not None]
    own_seen = [measured_direction(frames[s][0], own[k], motions[s]) for k, s in enumerate(sources)]
    rows = []
    for k, s in enumerate(sources):
        b_src = blob(s)
        for j, t in enumerate(targets):
            b_tgt = blob(t)
            if b_src is None or b_tgt is None:
                continue
            change = np.abs(decodes[k][j].astype(np.float64) - tgt_t[j].astype(np.float64)).mean(-1)
            at_src, at_tgt = near(b_src, size), near(b_tgt, size)
            only_src, only_tgt = at_src & ~at_tgt, at_tgt & ~at_src
            rows.append(
                {
                    "source": s,
                    "target": t,
                    "same_quadrant": quadrant(b_src, size) == quadrant(b_tgt, size),
                    "distance": float(np.hypot(b_src.x - b_tgt.x, b_src.y - b_tgt.y)),
                    "change_at_source": float(change[only_src].mean()) if only_src.any() else None,
                    "change_at_target": float(change[only_tgt].mean()) if only_tgt.any() else None,
                    "change_elsewhere": float(change[~(at_src | at_tgt)].mean()),
                    "seen": measured_direction(tgt_t[j], decodes[k][j], motions[t]),
                    "wanted": motions[s].direction,
                }
            )
    groups = [
        summarise(rows, "all"),
        summarise([r for r in rows if r["same_quadrant"]], "same quadrant"),
        summarise([r for r in rows if not r["same_quadrant"]], "other quadrant"),
        summarise([r for r in rows if r["distance"] < RADIUS], f"objects < {RADIUS} px apart"),
        summarise([r for r in rows if r["distance"] > 4 * RADIUS], f"objects > {4 * RADIUS} px apart"),
    ]
    result = {
        "export": args.export,
        "data": args.data,
        "own_reconstruction": {
            "n": len(sources),
            "located": float(np.mean([d != "lost" for d in own_seen])),
            "match": float(
                np.mean([d == motions[s].direction for d, s in zip(own_seen, sources, strict=True)])
            ),
        },
        "transplant": groups,
        "object_pixels_median": float(np.median(areas)),
    }
    own_r = result["own_reconstruction"]
    print(f"{args.export}: {len(sources)} sources x {len(targets)} targets on {args.data}")
    print(f"  the object covers a median {np.median(areas):.0f} of the frame's {size * size} pixels")
    print(f"  own reconstruction: located {own_r['located']:.2f}, direction match {own_r['match']:.2f}")
    for g in groups:
        if not g["n"]:
            continue
        print(
            f"  {g['group']:<24} n={g['n']:<5d} located {g['located']:.2f}, match {g['match']:.3f}; mean change "
            f"at the source's object {g['change_at_source']:.1f}, at the target's {g['change_at_target']:.1f}, "
            f"elsewhere {g['change_elsewhere']:.1f}"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump({**result, "rows": rows}, f, indent=1)
    return result


if __name__ == "__main__":
    main()
