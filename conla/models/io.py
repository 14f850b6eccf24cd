"""Consolidated model exports: one ``model.pt`` (config + fp32 weights) that loads with plain PyTorch,
without DeepSpeed or Ray, for inference and for the next stage."""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path
from typing import Any

import torch

LAM_KIND = "conla-lam"


class ExportError(ValueError):
    """The path is not an export of the expected kind; the message says what it is instead."""


def save_export(
    directory: str | Path,
    kind: str,
    config: Any,
    state_dict: dict[str, torch.Tensor],
    meta: dict[str, Any] | None = None,
) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if not dataclasses.is_dataclass(config):
        cfg = dict(config)
    else:  # a config's own to_dict() says what belongs to the model (LAMConfig leaves out its preset)
        cfg = config.to_dict() if hasattr(config, "to_dict") else dataclasses.asdict(config)
    payload = {
        "kind": kind,
        "config": cfg,
        "state_dict": {k: v.detach().float().cpu() for k, v in state_dict.items()},
        "meta": meta or {},
    }
    torch.save(payload, directory / "model.pt")
    (directory / "export.json").write_text(
        json.dumps({"kind": kind, "config": cfg, "meta": meta or {}}, indent=2)
    )
    return directory / "model.pt"


def read_export(path: str | Path, kind: str) -> dict[str, Any]:
    path = Path(path)
    file = path / "model.pt" if path.is_dir() else path
    if not file.is_file():
        if not path.exists():
            raise ExportError(f"{path}: no model.pt export found (the path does not exist)")
        if path.is_dir() and (path / "policy.json").is_file():
            raise ExportError(
                f"{path} is a policy export (stage 2 or 3), not a {kind} export; give the export/ folder of `conla stage1`"
            )
        hint = (
            " (a DeepSpeed checkpoint folder? give the run's export/ folder)"
            if path.is_dir() and (path / "latest").exists()
            else ""
        )
        raise ExportError(f"{path}: no model.pt export found{hint}")
    try:
        payload = torch.load(file, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # a text file, or a pickle holding more than tensors: never run it
        raise ExportError(
            f"{file}: not a model export (not a PyTorch file, or it holds objects other than tensors, "
            "which are never loaded)"
        ) from None
    except Exception as err:  # truncated or corrupt zip archive
        reason = str(err).strip().splitlines()[0][:120] if str(err).strip() else type(err).__name__
        raise ExportError(f"{file}: not a readable model export (truncated or corrupt: {reason})") from None
    found = payload.get("kind") if isinstance(payload, dict) else None
    if found != kind:
        raise ExportError(
            f"{path}: this is {'a ' + found if found else 'not a conla'} export, expected {kind}"
        )
    return payload


def load_lam(path: str | Path):
    """The stage-1 latent action model from an export, in eval mode."""
    from conla.models.lam import LAMConfig, LatentActionModel

    payload = read_export(path, LAM_KIND)
    model = LatentActionModel(LAMConfig(**payload["config"]))
    model.load_state_dict(payload["state_dict"])
    return model.eval()
