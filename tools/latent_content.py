"""What a stage-1 latent holds: which of the scene's changes between ``O_t`` and ``O_{t+k}`` can be read
from its 4 codes and from ``Z_a``, against what each change costs a decoder that ignores it.

    python tools/latent_content.py outputs/study/pool/conla-grid-seed0/export
    python tools/latent_content.py EXPORT --train outputs/study/prepare-train-hidden \
        --heldout outputs/study/prepare-heldout-hidden --max-train 2880

The synthetic sample records every change of a clip in its ``motion.json``: the object's move (x, y,
log scale), the agent's (hand or gripper) move, the camera shake, the background's drift, the
illumination gain and the first distractor's move. For each, in prepared-frame pixels (or log gain),
a ridge probe (:func:`conla.eval.probes.ridge_probe`) is fit on the training pairs and scored on the
held-out ones (other clips, other scenes): R^2 from the one-hot codes (what the decoder is given) and
from ``Z_a`` (before the quantizer). The class is a logistic probe, as in ``conla evaluate``.

A latent that the 12 bits of 4 codes out of 8 spend on the scene-wide changes (shake, gain, drift)
scores high on those rows and low on the object's; the oracle of ``python -m conla.eval.oracle`` says
what each change is worth in reconstruction error.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from conla.data.frames import frames_to_tensor
from conla.eval.data import iter_frames, read_pairs
from conla.eval.motion import read_motion
from conla.eval.probes import logistic_probe, one_hot, ridge_probe
from conla.models.io import load_lam

FACTORS = ("object", "agent", "shake", "drift", "log gain", "distractor")


def changes(motion_path: str | None, t: int, tk: int, size: int) -> dict[str, list[float]] | None:
    """Every recorded change between frames ``t`` and ``tk`` of a clip, at prepared size ``size``."""
    m = read_motion(str(motion_path)) if motion_path else None
    if m is None or "object_xy_image" not in m:
        return None
    sx, sy = size / m["width"], size / m["height"]

    def move(xy) -> list[float]:
        return [(xy[tk][0] - xy[t][0]) * sx, (xy[tk][1] - xy[t][1]) * sy]

    drift = m["background"]["drift_px_per_frame"]
    first = m["distractors"][0]["xy"] if m.get("distractors") else None
    return {  # positions in the scene, without the camera shake (its own row)
        "object": move(m["object_xy"]) + [math.log(m["object_scale"][tk] / m["object_scale"][t])],
        "agent": move(m["hand_xy"]),
        "shake": move(m["shake_xy"]),
        "drift": [drift[0] * (tk - t) * sx, drift[1] * (tk - t) * sy],
        "log gain": [math.log(m["illumination"][tk] / m["illumination"][t])],
        "distractor": move(first) if first else [0.0, 0.0],
    }


def encode(model, data_dir: str, max_pairs: int, seed: int, batch: int = 64):
    pairs = read_pairs(data_dir, max_pairs, seed)
    size = model.cfg.image_size
    z_a, codes = {}, {}
    with torch.no_grad():
        for pos, a, b in iter_frames(data_dir, pairs, batch):
            z = model.encode(frames_to_tensor(a, "cpu"), frames_to_tensor(b, "cpu")).z_a
            q = model.quantize(z)
            for j, p in enumerate(pos.tolist()):
                z_a[p], codes[p] = z[j].flatten().numpy(), q.indices[j].numpy()
    rows = []
    for p in sorted(z_a):
        c = changes(pairs.motion_path[p], int(pairs.index_t[p]), int(pairs.index_tk[p]), size)
        if c is not None:
            rows.append((p, c))
    keep = [p for p, _ in rows]
    return {
        "z_a": np.stack([z_a[p] for p in keep]),
        "codes": np.stack([codes[p] for p in keep]),
        "class": np.array([pairs.class_id[p] for p in keep]),
        "clip": np.array([pairs.clip_id[p] for p in keep]),
        "changes": {f: np.array([c[f] for _, c in rows]) for f in FACTORS},
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("export", help="a stage-1 export folder")
    parser.add_argument(
        "--train", default="outputs/study/prepare-train-hidden", help="pairs the probes fit on"
    )
    parser.add_argument(
        "--heldout", default="outputs/study/prepare-heldout-hidden", help="pairs they are scored on"
    )
    parser.add_argument("--max-train", type=int, default=2880)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="write the result as JSON here")
    args = parser.parse_args(argv)

    model = load_lam(args.export).eval()
    k = model.cfg.codebook_size
    tr = encode(model, args.train, args.max_train, args.seed)
    te = encode(model, args.heldout, 10**9, args.seed)
    n_tr, n_te = len(tr["class"]), len(te["class"])
    train, test = np.arange(n_tr), np.arange(n_tr, n_tr + n_te)
    features = {
        "codes": np.concatenate([one_hot(tr["codes"], k), one_hot(te["codes"], k)]),
        "z_a": np.concatenate([tr["z_a"], te["z_a"]]),
    }
    result = {
        "export": args.export,
        "train": args.train,
        "heldout": args.heldout,
        "n_train": n_tr,
        "n_test": n_te,
    }
    print(f"{args.export}: probes fit on {n_tr} pairs of {args.train}, scored on {n_te} of {args.heldout}")
    print(f"  {'change':<12} {'held-out spread':>16} {'R^2 from codes':>15} {'R^2 from Z_a':>13}")
    for f in FACTORS:
        y = np.concatenate([tr["changes"][f], te["changes"][f]])
        spread = float(np.sqrt(((te["changes"][f] - te["changes"][f].mean(0)) ** 2).sum(1).mean()))
        r = {name: ridge_probe(x, y, train, test)["test_r2"] for name, x in features.items()}
        result[f] = {"spread": spread, **{f"r2_{name}": v for name, v in r.items()}}
        codes, z_a = (("n/a" if r[n] is None else f"{r[n]:.2f}") for n in ("codes", "z_a"))
        print(f"  {f:<12} {spread:>16.3f} {codes:>15} {z_a:>13}")  # n/a: the change is constant
    y = np.concatenate([tr["class"], te["class"]])
    for name, x in features.items():
        p = logistic_probe(x, y, train, test)
        result[f"class_{name}"] = p["test_accuracy"]
        print(
            f"  class from {name}: {p['test_accuracy']:.2f} (majority {p['chance']:.2f}, {p['classes']} classes)"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
