"""The pyfunc of a conla export, logged as code by :func:`conla.models.mlflow_models.log_export`
(MLflow's models-from-code): MLflow runs this file when it loads the model. What it takes and
returns is in :mod:`conla.models.mlflow_models`."""

from __future__ import annotations

import io
from typing import Any

import mlflow
import numpy as np


class ConLAExportModel(mlflow.pyfunc.PythonModel):
    """A stage-1 LAM or a stage-2/3 policy, loaded from the logged ``export`` artifact."""

    def load_context(self, context) -> None:
        from conla.models.io import LAM_KIND
        from conla.models.mlflow_models import EXPORT_ARTIFACT, export_kind

        folder = context.artifacts[EXPORT_ARTIFACT]
        self.kind = export_kind(folder)
        if self.kind == LAM_KIND:
            from conla.models.io import load_lam

            self.model = load_lam(folder)
        else:
            from conla.models.policy import ConLAPolicy

            self.model = ConLAPolicy.from_pretrained(folder)

    def predict(self, context, model_input, params: dict[str, Any] | None = None) -> np.ndarray:
        import torch

        from conla.models.io import LAM_KIND

        with torch.no_grad():
            if self.kind == LAM_KIND:
                o_t, o_tk = (_to_tensor(model_input[name]) for name in ("o_t", "o_tk"))
                return self.model.latent_actions(o_t, o_tk).numpy()
            images = [_decode(image) for image in model_input["image"]]
            instructions = [str(text) for text in model_input["instruction"]]
            # One forward for a batch of one size; images of different sizes go one at a time.
            batches = [(images, instructions)]
            if len({image.shape for image in images}) > 1:
                batches = [([image], [text]) for image, text in zip(images, instructions, strict=True)]
            predict = (
                self.model.predict_actions if self.model.spec.head == "action" else self.model.predict_tokens
            )
            return np.concatenate([predict(np.stack(frames), texts) for frames, texts in batches])


def _to_tensor(frames) -> Any:
    """uint8 (N, H, W, 3) -> float (N, 3, H, W) in [0, 1], as stage 1 and latent labeling feed the LAM."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(frames, np.uint8)).permute(0, 3, 1, 2).float().div_(255.0)


def _decode(image: bytes) -> np.ndarray:
    """PNG or JPEG bytes -> uint8 (H, W, 3) RGB."""
    from PIL import Image

    with Image.open(io.BytesIO(image)) as picture:
        return np.asarray(picture.convert("RGB"))


mlflow.models.set_model(ConLAExportModel())
