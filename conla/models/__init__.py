"""The models (torch only): the latent action model, its quantizer and losses; the policy lives in
``conla.models.policy`` and its action bins in ``conla.models.actions``."""

from __future__ import annotations

from conla.models.blocks import Block, CrossBlock
from conla.models.lam import (
    EncodeOutput,
    LAMConfig,
    LAMOutput,
    LatentActionModel,
    lam_config,
)
from conla.models.losses import (
    LossWeights,
    change_weighted_loss,
    info_nce_loss,
    reconstruction_loss,
    stage1_losses,
    supervised_contrastive_loss,
)
from conla.models.quantizer import QuantizeOutput, VectorQuantizer

__all__ = [
    "Block",
    "CrossBlock",
    "EncodeOutput",
    "LAMConfig",
    "LAMOutput",
    "LatentActionModel",
    "LossWeights",
    "QuantizeOutput",
    "VectorQuantizer",
    "change_weighted_loss",
    "info_nce_loss",
    "lam_config",
    "reconstruction_loss",
    "stage1_losses",
    "supervised_contrastive_loss",
]
