"""One pass of the stage-1 model over the evaluated pairs: embeddings, codes, reconstructions.

Plain batched torch under ``no_grad`` in the calling process: the evaluated set is capped by
``data.max_pairs``, so this needs no Ray. Only what the metrics need is kept: ``Z_a``, ``Z_v`` and the
quantized latent flattened over the tokens, the code ids of the pair and of the reversed pair
(O_{t+k}, O_t), per-pair errors of the reconstruction, of the reconstruction from another pair's
latent (how much the decoder relies on the latent) and of two baselines that need no model, the
measured motion of the reconstruction and of the true next frame (where the true motion is known),
and the frames of the few pairs the pictures and the transplant test use.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from conla.data.frames import frames_to_tensor, tensor_to_frames
from conla.eval.data import PairTable, iter_frames
from conla.eval.motion import TrueMotion, measured_direction, true_motion


@dataclass
class Encoded:
    z_a: np.ndarray  # (N, T * width) float32: the action embedding (Z itself without disentangle)
    z_v: np.ndarray | None  # (N, T * width) float32, None without disentangle
    z_q: np.ndarray  # (N, T * width) float32: the quantized latent the decoder gets
    codes: np.ndarray  # (N, T) int64
    reverse_codes: np.ndarray  # (N, T) int64: the codes of the reversed pair (O_{t+k}, O_t)
    mse: np.ndarray  # (N,) reconstruction MSE of O_{t+k}
    # (N,) the same from O_t and the latent of the pair half a batch away (another clip): as high as
    # ``mse`` when the decoder reads the latent, about the same when it predicts from O_t alone
    shuffled_mse: np.ndarray
    copy_mse: np.ndarray  # (N,) MSE of predicting O_{t+k} = O_t (the no-motion baseline)
    # (N,) the same with O_t scaled to O_{t+k}'s light (light_ratio): the no-motion baseline given
    # what a ``light`` model's decoder is given besides the codes
    copy_light_mse: np.ndarray
    mean_colour_mse: np.ndarray  # (N,) MSE of predicting every pixel as O_{t+k}'s mean colour
    motions: list[TrueMotion | None]  # recorded motion, where known
    located_true: dict[int, str] = field(default_factory=dict)  # position -> direction seen in (O_t, O_{t+k})
    located_recon: dict[int, str] = field(
        default_factory=dict
    )  # position -> direction seen in (O_t, prediction)
    frames: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # kept uint8 frames
    recon: dict[int, np.ndarray] = field(default_factory=dict)  # kept predictions, uint8 (H, W, 3)


def pair_motions(pairs: PairTable, size: int) -> list[TrueMotion | None]:
    """The recorded motion of every pair (None where the pair has no motion.json)."""
    return [
        true_motion(pairs.motion_path[i], int(pairs.index_t[i]), int(pairs.index_tk[i]), size)
        for i in range(len(pairs))
    ]


def mse(prediction, target):
    """Per-image mean squared error of (B, 3, H, W) tensors: (B,)."""
    return (prediction - target).pow(2).flatten(1).mean(1)


def mean_colour(images):
    """Each (3, H, W) image replaced by its own per-channel mean colour: the best constant prediction
    of that image, a baseline that knows the target's colours but nothing of its layout."""
    return images.mean((2, 3), keepdim=True).expand_as(images)


def encode_pairs(
    model,
    data_dir: str,
    pairs: PairTable,
    motions: list[TrueMotion | None],
    batch_size: int,
    device,
    keep: set[int],
) -> Encoded:
    """Run ``model`` (eval mode) over ``pairs``; keep frames and predictions of the positions in ``keep``."""
    import torch

    from conla.models.lam import light_ratio

    keys = (
        "pos",
        "z_a",
        "z_v",
        "z_q",
        "codes",
        "reverse_codes",
        "mse",
        "shuffled_mse",
        "copy_mse",
        "copy_light_mse",
        "mean_colour_mse",
    )
    parts: dict[str, list] = {k: [] for k in keys}
    located_true, located_recon, frames, recon = {}, {}, {}, {}
    with torch.no_grad():
        for pos, a, b in iter_frames(data_dir, pairs, batch_size):
            o_t, o_tk = frames_to_tensor(a, device), frames_to_tensor(b, device)
            enc = model.encode(o_t, o_tk)
            quant = model.quantize(enc.z_a)
            pred = model.decode(o_t, quant.quantized, o_tk)
            parts["pos"].append(pos)
            parts["z_a"].append(enc.z_a.flatten(1).float().cpu().numpy())
            if enc.z_v is not None:
                parts["z_v"].append(enc.z_v.flatten(1).float().cpu().numpy())
            parts["z_q"].append(quant.quantized.flatten(1).float().cpu().numpy())
            parts["codes"].append(quant.indices.cpu().numpy())
            reverse = model.quantize(model.encode(o_tk, o_t).z_a)
            parts["reverse_codes"].append(reverse.indices.cpu().numpy())
            parts["mse"].append(mse(pred, o_tk).cpu().numpy())
            # Pairs of one clip are neighbours in the table: half a batch away is another clip's pair.
            other = torch.roll(quant.quantized, len(o_t) // 2, dims=0)
            parts["shuffled_mse"].append(mse(model.decode(o_t, other, o_tk), o_tk).cpu().numpy())
            parts["copy_mse"].append(mse(o_t, o_tk).cpu().numpy())
            parts["copy_light_mse"].append(mse(o_t * light_ratio(o_t, o_tk), o_tk).cpu().numpy())
            parts["mean_colour_mse"].append(mse(mean_colour(o_tk), o_tk).cpu().numpy())
            pred8 = tensor_to_frames(pred)
            for j, p in enumerate(pos.tolist()):
                if motions[p] is not None:
                    located_true[p] = measured_direction(a[j], b[j], motions[p])
                    located_recon[p] = measured_direction(a[j], pred8[j], motions[p])
                if p in keep:
                    frames[p] = (a[j], b[j])
                    recon[p] = pred8[j]
    order = np.argsort(np.concatenate(parts["pos"]))  # batches come in pair order; this makes it explicit

    def cat(key: str) -> np.ndarray | None:
        return np.concatenate(parts[key])[order] if parts[key] else None

    return Encoded(
        z_a=cat("z_a"),
        z_v=cat("z_v"),
        z_q=cat("z_q"),
        codes=cat("codes").astype(np.int64),
        reverse_codes=cat("reverse_codes").astype(np.int64),
        mse=cat("mse"),
        shuffled_mse=cat("shuffled_mse"),
        copy_mse=cat("copy_mse"),
        copy_light_mse=cat("copy_light_mse"),
        mean_colour_mse=cat("mean_colour_mse"),
        motions=motions,
        located_true=located_true,
        located_recon=located_recon,
        frames=frames,
        recon=recon,
    )
