"""Exports as MLflow models: log a stage's ``export/`` folder as a pyfunc model (the safetensors
weights and their JSON config as its artifact), register it, and fetch one back by URI.

    logged = log_export(run, export_dir, "conla-lam")     # after `conla stage1` wrote export/
    folder = fetch_model("models:/conla-lam/3")            # conla.tracking: what `init.from` accepts

The pyfunc (:mod:`conla.models.mlflow_entry`, logged as code, not as a pickle) loads with
``mlflow.pyfunc.load_model(uri)`` wherever ``conla`` is installed:

- a stage-1 export (``conla-lam``) takes ``{"o_t", "o_tk"}``, each uint8 (N, H, W, 3) RGB at the
  model's image size, and returns the (N, tokens) int64 latent action codes, as latent labeling
  writes them;
- a policy export (``conla-policy``) takes a table of ``image`` (PNG or JPEG bytes) and
  ``instruction`` (text) and returns (N, 7) float64 robot actions for a stage-3 export, or the
  (N, tokens) int64 latent tokens for a stage-2 one.

The ``export/`` folders keep loading without MLflow (``conla.models.io.load_lam``,
``ConLAPolicy.from_pretrained``); the MLflow model is a second home for the same files.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from conla.tracking import EXPORT_ARTIFACT, use_store

if TYPE_CHECKING:
    from conla.tracking import Run

ARTIFACT = "model"  # the logged model's name in its run
LAM_MODEL = "conla-lam"  # the default registered names
POLICY_MODEL = "conla-policy"
ENTRY_FILE = Path(__file__).with_name("mlflow_entry.py")


@dataclasses.dataclass
class LoggedExport:
    model_uri: str  # the logged model (models:/m-...)
    run_uri: str  # runs:/RUN_ID/model
    registered: str | None = None  # models:/NAME/VERSION, when registered

    def describe(self) -> str:
        where = self.registered or self.run_uri
        return f"MLflow model {where} (load with mlflow.pyfunc.load_model, or init.from={where})"


def export_kind(folder: str | Path) -> str:
    """``conla-lam`` or ``conla-policy``: what a stage's ``export/`` folder holds."""
    from conla.models.io import CONFIG_FILE, LAM_KIND, LEGACY_FILE
    from conla.models.policy import POLICY_KIND, SPEC_FILE

    folder = Path(folder)
    if (folder / SPEC_FILE).is_file():
        return POLICY_KIND
    if (folder / CONFIG_FILE).is_file() or (folder / LEGACY_FILE).is_file():
        return LAM_KIND
    raise ValueError(f"{folder}: not a conla export (no {CONFIG_FILE} and no {SPEC_FILE})")


# ----------------------------------------------------------------------------- logging


def log_export(run: Run, export_dir: str | Path, registered_name: str | None) -> LoggedExport | None:
    """Log ``export_dir`` as the MLflow model ``model`` of ``run`` (nothing when tracking is off) and
    register it as ``registered_name`` (not when None or empty)."""
    if not run.enabled:
        return None
    import mlflow

    export_dir = Path(export_dir)
    kind = export_kind(export_dir)
    signature, example = _signature(export_dir, kind)
    with use_store(run.uri), mlflow.start_run(run_id=run.run_id):
        info = mlflow.pyfunc.log_model(
            name=ARTIFACT,
            python_model=str(ENTRY_FILE),
            artifacts={EXPORT_ARTIFACT: str(export_dir)},
            signature=signature,
            input_example=example,
            pip_requirements=_requirements(kind),
            metadata={"conla_kind": kind},
        )
        logged = LoggedExport(info.model_uri, f"runs:/{run.run_id}/{ARTIFACT}")
        if registered_name:
            version = mlflow.register_model(info.model_uri, registered_name)
            logged.registered = f"models:/{version.name}/{version.version}"
    tags = {"conla.model": logged.run_uri}
    if logged.registered:
        tags["conla.registered_model"] = logged.registered
    run.set_tags(tags)
    return logged


def _signature(export_dir: Path, kind: str):
    from mlflow.models import ModelSignature
    from mlflow.types.schema import ColSpec, DataType, Schema, TensorSpec

    from conla.models.io import LAM_KIND

    if kind == LAM_KIND:
        from conla.models.io import read_export

        cfg = read_export(export_dir, LAM_KIND)["config"]
        side, tokens = int(cfg["image_size"]), int(cfg["num_tokens"])
        frames = (-1, side, side, 3)
        inputs = Schema(
            [TensorSpec(np.dtype(np.uint8), frames, "o_t"), TensorSpec(np.dtype(np.uint8), frames, "o_tk")]
        )
        outputs = Schema([TensorSpec(np.dtype(np.int64), (-1, tokens))])
        blank = np.zeros((1, side, side, 3), np.uint8)
        return ModelSignature(inputs, outputs), {"o_t": blank, "o_tk": blank}
    import pandas as pd

    from conla.models.policy import read_policy_spec

    spec = read_policy_spec(export_dir)["spec"]
    inputs = Schema([ColSpec(DataType.binary, "image"), ColSpec(DataType.string, "instruction")])
    if spec["head"] == "action":
        outputs = Schema([TensorSpec(np.dtype(np.float64), (-1, 7))])
    else:
        outputs = Schema([TensorSpec(np.dtype(np.int64), (-1, int(spec["num_tokens"])))])
    example = pd.DataFrame(
        {"image": [png_bytes(np.zeros((64, 64, 3), np.uint8))], "instruction": ["pick up the cup"]}
    )
    return ModelSignature(inputs, outputs), example


def _requirements(kind: str) -> list[str]:
    """What loading the pyfunc imports, pinned to the versions installed here (``conla`` itself
    comes from this repository: ``pip install .``)."""
    from importlib.metadata import PackageNotFoundError, version

    names = ["conla", "torch", "safetensors", "numpy", "pandas"]
    if kind != "conla-lam":
        names += ["transformers", "pillow"]
    pins = []
    for name in names:
        try:
            pins.append(f"{name}=={version(name)}")
        except PackageNotFoundError:
            pins.append(name)
    return pins


def png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()
