"""The typed config of ``conla stage1`` (model, losses, optimizer, data, DeepSpeed and scaling),
and the training sections stages 2 and 3 share with it (``conla/train/policy_config.py``).

The ``model`` section is the LAM's own :class:`~conla.models.lam.LAMConfig`, presets included."""

from __future__ import annotations

import dataclasses
from typing import Literal

from conla.config import InitConfig, OutputConfig, RayConfig, Section, TrackingConfig
from conla.models.lam import LAMConfig


@dataclasses.dataclass
class LossConfig(Section):
    action: float = 1.0  # weight of the supervised contrastive loss on Z_a (Eq. 4)
    visual: float = 1.0  # weight of the InfoNCE loss on Z_v (Eq. 6)
    # A factor on both contrastive weights (our addition; 1: the paper's loss). The presets set the
    # weights, so this scales every Table 3 variant alike: at 1 the contrastive gradients are about a
    # thousand times the reconstruction's when they switch on, and collapse Z_a (docs/ablation.md).
    contrastive_scale: float = 1.0
    temperature: float = 0.07
    warmup_steps: int = 5000  # reconstruction (and VQ) only before this step (Algorithm 1)
    # Our addition (false: the paper's Eq. 4 and 6): both contrastive losses compare the embeddings
    # minus their (global) batch mean. On embeddings that do not yet tell the classes apart the
    # lowest value of either loss is every pair at one point, which the uncentred losses reach within
    # a few dozen steps of switching on, at any weight; centred, one point is not reachable and the
    # lowest value is the pairs spread evenly (docs/ablation.md, "Why Z_a collapses").
    center: bool = False
    # Where Z_v's positive comes from: the reversed pair (ConLA) or a second, augmented forward view
    # (the paper's "action_visual_noinv" ablation).
    visual_positive: Literal["reverse", "second_view"] = "reverse"
    # Both contrastive losses over the global batch (embeddings and labels gathered across the
    # data-parallel ranks, with gradients); false: each rank's own micro-batch only.
    global_batch: bool = True
    # When model.code_replacement=ema re-draws dead codes: during warm-up only, or the whole run. After
    # warm-up the contrastive terms move Z_a faster than the codebook follows, and codes die then.
    dead_codes: Literal["warmup", "always"] = "always"
    # Pairs whose instruction got no class (classes.json `uncertain_id`) are negatives for others but
    # have no positives; true: they are one class, positives of each other.
    uncertain_as_class: bool = False
    # Our addition (0: the paper's MSE): the reconstruction's squared error weighted per pixel by how
    # much the pixel changes between O_t and O_t+k, 1 + change_weight * change / the image's mean
    # change (conla.models.losses.change_weighted_loss), so the object's old and new places weigh more
    # than a still background.
    change_weight: float = 0.0

    def weights(self) -> tuple[float, float]:
        """The action and visual weights the loss uses: each times ``contrastive_scale``."""
        return self.action * self.contrastive_scale, self.visual * self.contrastive_scale

    def validate(self) -> None:
        if self.action < 0 or self.visual < 0:
            raise ValueError("action/visual: loss weights must be >= 0")
        if self.contrastive_scale < 0:
            raise ValueError(f"contrastive_scale: must be >= 0, got {self.contrastive_scale}")
        if self.temperature <= 0:
            raise ValueError(f"temperature: must be > 0, got {self.temperature}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps: must be >= 0, got {self.warmup_steps}")
        if self.change_weight < 0:
            raise ValueError(f"change_weight: must be >= 0, got {self.change_weight}")


