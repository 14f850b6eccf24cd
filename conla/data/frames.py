"""Frames as the tables store them and as the models take them.

A stored frame is the bytes of one RGB image in a table's ``frame_t`` / ``frame_tk`` column, with
``encoding`` (``raw``: the uint8 pixels; ``jpeg``), ``height`` and ``width`` beside it. This module
encodes and decodes those bytes, turns decoded uint8 frames ``(N, H, W, 3)`` into the float tensors
``(N, 3, H, W)`` in [0, 1] every model takes, and turns such tensors back into uint8 frames and image
grids. Torch is imported only by the functions that need it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from conla.data.video import DecodeError


def encode_frame(frame: np.ndarray, fmt: str, quality: int = 95) -> bytes:
    if fmt == "raw":
        return np.ascontiguousarray(frame, dtype=np.uint8).tobytes()
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise DecodeError("JPEG encoding failed")
    return buf.tobytes()


# OpenCV 4.10+ decodes a JPEG straight to RGB, without the BGR image and the conversion pass
# (benchmarks/bench_input.py: about a sixth more pairs a core on stage 1's input path).
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)


def decode_frame(data: bytes, encoding: str, height: int, width: int) -> np.ndarray:
    """Inverse of :func:`encode_frame`: RGB uint8 ``(height, width, 3)``."""
    if encoding == "raw":
        return np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)
    buf = np.frombuffer(data, dtype=np.uint8)
    if _IMREAD_RGB is not None:
        return cv2.imdecode(buf, _IMREAD_RGB)
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def decode_column(batch: dict[str, Any], column: str, rows: Sequence[int] | None = None) -> np.ndarray:
    """One frame column of a numpy batch of table rows (all rows, or ``rows``) as uint8 (N, H, W, 3)."""
    rows = range(len(batch[column])) if rows is None else rows
    frames = [
        decode_frame(batch[column][i], batch["encoding"][i], int(batch["height"][i]), int(batch["width"][i]))
        for i in rows
    ]
    if not frames:
        return np.zeros((0, int(batch["height"][0]), int(batch["width"][0]), 3), np.uint8)
    return np.stack(frames)


def decode_pairs(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Ray Data UDF over pairs-table rows: both frames as uint8 (N, H, W, 3), class ids as int64."""
    return {
        "frame_t": decode_column(batch, "frame_t"),
        "frame_tk": decode_column(batch, "frame_tk"),
        "class_id": batch["class_id"].astype(np.int64),
    }


def frames_to_tensor(frames: np.ndarray, device):
    """uint8 (N, H, W, 3) -> float (N, 3, H, W) in [0, 1] on ``device``."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(frames)).to(device).permute(0, 3, 1, 2).float().div_(255.0)


def pair_tensors(batch: dict[str, np.ndarray], device) -> tuple[Any, Any, Any]:
    """A :func:`decode_pairs` batch as the model's inputs: O_t, O_{t+k} and the int64 labels on ``device``."""
    import torch

    return (
        frames_to_tensor(batch["frame_t"], device),
        frames_to_tensor(batch["frame_tk"], device),
        torch.from_numpy(batch["class_id"]).to(device),
    )


def random_shift(x, shift: int, gen):
    """Each image of a float (B, C, H, W) tensor moved by its own whole-pixel offset in
    [-shift, shift]^2, edge-padded (a random crop of the padded image), the offsets drawn with the
    torch generator ``gen``; ``x`` itself when ``shift`` is 0. The usual augmentation of behaviour
    cloning from pixels."""
    import torch
    import torch.nn.functional as F

    if shift <= 0:
        return x
    b, _, h, w = x.shape
    padded = F.pad(x, (shift,) * 4, mode="replicate")
    dx, dy = (torch.randint(0, 2 * shift + 1, (b,), generator=gen) for _ in range(2))
    return torch.stack([padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(b)])


def tensor_to_frames(x) -> np.ndarray:
    """Inverse of :func:`frames_to_tensor`: float (N, 3, H, W) in [0, 1] (clamped) -> uint8 (N, H, W, 3)."""
    return (x.clamp(0, 1).permute(0, 2, 3, 1).cpu().numpy() * 255).round().astype(np.uint8)


def reconstruction_grid(o_t, o_tk, pred, n: int = 4) -> np.ndarray:
    """Rows of (O_t | O_{t+k} | prediction) as one uint8 RGB image."""
    import torch

    n = min(n, o_t.shape[0])
    with torch.no_grad():
        rows = [torch.cat([o_t[i], o_tk[i], pred[i].clamp(0, 1)], dim=2) for i in range(n)]
        grid = torch.cat(rows, dim=1).float()
    return tensor_to_frames(grid[None])[0]
