"""Typed configs of ``conla stage2`` (latent action pretraining) and ``conla stage3`` (action finetuning)."""

from __future__ import annotations

import dataclasses
from typing import Literal

from conla.config import InitConfig, OutputConfig, RayConfig, Section, TrackingConfig
from conla.models.policy import PRESETS as VLM_PRESETS
from conla.models.policy import PROMPT, check_decoding
from conla.train.config import (
    CheckpointConfig,
    DeepSpeedConfig,
    OptimConfig,
    ScalingConfig,
    check_batch,
    check_print_every,
    micro_batch,
)


@dataclasses.dataclass
class PolicyModelConfig(Section):
    # A preset names the random VLM's shape (conla.models.policy.vlm_config), which no key of this
    # section holds, so it sets no key here: the loader checks the name, ConLAPolicy.build reads it.
    PRESETS = {name: {} for name in VLM_PRESETS}

    # debug: a tiny random LLaVA over the file-free ByT5 tokenizer; llava-7b: the LLaVA-1.5-7B shape.
    preset: Literal["debug", "llava-7b"] = "debug"
    # A local Hugging Face LLaVA checkpoint folder (config.json + weights [+ tokenizer]); it replaces
    # the random init of ``preset``. Nothing is downloaded.
    pretrained: str | None = None
    image_size: int | None = None  # the vision tower's input size (None: the preset's, 64 / 336)
    prompt: str = PROMPT
    max_prompt_tokens: int = 64
    freeze_vision: bool = True
    seed: int = 0  # the random init (identical on every worker)

    def validate(self) -> None:
        if "{instruction}" not in self.prompt:
            raise ValueError("prompt: must contain {instruction}, where the task's instruction goes")
        if self.max_prompt_tokens < 1:
            raise ValueError(f"max_prompt_tokens: must be >= 1, got {self.max_prompt_tokens}")


@dataclasses.dataclass
class PolicyConfig(Section):
    # autoregressive: LAPA's decoding, each head token embedded and fed back (teacher forcing in
    # training, greedy with the KV cache at inference). parallel: the K slots read in one pass (cheaper,
    # but token k cannot see the value of token k-1). Stage 3 from a stage-2 export keeps this value,
    # not the export's.
    decoding: Literal["autoregressive", "parallel"] = "autoregressive"

    def validate(self) -> None:
        check_decoding(self.decoding)  # for a config built in code (the loader checks the Literal)


@dataclasses.dataclass
class PolicyDataConfig(Section):
    # stage 2: a `conla label-latents` output (its latents/); stage 3: a `conla prepare` output of a
    # dataset with robot actions (Bridge raw layout).
    dir: str = ""
    val_fraction: float = 0.0  # clips held out for evaluation, chosen by a hash of the clip id
    seed: int = 0
    buffer_size: int = 4096  # rows a worker holds in memory (smaller shards are read once)
    # Training frames moved by up to this many pixels of the vision tower's input, each frame its own
    # offset at each step (edge-padded random crop, as the behaviour-cloning reference trains); 0: off.
    # Our addition: the paper does not say it augments.
    shift: int = 0

    def validate(self) -> None:
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction: must be in [0, 1), got {self.val_fraction}")
        if self.shift < 0:
            raise ValueError(f"shift: pixels, must be >= 0 (0: off), got {self.shift}")


@dataclasses.dataclass
class ActionBinsConfig(Section):
    bins: int = 256  # per continuous dimension
    method: Literal["quantile", "uniform"] = "quantile"
    gripper_threshold: float = 0.5  # the gripper (last dimension) is 1 above this, else 0

    def validate(self) -> None:
        if self.bins < 2:
            raise ValueError(f"bins: must be >= 2, got {self.bins}")


@dataclasses.dataclass
class PolicyLogConfig(Section):
    every: int = 10  # metrics every N steps
    # A progress line every N steps when the output is not a terminal (a multiple of `every`; 0: at
    # every logging step). On a terminal rank 0 shows a progress bar instead.
    print_every: int = 0

    def validate(self) -> None:
        if self.every < 1:
            raise ValueError(f"every: must be >= 1, got {self.every}")
        check_print_every(self.every, self.print_every)


@dataclasses.dataclass
class EvalConfig(Section):
    enabled: bool = True  # after training: token accuracy (and action L1) of the export on held-out clips
    batch_size: int = 32
    max_rows: int = 2048


def _policy_optim() -> OptimConfig:
    # LAPA's latent pretraining: lr 2e-5, global batch 256 (70k steps on 8 H100 at paper scale).
    return OptimConfig(
        steps=70_000, batch_size=256, lr=2e-5, weight_decay=0.0, betas=[0.9, 0.95], grad_clip=1.0
    )


@dataclasses.dataclass
class Stage2Config(Section):
    model: PolicyModelConfig = dataclasses.field(default_factory=PolicyModelConfig)
    policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)
    optim: OptimConfig = dataclasses.field(default_factory=_policy_optim)
    data: PolicyDataConfig = dataclasses.field(default_factory=PolicyDataConfig)
    deepspeed: DeepSpeedConfig = dataclasses.field(default_factory=lambda: DeepSpeedConfig(zero_stage=3))
    scaling: ScalingConfig = dataclasses.field(default_factory=ScalingConfig)
    checkpoint: CheckpointConfig = dataclasses.field(default_factory=CheckpointConfig)
    log: PolicyLogConfig = dataclasses.field(default_factory=PolicyLogConfig)
    init: InitConfig = dataclasses.field(default_factory=InitConfig)  # a policy export to continue from
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)
    output: OutputConfig = dataclasses.field(default_factory=lambda: OutputConfig(dir="outputs/stage2"))
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)

    STAGE = 2

    def validate(self) -> None:
        check_batch(self)

    def micro_batch(self) -> int:
        return micro_batch(self)


@dataclasses.dataclass
class Stage3Config(Stage2Config):
    # init.from: a stage-2 export (latent-pretrained), or null for the paper's SCRATCH baseline.
    actions: ActionBinsConfig = dataclasses.field(default_factory=ActionBinsConfig)
    data: PolicyDataConfig = dataclasses.field(default_factory=lambda: PolicyDataConfig(val_fraction=0.2))
    output: OutputConfig = dataclasses.field(default_factory=lambda: OutputConfig(dir="outputs/stage3"))

    STAGE = 3
