"""What rank 0 logs during training: metrics and images (the reconstruction grids) to the driver's
MLflow run, and the progress a person reads: a bar with rate and ETA when the driver's output is a
terminal, a line with rate and ETA at the logging steps when it is not."""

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


def format_duration(seconds: float) -> str:
    """``45s``, ``7m50s``, ``2h03m``: a remaining time as a person reads it."""
    seconds = max(0, round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes}m{seconds:02d}s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m"


def format_rate(steps: int, seconds: float, remaining: int) -> str:
    """``12.3 steps/s, ETA 7m50s`` from ``steps`` done in ``seconds``, with ``remaining`` to go."""
    if steps <= 0 or seconds <= 0:
        return "ETA unknown"
    rate = steps / seconds
    shown = f"{rate:.1f} steps/s" if rate >= 1 else f"{1 / rate:.1f} s/step"
    return f"{shown}, ETA {format_duration(remaining / rate)}"


class Progress:
    """Rank 0's progress over optimizer steps ``start`` to ``total``.

    ``bar``: a tqdm bar drawn by the driver (Ray's ``tqdm_ray`` sends its state over the worker's
    stdout, and the driver, whose stdout is the terminal, draws it with rate and ETA); then only the
    last step's line and warnings are printed. Otherwise every line of ``line`` is printed with the
    rate since the loop started and the ETA, every ``print_every`` steps (0: each call) and at the end.
    """

    def __init__(self, label: str, start: int, total: int, bar: bool = False, print_every: int = 0):
        self.start, self.total, self.print_every = start, total, print_every
        self._t0 = time.perf_counter()
        self.bar = None
        if bar:
            from ray.experimental.tqdm_ray import tqdm

            self.bar = tqdm(desc=label, total=total, unit="step")
            if start:
                self.bar.update(start)

    def rate(self, step: int) -> str:
        return format_rate(step - self.start, time.perf_counter() - self._t0, self.total - step)

    def advance(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def line(self, step: int, text: str) -> str | None:
        """What to print for the logging step ``step`` whose line is ``text`` (None: nothing)."""
        first, *rest = text.split("\n")
        last = step >= self.total
        if self.bar is not None and not last:
            return "\n".join(rest) or None  # the warnings; the bar shows the rest
        if not last and self.print_every and step % self.print_every:
            return "\n".join(rest) or None
        return "\n".join([f"{first}; {self.rate(step)}", *rest])

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
