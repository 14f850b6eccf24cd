"""A behaviour-cloning reference policy: a small convolutional network from one camera frame to the
7-D Bridge action (six end-effector deltas, regressed, and the gripper, classified), trained on the
robot demonstrations alone: no language, no pretraining, no action bins (``conla/train/bc.py``).

It answers the question a success rate of the language policy cannot answer alone: can anything
learn the task from these demonstrations at this image size? It has the same ``predict_action`` as
:class:`conla.models.policy.ConLAPolicy`, so ``conla simulate`` runs either (:func:`load_policy`).
An export is a folder with ``bc.json`` (sizes and the action normalisation) and ``bc.pt`` (weights).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

BC_CONFIG = "bc.json"
BC_WEIGHTS = "bc.pt"


@dataclasses.dataclass
class BCNetConfig:
    image_size: int = 64
    width: int = 32  # channels of the first convolution; doubled by each of the next two
    hidden: int = 256
    action_dim: int = 7  # the last dimension is the gripper (1 open, 0 closed)


class BCNet(nn.Module):
    """Frame (B, 3, S, S) in [0, 1] -> (B, action_dim): standardised deltas and the gripper's logit.
    Two coordinate channels are added to the input, so the network can tell where things are."""

    def __init__(self, cfg: BCNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        layers: list[nn.Module] = []
        channels = [5, w, 2 * w, 4 * w, 4 * w]
        for c_in, c_out in zip(channels[:-1], channels[1:], strict=True):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GroupNorm(8, c_out), nn.GELU()]
        self.conv = nn.Sequential(*layers)
        side = cfg.image_size // 16
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(4 * w * side * side, cfg.hidden),
            nn.GELU(),
            nn.Linear(cfg.hidden, cfg.action_dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        ys = torch.linspace(-1, 1, h, device=x.device).view(1, 1, h, 1).expand(b, 1, h, w)
        xs = torch.linspace(-1, 1, w, device=x.device).view(1, 1, 1, w).expand(b, 1, h, w)
        return self.head(self.conv(torch.cat([x * 2 - 1, xs, ys], dim=1)))


def frames_to_tensor(frames: np.ndarray, size: int) -> torch.Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, size, size) float in [0, 1], resized (area) when needed."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="area")
    return x


class BCPolicy:
    """A trained :class:`BCNet` with its action normalisation, acting like ConLAPolicy does."""

    def __init__(self, net: BCNet, mean: np.ndarray, std: np.ndarray, device: str = "cpu") -> None:
        self.net = net.to(device).eval()
        self.mean, self.std, self.device = np.asarray(mean), np.asarray(std), device

    @classmethod
    def from_pretrained(cls, export: str | Path, device: str = "cpu") -> BCPolicy:
        export = Path(export)
        meta = json.loads((export / BC_CONFIG).read_text())
        net = BCNet(BCNetConfig(**meta["net"]))
        net.load_state_dict(torch.load(export / BC_WEIGHTS, map_location="cpu", weights_only=True))
        return cls(net, np.asarray(meta["mean"]), np.asarray(meta["std"]), device)

    def save(self, export: str | Path, extra: dict[str, Any] | None = None) -> Path:
        export = Path(export)
        export.mkdir(parents=True, exist_ok=True)
        torch.save(self.net.state_dict(), export / BC_WEIGHTS)
        meta = {
            "kind": "bc",
            "net": dataclasses.asdict(self.net.cfg),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            **(extra or {}),
        }
        (export / BC_CONFIG).write_text(json.dumps(meta, indent=1))
        return export

    @torch.no_grad()
    def predict_actions(self, frames: np.ndarray, instructions: list[str] | None = None) -> np.ndarray:
        """(N, H, W, 3) uint8 RGB -> (N, 7) actions; the instruction is ignored (one task)."""
        x = frames_to_tensor(np.asarray(frames), self.net.cfg.image_size).to(self.device)
        out = self.net(x).cpu().numpy().astype(np.float64)
        actions = out[:, :-1] * self.std + self.mean
        gripper = (out[:, -1:] > 0).astype(np.float64)
        return np.concatenate([actions, gripper], axis=1)

    def predict_action(self, image, instruction: str = "") -> np.ndarray:
        return self.predict_actions(np.asarray(image)[None], [instruction])[0]


def is_bc_export(export: str | Path) -> bool:
    return (Path(export) / BC_CONFIG).is_file()


def load_policy(export: str | Path, device: str = "cpu"):
    """The policy in ``export``: a behaviour-cloning reference or a ConLA policy."""
    if is_bc_export(export):
        return BCPolicy.from_pretrained(export, device=device)
    from conla.models.policy import ConLAPolicy

    return ConLAPolicy.from_pretrained(export, device=device)
