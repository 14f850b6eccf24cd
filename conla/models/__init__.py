"""Stage-1 models: the latent action model, its quantizer and losses (torch only)."""

from __future__ import annotations

from conla.models.lam import (
    LAM_PRESETS,
    Block,
    CrossBlock,
    EncodeOutput,
    LAMConfig,
    LAMOutput,
    LatentActionModel,
    lam_config,
)
from conla.models.losses import (
    LossWeights,
    info_nce_loss,
    reconstruction_loss,
    stage1_losses,
    supervised_contrastive_loss,
)
from conla.models.quantizer import QuantizeOutput, VectorQuantizer

__all__ = [
    "LAM_PRESETS",
    "Block",
    "CrossBlock",
    "EncodeOutput",
    "LAMConfig",
    "LAMOutput",
    "LatentActionModel",
    "LossWeights",
    "QuantizeOutput",
    "VectorQuantizer",
    "info_nce_loss",
    "lam_config",
    "reconstruction_loss",
    "stage1_losses",
    "supervised_contrastive_loss",
]
