"""The latent action model's config: :class:`LAMConfig` (every field a key of ``conla stage1``'s ``model``
section), its named presets and :func:`lam_config`. :mod:`conla.models.lam` builds the model from it and
re-exports these names."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from conla.models.quantizer import CODE_REPLACEMENTS, QUANTIZERS, CodeReplacement, QuantizerMode


def pool_shape(num_tokens: int) -> tuple[int, int]:
    """The most square (rows, cols) grid with ``num_tokens`` cells: 4 -> (2, 2), 8 -> (2, 4), 3 -> (1, 3)."""
    rows = max(r for r in range(1, math.isqrt(num_tokens) + 1) if num_tokens % r == 0)
    return rows, num_tokens // rows


# The sizes of each named preset that differ from LAMConfig's defaults (which are "debug": a model
# small enough for CPU tests and the local pipeline). "paper" is LAPA's latent action model (~340 M).
_PAPER = dict(
    image_size=256, patch_size=32, width=1024, heads=16, spatial_layers=8, temporal_layers=8, decoder_layers=8
)
_MID = dict(
    image_size=128, patch_size=16, width=256, heads=8, spatial_layers=4, temporal_layers=4, decoder_layers=4
)


# Fields of LAMConfig that say how a model was made, not what it is: an export does not save them.
LABELS = ("preset", "seed")


@dataclass
class LAMConfig:
    """The latent action model's config, and the ``model`` section of ``conla stage1`` as it is:
    every field is a YAML key, and ``preset`` names the values the others start from (see
    :mod:`conla.config`). A model built in code takes :func:`lam_config`."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {"paper": _PAPER, "debug": {}, "mid": _MID}

    # Which preset's sizes the other fields started from. A label, not part of the model: two configs
    # with the same values are equal whatever their presets, and an export does not save it.
    preset: Literal["paper", "mid", "debug"] = dataclasses.field(default="debug", compare=False)
    # The seed of the initial weights (and of the codebook's data-dependent initialisation and
    # replacement draws); None: the stage's ``data.seed``. Like ``preset``, not part of the model.
    seed: int | None = dataclasses.field(default=None, compare=False)
    image_size: int = 64
    patch_size: int = 16
    width: int = 64
    heads: int = 4
    spatial_layers: int = 2  # encoder spatial transformer, per frame
    temporal_layers: int = 2  # encoder temporal transformer, across the 2 frames
    decoder_layers: int = 2
    mlp_ratio: float = 4.0
    num_tokens: int = 4  # latent action sequence length
    codebook_size: int = 8
    code_dim: int = 32
    disentangle: bool = True  # False = LAPA: no split / heads; the difference goes straight to the quantizer
    quantizer: QuantizerMode = "vq"
    commitment: float = 0.25
    # How unused codes are replaced (see the quantizer): "ema" = codes whose usage EMA falls below
    # dead_code_threshold are re-drawn from batch vectors every few steps (stage 1's loss.dead_codes: whole run or warm-up); "lapa" = LAPA's
    # fixed schedule (steps 1, 101, ..., 901, then every 500 to 5,000), copying used codes.
    code_replacement: CodeReplacement = "ema"
    # Codes whose usage EMA is below this fraction count as dead (replaced by batch encoder outputs).
    dead_code_threshold: float = 0.03
    # Decay of the per-code usage EMA: at 0.9 a code unused for ~15 steps counts as dead.
    usage_decay: float = 0.9
    token_positions: bool = True  # learned positions of the latent tokens in the decoder's context
    # The decoder predicts O_{t+k} - O_t, added to O_t (our addition; LAPA predicts O_{t+k} itself from
    # O_t's patch embeddings, which lose each patch's brightness and contrast to their LayerNorm).
    residual: bool = False
    # With residual: the decoder also predicts, for each output pixel, an offset in pixels into O_t, and
    # adds its change to O_t resampled there (our addition): moving a small object becomes moving its
    # pixels, not drawing it again at each position (docs/ablation.md measures it).
    warp: bool = False
    # The offsets' gradient is taken from O_t blurred by a Gaussian of this many pixels (the value
    # stays O_t's): bilinear sampling alone sees one pixel around, so a zero offset never finds an
    # object that moved several pixels (the study's move a median 8 px at 64 px). 0: plain sampling.
    warp_reach: float = 4.0
    # LAPA's LayerNorm over each input patch's pixels (PatchEmbed), in the encoder and so in the
    # decoder's queries; False drops it, so both see the patch's brightness and contrast (our addition).
    patch_norm: bool = True
    # The decoder's queries also get a linear projection of O_t's raw patch pixels (our addition;
    # LAPA's decoder reads O_t only as the encoder's patch embeddings).
    decoder_pixels: bool = False
    # The prediction is scaled per colour channel by the ratio of O_{t+k}'s mean to O_t's (our
    # addition): a scene-wide change of brightness or tint reaches the decoder's output through these
    # 3 numbers, which cannot say where anything moved, so the latent codes need not carry it.
    light: bool = False
    dropout: float = 0.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError('<field>: <what is wrong>; <how to fix it>')."""
        if self.preset not in self.PRESETS:
            raise ValueError(f"preset: must be one of {', '.join(self.PRESETS)}; got {self.preset!r}")
        if self.seed is not None and self.seed < 0:
            raise ValueError(f"seed: must be >= 0 or null (data.seed), got {self.seed}")
        for name in ("image_size", "patch_size", "width", "heads", "num_tokens", "codebook_size", "code_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("spatial_layers", "decoder_layers"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.temporal_layers < 1:
            raise ValueError(
                f"temporal_layers: must be >= 1 (it is where the two frames meet), got {self.temporal_layers}"
            )
        if self.image_size % self.patch_size:
            raise ValueError(
                f"image_size: {self.image_size} is not a multiple of patch_size {self.patch_size}; "
                "pick sizes such as 256/32 or 64/16"
            )
        rows, cols = pool_shape(self.num_tokens)
        if cols > self.grid:
            raise ValueError(
                f"num_tokens: {self.num_tokens} tokens downsample the {self.grid}x{self.grid} patch grid to "
                f"{rows}x{cols}, more than it has; use fewer tokens or smaller patches"
            )
        if self.width % self.heads:
            raise ValueError(f"width: {self.width} is not divisible by heads {self.heads}; change either")
        if self.disentangle and self.width % 2:
            raise ValueError(
                f"width: must be even when disentangle is on (it is split in halves), got {self.width}"
            )
        if self.quantizer not in QUANTIZERS:
            raise ValueError(f"quantizer: must be one of {', '.join(QUANTIZERS)}; got {self.quantizer!r}")
        if self.code_replacement not in CODE_REPLACEMENTS:
            raise ValueError(
                f"code_replacement: must be one of {', '.join(CODE_REPLACEMENTS)}; got {self.code_replacement!r}"
            )
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio: must be > 0, got {self.mlp_ratio}")
        if self.commitment < 0:
            raise ValueError(f"commitment: must be >= 0, got {self.commitment}")
        if not 0.0 < self.usage_decay < 1.0:
            raise ValueError(f"usage_decay: must be in (0, 1), got {self.usage_decay}")
        if not 0.0 <= self.dead_code_threshold < 1.0:
            raise ValueError(f"dead_code_threshold: must be in [0, 1), got {self.dead_code_threshold}")
        if self.dead_code_threshold >= 1.0 / self.codebook_size:
            # The usage EMA is a share of the codebook's use: at or above 1/size even a codebook used
            # evenly counts as dead, and its codes are re-drawn (the default 0.03 is a quarter of 1/8).
            raise ValueError(
                f"dead_code_threshold: {self.dead_code_threshold} is at or above a code's share of an evenly "
                f"used codebook of {self.codebook_size} ({1.0 / self.codebook_size:.4g}), so every code would "
                f"count as dead; set it below, e.g. model.dead_code_threshold={0.24 / self.codebook_size:.3g}"
            )
        if self.warp and not self.residual:
            raise ValueError(
                "warp: the warped O_t is what the decoder's change is added to, so it needs "
                "residual=true; set model.residual=true or model.warp=false"
            )
        if self.warp_reach < 0:
            raise ValueError(f"warp_reach: must be >= 0 (pixels; 0 = plain sampling), got {self.warp_reach}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout: must be in [0, 1), got {self.dropout}")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def action_dim(self) -> int:
        """Channels of the downsampled per-frame tokens and of their difference: ``code_dim`` without
        the disentanglement module (LAPA projects to the quantizer's dimension first), the full
        width with it (``Z`` is split in halves before quantization)."""
        return self.width if self.disentangle else self.code_dim

    def to_dict(self) -> dict[str, Any]:
        """The model's values, as an export saves them (without the preset and seed that chose them)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in LABELS}


def lam_config(preset: str = "debug", **overrides: Any) -> LAMConfig:
    """The named preset with ``overrides`` applied (field names of :class:`LAMConfig`)."""
    if preset not in LAMConfig.PRESETS:
        raise ValueError(f"unknown LAM preset {preset!r}; choose one of: {', '.join(LAMConfig.PRESETS)}")
    fields = {f.name for f in dataclasses.fields(LAMConfig)} - {"preset"}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(
            f"unknown LAMConfig field(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}"
        )
    return LAMConfig(**{**LAMConfig.PRESETS[preset], **overrides}, preset=preset)
