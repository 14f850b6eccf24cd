"""Robot actions as tokens (stage 3): each continuous dimension in 256 bins, the gripper binary.

Bins are fitted on the finetuning actions: quantile edges (LAPA's choice, so every bin holds about
as many training actions) or uniform edges between the per-dimension minimum and maximum. A value
maps to the bin whose edges hold it (values outside the fitted range go to the end bins) and back
to that bin's centre, so inside the range the round trip is off by at most half a bin. The gripper
(the last dimension of Bridge's 7-D action) is 1 above ``gripper_threshold``, else 0.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

import numpy as np

ACTION_DIMS = 7  # Bridge / WidowX: xyz delta, rpy delta, gripper
BINS_FILE = "action_bins.json"


@dataclasses.dataclass
class ActionBins:
    edges: np.ndarray  # float64 (D - 1, bins + 1), non-decreasing per row: the continuous dimensions
    method: str = "quantile"
    gripper_threshold: float = 0.5

    @property
    def bins(self) -> int:
        return self.edges.shape[1] - 1

    @property
    def dims(self) -> int:
        return self.edges.shape[0] + 1

    @classmethod
    def fit(
        cls,
        actions: np.ndarray,
        bins: int = 256,
        method: Literal["quantile", "uniform"] = "quantile",
        gripper_threshold: float = 0.5,
    ) -> ActionBins:
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] < 2:
            raise ValueError(
                f"actions must be (N, D) with D >= 2 (the last is the gripper), got {actions.shape}"
            )
        if len(actions) == 0 or not np.isfinite(actions).all():
            raise ValueError("actions must be non-empty and finite to fit bins")
        continuous = actions[:, :-1]
        if method == "quantile":
            edges = np.quantile(continuous, np.linspace(0.0, 1.0, bins + 1), axis=0).T
        elif method == "uniform":
            lo, hi = continuous.min(axis=0), continuous.max(axis=0)
            edges = np.linspace(lo, hi, bins + 1).T
        else:
            raise ValueError(f"method must be 'quantile' or 'uniform', got {method!r}")
        return cls(np.ascontiguousarray(edges), method, gripper_threshold)

    def encode(self, actions: np.ndarray) -> np.ndarray:
        """(N, D) float -> (N, D) int64 tokens: bins 0..bins-1, the gripper 0 or 1."""
        actions = np.atleast_2d(np.asarray(actions, dtype=np.float64))
        if actions.shape[1] != self.dims:
            raise ValueError(
                f"actions have {actions.shape[1]} dimensions, the bins were fitted on {self.dims}"
            )
        tokens = np.empty(actions.shape, dtype=np.int64)
        for d in range(self.dims - 1):
            # The number of inner edges below the value: a value equal to an edge goes to the bin
            # below it, so the minimum lands in bin 0 and the maximum in the last bin.
            tokens[:, d] = np.searchsorted(self.edges[d, 1:-1], actions[:, d], side="left")
        tokens[:, -1] = (actions[:, -1] > self.gripper_threshold).astype(np.int64)
        return tokens

    def decode(self, tokens: np.ndarray) -> np.ndarray:
        """(N, D) tokens -> (N, D) float: bin centres, the gripper 0.0 or 1.0."""
        tokens = np.atleast_2d(np.asarray(tokens, dtype=np.int64))
        centres = (self.edges[:, 1:] + self.edges[:, :-1]) / 2
        out = np.empty(tokens.shape, dtype=np.float64)
        for d in range(self.dims - 1):
            out[:, d] = centres[d, np.clip(tokens[:, d], 0, self.bins - 1)]
        out[:, -1] = (tokens[:, -1] > 0).astype(np.float64)
        return out

    def bin_width(self, actions: np.ndarray) -> np.ndarray:
        """The width of the bin each continuous value falls in: (N, D - 1)."""
        tokens = self.encode(actions)[:, :-1]
        widths = np.diff(self.edges, axis=1)
        return np.stack([widths[d, tokens[:, d]] for d in range(self.dims - 1)], axis=1)

    @property
    def low(self) -> np.ndarray:
        return np.concatenate([self.edges[:, 0], [0.0]])

    @property
    def high(self) -> np.ndarray:
        return np.concatenate([self.edges[:, -1], [1.0]])

    def save(self, folder: str | Path) -> Path:
        path = Path(folder) / BINS_FILE
        path.write_text(
            json.dumps(
                {
                    "method": self.method,
                    "bins": self.bins,
                    "gripper_threshold": self.gripper_threshold,
                    "edges": self.edges.tolist(),
                }
            )
        )
        return path

    @classmethod
    def load(cls, folder: str | Path) -> ActionBins:
        path = Path(folder)
        path = path / BINS_FILE if path.is_dir() else path
        data = json.loads(path.read_text())
        return cls(np.asarray(data["edges"], dtype=np.float64), data["method"], data["gripper_threshold"])
