"""The typed config of ``conla evaluate``: which export, which data, and how each measurement runs."""

from __future__ import annotations

import dataclasses
from typing import Literal

from conla.config import InitConfig, OutputConfig, Section, TrackingConfig


@dataclasses.dataclass
class EvalDataConfig(Section):
    dir: str = ""  # a `conla prepare` output folder (its pairs/ Parquet)
    max_pairs: int = 2000  # a seeded random subset when the dataset holds more
    seed: int = 0
    batch_size: int = 64  # pairs per encoder / decoder forward pass

    def validate(self) -> None:
        if self.max_pairs < 2:
            raise ValueError(f"max_pairs: must be >= 2, got {self.max_pairs}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {self.batch_size}")


@dataclasses.dataclass
class ProbeConfig(Section):
    """Linear probes: train/test split by clip (stratified by class), deterministic from ``seed``."""

    test_fraction: float = 0.3
    epochs: int = 300  # logistic regression: lbfgs iterations (one full-batch gradient each)
    l2: float = 1e-3  # logistic regression: minimises mean cross-entropy + l2 * |W|^2
    ridge: float = 1.0  # ridge regression (continuous targets): lambda
    seed: int = 0

    def validate(self) -> None:
        if not 0.0 < self.test_fraction < 1.0:
            raise ValueError(f"test_fraction: must be in (0, 1), got {self.test_fraction}")
        if self.epochs < 1:
            raise ValueError(f"epochs: must be >= 1, got {self.epochs}")
        if self.l2 < 0 or self.ridge < 0:
            raise ValueError(f"l2/ridge: must be >= 0, got {self.l2}/{self.ridge}")


@dataclasses.dataclass
class TransplantConfig(Section):
    """Fig. 5: the latent of each of ``sources`` pairs (one per class) decoded on ``targets`` other scenes."""

    sources: int = 6
    targets: int = 8
    seed: int = 0

    def validate(self) -> None:
        if self.sources < 1 or self.targets < 1:
            raise ValueError(f"sources/targets: must be >= 1, got {self.sources}/{self.targets}")


@dataclasses.dataclass
class PlotsConfig(Section):
    tsne_per_class: int = 100  # the paper samples 100 clips per category (Fig. 6)
    tsne_max_points: int = 2000
    perplexity: float = 30.0  # lowered to (points - 1) / 3 for small sets
    reconstructions: int = 8  # rows of the reconstruction grid

    def validate(self) -> None:
        if self.tsne_per_class < 1 or self.tsne_max_points < 2:
            raise ValueError("tsne_per_class must be >= 1 and tsne_max_points >= 2")
        if self.perplexity <= 0:
            raise ValueError(f"perplexity: must be > 0, got {self.perplexity}")
        if self.reconstructions < 1:
            raise ValueError(f"reconstructions: must be >= 1, got {self.reconstructions}")


@dataclasses.dataclass
class EvaluateConfig(Section):
    data: EvalDataConfig = dataclasses.field(default_factory=EvalDataConfig)
    init: InitConfig = dataclasses.field(default_factory=InitConfig)  # init.from: the stage-1 export
    probes: ProbeConfig = dataclasses.field(default_factory=ProbeConfig)
    transplant: TransplantConfig = dataclasses.field(default_factory=TransplantConfig)
    plots: PlotsConfig = dataclasses.field(default_factory=PlotsConfig)
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto: cuda when available
    output: OutputConfig = dataclasses.field(default_factory=lambda: OutputConfig(dir="outputs/evaluate"))
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