@dataclasses.dataclass
class OptimConfig(Section):
    steps: int = 100_000
    batch_size: int = 96  # global batch (all workers, all accumulation steps)
    micro_batch_size: int | None = None  # per worker and step; None: batch_size / workers
    lr: float = 1e-4
    # LAPA's LAQTrainer (laq/laq_model/laq_trainer.py): wd=0, max_grad_norm=0.5, betas (0.9, 0.99).
    weight_decay: float = 0.0
    betas: list[float] = dataclasses.field(default_factory=lambda: [0.9, 0.99])
    grad_clip: float = 0.5
    lr_warmup_steps: int = 0  # linear lr warm-up (DeepSpeed WarmupLR)
    # constant: lr after the warm-up; cosine: from lr after the warm-up down to 0 at the last step
    # (DeepSpeed WarmupCosineLR).
    lr_schedule: Literal["constant", "cosine"] = "constant"

    def validate(self) -> None:
        if self.steps < 1:
            raise ValueError(f"steps: must be >= 1, got {self.steps}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {self.batch_size}")
        if self.lr <= 0:
            raise ValueError(f"lr: must be > 0, got {self.lr}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"betas: two numbers in [0, 1), got {self.betas}")
        if self.micro_batch_size is not None and self.micro_batch_size < 1:
            raise ValueError(
                f"micro_batch_size: must be >= 1 or null (batch_size / num_workers), got {self.micro_batch_size}"
            )
        if self.grad_clip < 0:
            raise ValueError(f"grad_clip: must be >= 0 (0 turns it off), got {self.grad_clip}")
        if self.lr_warmup_steps < 0:
            raise ValueError(f"lr_warmup_steps: must be >= 0, got {self.lr_warmup_steps}")
        if self.lr_schedule == "cosine" and self.lr_warmup_steps >= self.steps:
            raise ValueError(
                f"lr_schedule: cosine decays after the warm-up, but lr_warmup_steps ({self.lr_warmup_steps}) "
                f">= steps ({self.steps}); shorten the warm-up"
            )


@dataclasses.dataclass
class DataConfig(Section):
    dir: str = ""  # a `conla prepare` output folder (its pairs/ Parquet)
    sampler: Literal["random", "class_aware"] = "random"
    # class_aware: each micro-batch holds `classes_per_batch` classes x (micro-batch / P) pairs, so
    # the supervised contrastive loss has positives (batch 96 over 174 SSv2 classes has few at random).
    classes_per_batch: int = 8
    buffer_size: int = 4096  # pairs a worker holds to draw class-aware batches from
    # The data-side draws (the second view's jitter), and the default of model.seed and sampler_seed.
    seed: int = 0
    sampler_seed: int | None = None  # the order of the batches; None: data.seed

    def validate(self) -> None:
        if self.classes_per_batch < 1:
            raise ValueError(f"classes_per_batch: must be >= 1, got {self.classes_per_batch}")
        if self.sampler_seed is not None and self.sampler_seed < 0:
            raise ValueError(f"sampler_seed: must be >= 0 or null (data.seed), got {self.sampler_seed}")


@dataclasses.dataclass
class DeepSpeedConfig(Section):
    zero_stage: Literal[0, 1, 2, 3] = 2
    offload_optimizer: bool = False
    precision: Literal["auto", "fp32", "bf16"] = "auto"  # auto: bf16 on GPU, fp32 on CPU


@dataclasses.dataclass
class ScalingConfig(Section):
    num_workers: int = 2
    use_gpu: bool = False
    cpus_per_worker: float = 1.0

    def validate(self) -> None:
        if self.num_workers < 1:
            raise ValueError(f"num_workers: must be >= 1, got {self.num_workers}")


@dataclasses.dataclass
class CheckpointConfig(Section):
    every: int = 1000  # report a checkpoint every N steps (and at the end)
    keep: int = 2
    max_failures: int = 0  # FailureConfig: worker-group restarts from the last checkpoint

    def validate(self) -> None:
        if self.every < 1:
            raise ValueError(f"every: must be >= 1, got {self.every}")
        if self.keep < 1:
            raise ValueError(f"keep: must be >= 1, got {self.keep}")


def check_print_every(every: int, print_every: int) -> None:
    if print_every < 0 or (print_every and print_every % every):
        raise ValueError(
            f"print_every: 0 or a multiple of log.every ({every}), got {print_every}: lines are printed "
            "at logging steps"
        )


@dataclasses.dataclass
class LogConfig(Section):
    every: int = 50  # metrics every N steps
    # A progress line every N steps when the output is not a terminal (a multiple of `every`; 0: at
    # every logging step). On a terminal rank 0 shows a progress bar instead.
    print_every: int = 0
    images_every: int = 1000  # reconstruction grids every N steps (0: never)
    images: int = 4  # pairs shown in a grid
    # Warn (and say so in the result) when fewer than this share of the codebook is live: codes whose
    # usage EMA is at least model.dead_code_threshold. A collapsed codebook labels every pair alike.
    min_live_codes: float = 0.75
    # Warn when, after warm-up, the mean cosine similarity between two pairs' action embeddings
    # (latent/z_a_cosine) is at least this: the supervised contrastive loss has collapsed them.
    max_z_a_cosine: float = 0.95

    def validate(self) -> None:
        check_print_every(self.every, self.print_every)
        if not 0.0 <= self.min_live_codes <= 1.0:
            raise ValueError(f"min_live_codes: a share of the codebook in [0, 1], got {self.min_live_codes}")
        if not -1.0 <= self.max_z_a_cosine <= 1.0:
            raise ValueError(f"max_z_a_cosine: a cosine similarity in [-1, 1], got {self.max_z_a_cosine}")


@dataclasses.dataclass
class LAMInitConfig(InitConfig):
    """``init.from``: a stage-1 export to start from. ``init.parts``: load only these parts of it
    (submodule names of the LAM, e.g. ``decoder`` or ``encoder.patch_embed``; null: the whole model);
    the rest starts from ``model.seed`` and, without ``quantizer``, the codebook from the first batch;
    with ``init.parts`` only the loaded parts' shapes must match the export, so the rest of ``model.*``
    may differ from it (another codebook size, say). ``init.freeze``: parts whose weights do not train
    (loaded or not)."""

    parts: list[str] | None = None
    freeze: list[str] = dataclasses.field(default_factory=list)

    def validate(self) -> None:
        if self.parts is not None and not self.from_:
            raise ValueError(
                "parts: names parts of init.from, which is not set; set init.from or drop init.parts"
            )
        if self.parts is not None and not self.parts:
            raise ValueError(
                "parts: an empty list loads nothing; name parts of the model, or null for all of it"
            )
        for name in (*(self.parts or ()), *self.freeze):
            if not name or name.startswith(".") or name.endswith("."):
                raise ValueError(f"{name!r} is not a part name: a submodule of the LAM, e.g. decoder")


@dataclasses.dataclass
class Stage1Config(Section):
    model: LAMConfig = dataclasses.field(default_factory=LAMConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    deepspeed: DeepSpeedConfig = dataclasses.field(default_factory=DeepSpeedConfig)
    scaling: ScalingConfig = dataclasses.field(default_factory=ScalingConfig)
    checkpoint: CheckpointConfig = dataclasses.field(default_factory=CheckpointConfig)
    log: LogConfig = dataclasses.field(default_factory=LogConfig)
    init: LAMInitConfig = dataclasses.field(default_factory=LAMInitConfig)
    output: OutputConfig = dataclasses.field(default_factory=lambda: OutputConfig(dir="outputs/stage1"))
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)

    # The paper's Table 3 ablation, one preset per variant.
    PRESETS = {
        # LAPA's own latent action model (docs/method.md): no split, NSVQ on the difference of the
        # downsampled frame tokens, LAPA's code-replacement schedule, no token positions in the decoder.
        "lapa": {
            "model": {
                "disentangle": False,
                "quantizer": "nsvq",
                "code_replacement": "lapa",
                "token_positions": False,
            },
            "loss": {"action": 0.0, "visual": 0.0},
        },
        "action": {"loss": {"action": 1.0, "visual": 0.0}},
        "action_visual_noinv": {"loss": {"action": 1.0, "visual": 1.0, "visual_positive": "second_view"}},
        "conla": {"loss": {"action": 1.0, "visual": 1.0, "visual_positive": "reverse"}},
    }

    def validate(self) -> None:
        micro = check_batch(self)
        if self.data.sampler == "class_aware" and micro % self.data.classes_per_batch:
            raise ValueError(
                f"data.classes_per_batch={self.data.classes_per_batch} must divide the micro-batch ({micro}) "
                "so every class gets the same number of pairs"
            )

    def micro_batch(self) -> int:
        return micro_batch(self)

    def accumulation(self) -> int:
        return self.optim.batch_size // (self.micro_batch() * self.scaling.num_workers)

    def seeds(self) -> dict[str, int]:
        """The three seeds of a run: the data-side draws, the model's initialisation, the batch order
        (``model.seed`` and ``data.sampler_seed`` default to ``data.seed``)."""
        data = self.data.seed
        model = data if self.model.seed is None else self.model.seed
        sampler = data if self.data.sampler_seed is None else self.data.sampler_seed
        return {"data": data, "model": model, "sampler": sampler}


# ----------------------------------------------------------------------------- conla label-latents


@dataclasses.dataclass
class LatentDataConfig(Section):
    dir: str = ""  # a `conla prepare` output folder


@dataclasses.dataclass
class InferenceConfig(Section):
    batch_size: int = 64
    workers: int = 1  # actors, each holding one copy of the model
    cpus_per_worker: float = 1.0
    use_gpu: bool = False

    def validate(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {self.batch_size}")
        if self.workers < 1:
            raise ValueError(f"workers: must be >= 1, got {self.workers}")


@dataclasses.dataclass
class LabelLatentsConfig(Section):
    data: LatentDataConfig = dataclasses.field(default_factory=LatentDataConfig)
    init: InitConfig = dataclasses.field(default_factory=InitConfig)  # init.from: the stage-1 export
    inference: InferenceConfig = dataclasses.field(default_factory=InferenceConfig)
    output: OutputConfig = dataclasses.field(default_factory=lambda: OutputConfig(dir="outputs/latents"))
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)


# ----------------------------------------------------------------------------- shared by the trainers


def micro_batch(cfg) -> int:
    """Per-worker micro-batch of a config with ``optim`` and ``scaling`` sections."""
    return cfg.optim.micro_batch_size or cfg.optim.batch_size // cfg.scaling.num_workers


def check_batch(cfg) -> int:
    """The micro-batch, or a ValueError when DeepSpeed would reject the batch / world-size split."""
    world = cfg.scaling.num_workers
    micro = micro_batch(cfg)
    if micro < 1 or cfg.optim.batch_size % (micro * world):
        raise ValueError(
            f"optim.batch_size={cfg.optim.batch_size} must be a multiple of micro_batch_size x num_workers "
            f"({micro} x {world}); DeepSpeed requires train_batch_size = micro x accumulation x world size"
        )
    return micro
