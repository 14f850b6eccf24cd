"""What rank 0 logs during training: metrics and images (the reconstruction grids) to the driver's MLflow run."""

from __future__ import annotations

import time
from typing import Any

import numpy as np


class RankZeroLogger:
    """MLflow logging from one process (SQLite takes one writer); a no-op without a run id.

    A run resumed after a restart recomputes the steps between its last checkpoint and the failure,
    which were already logged: the logger reads how far each metric got and skips those steps, so
    the run's history has no duplicate steps (and, as the resumed run logs everything after that, no
    gap)."""

    def __init__(self, uri: str | None, run_id: str | None):
        self.client = None
        self.logged: dict[str, int] = {}  # metric -> last step already in the run
        if uri and run_id:
            from mlflow.tracking import MlflowClient

            self.client = MlflowClient(uri)
            for key in self.client.get_run(run_id).data.metrics:
                history = self.client.get_metric_history(run_id, key)
                if history:
                    self.logged[key] = max(m.step for m in history)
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
        batch = [Metric(k, float(v), stamp, step) for k, v in values.items() if step > self.logged.get(k, -1)]
        if batch:
            self.client.log_batch(self.run_id, metrics=batch)
        for k in values:
            self.logged[k] = max(step, self.logged.get(k, -1))

    def image(self, grid: np.ndarray, key: str, step: int) -> None:
        if self.client is not None and step > self.logged.get(f"image/{key}", -1):
            self.client.log_image(self.run_id, grid, key=key, step=step)
            self.logged[f"image/{key}"] = step


def host_floats(values: dict[str, Any]) -> dict[str, float]:
    """Scalar tensors (or numbers) summed over steps on the device, as floats, in one device-to-host
    copy: a ``float(loss)`` after every optimizer step would make the host wait for the GPU each step."""
    import torch

    stacked = torch.stack([torch.as_tensor(v, dtype=torch.float32).reshape(()) for v in values.values()])
    return dict(zip(values, stacked.cpu().tolist(), strict=True))
