"""What rank 0 logs during training: metrics to the driver's MLflow run, reconstruction grids."""

from __future__ import annotations

import time

import numpy as np


class RankZeroLogger:
    """MLflow logging from one process (SQLite takes one writer); a no-op without a run id."""

    def __init__(self, uri: str | None, run_id: str | None):
        self.client = None
        if uri and run_id:
            from mlflow.tracking import MlflowClient

            self.client = MlflowClient(uri)
        self.run_id = run_id
        self._t = time.perf_counter()
        self._samples = 0

    def count(self, samples: int) -> None:
        self._samples += samples

    def throughput(self) -> float:
        now = time.perf_counter()
        rate = self._samples / (now - self._t) if now > self._t else 0.0
        self._t, self._samples = now, 0
        return rate

    def metrics(self, values: dict[str, float], step: int) -> None:
        if self.client is None:
            return
        from mlflow.entities import Metric

        stamp = int(time.time() * 1000)
        batch = [Metric(k, float(v), stamp, step) for k, v in values.items()]
        self.client.log_batch(self.run_id, metrics=batch)

    def image(self, grid: np.ndarray, key: str, step: int) -> None:
        if self.client is not None:
            self.client.log_image(self.run_id, grid, key=key, step=step)


def reconstruction_grid(o_t, o_tk, pred, n: int = 4) -> np.ndarray:
    """Rows of (O_t | O_{t+k} | prediction) as one uint8 RGB image."""
    import torch

    n = min(n, o_t.shape[0])
    with torch.no_grad():
        rows = [torch.cat([o_t[i], o_tk[i], pred[i].clamp(0, 1)], dim=2) for i in range(n)]
        grid = torch.cat(rows, dim=1).float().permute(1, 2, 0).cpu().numpy()
    return (grid * 255).round().astype(np.uint8)


def png_bytes(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", image[..., ::-1])
    return buf.tobytes() if ok else b""
