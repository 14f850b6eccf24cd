"""Consolidated model exports that load with plain PyTorch, without DeepSpeed or Ray, for inference and
for the next stage: ``model.safetensors`` (the fp32 weights, with the kind in its metadata) and
``export.json`` beside it (kind, config, meta).

Exports written before safetensors (one ``model.pt``: torch.save of kind, config, weights and meta)
still load, with ``weights_only``: a pickle that holds more than tensors is refused, never run.
Before ``load_state_dict``, ``load_state`` compares every tensor's shape with the model the config
builds (``read_lam`` does it on the meta device, for the checks a command runs before any work), so
an edited config fails naming the file, the key and both shapes."""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

LAM_KIND = "conla-lam"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "export.json"
LEGACY_FILE = "model.pt"  # the export before safetensors: still read, no longer written


class ExportError(ValueError):
    """The path is not an export of the expected kind, or its weights do not fit its config; the
    message says what it is instead."""


def save_export(
    directory: str | Path,
    kind: str,
    config: Any,
    state_dict: dict[str, torch.Tensor],
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write ``model.safetensors`` and ``export.json`` into ``directory``; the weights file's path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if not dataclasses.is_dataclass(config):
        cfg = dict(config)
    else:  # a config's own to_dict() says what belongs to the model (LAMConfig leaves out its preset)
        cfg = config.to_dict() if hasattr(config, "to_dict") else dataclasses.asdict(config)
    weights = {k: v.detach().float().cpu().contiguous() for k, v in state_dict.items()}
    save_file(weights, directory / WEIGHTS_FILE, metadata={"kind": kind})
    (directory / CONFIG_FILE).write_text(
        json.dumps({"kind": kind, "config": cfg, "meta": meta or {}}, indent=2)
    )
    # A model.pt of an earlier export into this folder would be stale; read_export prefers the new file,
    # but a user looking at the folder should not find two models.
    (directory / LEGACY_FILE).unlink(missing_ok=True)
    return directory / WEIGHTS_FILE


def read_export(path: str | Path, kind: str) -> dict[str, Any]:
    """The ``kind``, ``config``, ``meta`` and ``state_dict`` of an export folder (or of its weights
    file), and ``file``, the weights file read; an ExportError that says what the path is instead."""
    path = Path(path)
    file = _weights_file(path, kind)
    if file.suffix != ".safetensors":
        payload = _torch_load(file)
        _check_kind(path, payload.get("kind") if isinstance(payload, dict) else None, kind)
        return {**payload, "file": file}
    header = _read_config(file)
    _check_kind(path, header.get("kind"), kind)
    state, metadata = _read_safetensors(file)
    if metadata.get("kind", kind) != kind:
        raise ExportError(
            f"{file}: its metadata says kind {metadata['kind']!r} but {CONFIG_FILE} says {kind!r}; export the model again"
        )
    return {
        "kind": kind,
        "config": header["config"],
        "meta": header.get("meta", {}),
        "state_dict": state,
        "file": file,
    }


def read_tensors(file: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a ``.safetensors`` file, or of a ``.pt`` state dict written before safetensors
    (``weights_only``); an ExportError naming the file when it is corrupt, truncated or not tensors."""
    file = Path(file)
    if file.suffix == ".safetensors":
        return _read_safetensors(file)[0]
    state = _torch_load(file)
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ExportError(f"{file}: not a state dict (a mapping of names to tensors)")
    return state


def load_state(
    module: torch.nn.Module, state: dict[str, torch.Tensor], file: str | Path, source: str
) -> torch.nn.Module:
    """``module`` with ``state`` loaded once every key and shape matches (``check_state``)."""
    check_state(module.state_dict(), state, file, source)
    module.load_state_dict(state)
    return module


def check_state(
    expected: dict[str, torch.Tensor], state: dict[str, torch.Tensor], file: str | Path, source: str
) -> None:
    """An ExportError unless ``state`` has the keys and shapes of ``expected`` (a model's state dict,
    on the meta device when only shapes are needed), naming ``file``, the first key whose shape differs
    (in the file and in the model of ``source``, the config it was built from) and the keys missing
    from the file or unknown to the model."""
    problems = []
    wrong = next((k for k, v in expected.items() if k in state and state[k].shape != v.shape), None)
    if wrong is not None:
        problems.append(
            f"{wrong} is {tuple(state[wrong].shape)} in the file, {tuple(expected[wrong].shape)} in the model"
        )
    missing = [k for k in expected if k not in state]
    if missing:
        problems.append(f"missing from the file: {_names(missing)}")
    unexpected = [k for k in state if k not in expected]
    if unexpected:
        problems.append(f"not in the model: {_names(unexpected)}")
    if problems:
        raise ExportError(f"{file}: the weights do not fit the model of {source}: {'; '.join(problems)}")


def read_lam(path: str | Path) -> dict[str, Any]:
    """``read_export`` of a stage-1 export whose weights fit the model its config describes (checked
    on the meta device: no weights are allocated), so a command can refuse it before any work."""
    payload = read_export(path, LAM_KIND)
    with torch.device("meta"):
        model = _lam(payload)
    check_state(model.state_dict(), payload["state_dict"], payload["file"], _config_source(payload))
    return payload


def load_lam(path: str | Path):
    """The stage-1 latent action model from an export, in eval mode."""
    payload = read_export(path, LAM_KIND)
    return load_state(_lam(payload), payload["state_dict"], payload["file"], _config_source(payload)).eval()


def _lam(payload: dict[str, Any]):
    from conla.models.lam import LAMConfig, LatentActionModel

    try:
        cfg = LAMConfig(**payload["config"])
    except (TypeError, ValueError) as err:  # a key of another version, or a value out of range
        raise ExportError(
            f"{payload['file']}: {_config_source(payload)} is not a LAM config ({err})"
        ) from None
    return LatentActionModel(cfg)


def _config_source(payload: dict[str, Any]) -> str:
    return CONFIG_FILE if payload["file"].suffix == ".safetensors" else "its config"


def _weights_file(path: Path, kind: str) -> Path:
    """The weights file of an export folder (the new format first) or the file itself; an ExportError
    that says what the path is when it holds none."""
    if path.is_file():
        return path
    if path.is_dir():
        for name in (WEIGHTS_FILE, LEGACY_FILE):
            if (path / name).is_file():
                return path / name
    if not path.exists():
        raise ExportError(f"{path}: no {WEIGHTS_FILE} export found (the path does not exist)")
    if (path / "policy.json").is_file():
        raise ExportError(
            f"{path} is a policy export (stage 2 or 3), not a {kind} export; give the export/ folder of `conla stage1`"
        )
    hint = (
        " (a DeepSpeed checkpoint folder? give the run's export/ folder)"
        if (path / "latest").exists()
        else ""
    )
    raise ExportError(f"{path}: no {WEIGHTS_FILE} export found{hint}")


def _check_kind(path: Path, found: str | None, kind: str) -> None:
    if found != kind:
        raise ExportError(
            f"{path}: this is {'a ' + found if found else 'not a conla'} export, expected {kind}"
        )


def _read_config(weights: Path) -> dict[str, Any]:
    """The ``export.json`` beside a ``model.safetensors``: its kind, config and meta."""
    file = weights.parent / CONFIG_FILE
    if not file.is_file():
        raise ExportError(
            f"{weights}: no {CONFIG_FILE} beside it (the export's kind and config); give the export/ folder as it was written"
        )
    try:
        header = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ExportError(f"{file}: not valid JSON ({err})") from None
    if not isinstance(header, dict) or not isinstance(header.get("config"), dict):
        raise ExportError(f"{file}: not an export description (a JSON object with kind, config and meta)")
    return header


def _read_safetensors(file: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and the metadata of a safetensors file."""
    # SafetensorError: a header that is cut off, not JSON, or promises more bytes than the file has.
    try:
        with safe_open(file, framework="pt", device="cpu") as handle:
            names = handle.keys()
            return {name: handle.get_tensor(name) for name in names}, handle.metadata() or {}
    except SafetensorError as err:
        raise ExportError(
            f"{file}: not a readable model export (truncated or corrupt: {_reason(err)})"
        ) from None


def _torch_load(file: Path) -> Any:
    try:
        return torch.load(file, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # a text file, or a pickle holding more than tensors: never run it
        raise ExportError(
            f"{file}: not a model export (not a PyTorch file, or it holds objects other than tensors, "
            "which are never loaded)"
        ) from None
    except Exception as err:  # truncated or corrupt zip archive
        raise ExportError(
            f"{file}: not a readable model export (truncated or corrupt: {_reason(err)})"
        ) from None


def _reason(err: Exception) -> str:
    text = str(err).strip()
    return text.splitlines()[0][:120] if text else type(err).__name__


def _names(keys: list[str]) -> str:
    more = f" and {len(keys) - 3} more" if len(keys) > 3 else ""
    return ", ".join(keys[:3]) + more
