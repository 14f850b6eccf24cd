"""``conla pipeline``: every stage in order. Its defaults are the local pipeline: generate the
synthetic sample data, prepare both of its layouts (SSv2 and Bridge), train the debug latent action
model on one of them, label its pairs with latent action tokens, and report where everything went,
under one parent MLflow run with a child run per stage."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Literal

from conla.config import (
    OutputConfig,
    RayConfig,
    Section,
    TrackingConfig,
    build,
    deep_merge,
    save_config,
    to_dict,
)
from conla.data.config import DatasetConfig, DecodeConfig, LabelingConfig, PairsConfig, PrepareConfig
from conla.tracking import start_run
from conla.train.config import Stage1Config

STAGES = ("prepare", "stage1", "label-latents")


def local_stage1() -> Stage1Config:
    """Stage 1 of the local pipeline: the debug LAM, a few hundred steps, 2 CPU workers."""
    return build(
        Stage1Config,
        {
            "model": {"preset": "debug"},
            "loss": {"warmup_steps": 100},
            "optim": {"steps": 300, "batch_size": 16, "lr": 3e-4},
            "data": {"sampler": "class_aware", "classes_per_batch": 4},
            "scaling": {"num_workers": 2, "cpus_per_worker": 0.5},
            "checkpoint": {"every": 100},
            "log": {"every": 10, "images_every": 100},
        },
    )


@dataclasses.dataclass
class SampleConfig(Section):
    enabled: bool = True  # False: use an existing sample in ``dir``
    dir: str | None = None  # default: <output.dir>/sample
    clips: int = 24  # per dataset layout
    seed: int = 0
    corrupt: int = 5  # intentionally bad entries, so the run shows what rejects look like

    def validate(self) -> None:
        if self.clips < 1:
            raise ValueError(f"clips: must be >= 1, got {self.clips}")
        if self.corrupt < 0:
            raise ValueError(f"corrupt: must be >= 0, got {self.corrupt}")


@dataclasses.dataclass
class PipelineConfig(Section):
    output: OutputConfig = dataclasses.field(default_factory=lambda: OutputConfig(dir="outputs/pipeline"))
    sample: SampleConfig = dataclasses.field(default_factory=SampleConfig)
    datasets: list[Literal["ssv2", "bridge"]] = dataclasses.field(default_factory=lambda: ["ssv2", "bridge"])
    stages: list[Literal["prepare", "stage1", "label-latents"]] = dataclasses.field(
        default_factory=lambda: list(STAGES)
    )
    # Stage 1 trains on this prepared layout, as this Table 3 variant (lapa, action, action_visual_noinv, conla).
    stage1_data: Literal["ssv2", "bridge"] = "ssv2"
    stage1_variant: Literal["lapa", "action", "action_visual_noinv", "conla"] = "conla"
    stage1: Stage1Config = dataclasses.field(default_factory=local_stage1)
    pairs: PairsConfig = dataclasses.field(default_factory=lambda: PairsConfig(size=64, per_clip=2))
    decode: DecodeConfig = dataclasses.field(default_factory=DecodeConfig)
    labeling: LabelingConfig = dataclasses.field(default_factory=lambda: LabelingConfig(min_class_count=2))
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)

    def validate(self) -> None:
        if not self.datasets:
            raise ValueError("datasets: list at least one of ssv2, bridge")
        if "label-latents" in self.stages and "stage1" not in self.stages:
            raise ValueError("stages: label-latents needs stage1 (its export) in the same run")
        if "stage1" in self.stages and self.stage1_data not in self.datasets:
            raise ValueError(
                f"stage1_data: {self.stage1_data!r} is not among the prepared datasets {self.datasets}"
            )
        if self.stage1.model.build().image_size != self.pairs.size:
            raise ValueError(
                f"pairs.size ({self.pairs.size}) must equal the stage-1 model's image size ({self.stage1.model.build().image_size})"
            )

    def sample_dir(self) -> Path:
        return Path(self.sample.dir or Path(self.output.dir) / "sample").resolve()

    def prepare_config(self, dataset: str) -> PrepareConfig:
        """The prepare job for one layout of the sample, sharing this config's sections."""
        from conla.data.sample import dataset_section

        ds = DatasetConfig(**dataset_section(self.sample_dir(), dataset), name=f"sample-{dataset}")
        out = OutputConfig(dir=str(Path(self.output.dir) / "prepare" / dataset), overwrite=True)
        tracking = dataclasses.replace(self.tracking, run_name=None)
        return PrepareConfig(
            dataset=ds,
            pairs=self.pairs,
            decode=self.decode,
            labeling=self.labeling,
            output=out,
            tracking=tracking,
            ray=self.ray,
        )

    def stage1_config(self) -> Stage1Config:
        """The stage-1 job on the prepared sample, with the variant's preset applied."""
        data = deep_merge(to_dict(self.stage1), Stage1Config.PRESETS[self.stage1_variant])
        data = deep_merge(
            data,
            {
                "data": {"dir": str(Path(self.output.dir) / "prepare" / self.stage1_data)},
                "output": {"dir": str(Path(self.output.dir) / "stage1"), "overwrite": True},
                "tracking": {**to_dict(self.tracking), "run_name": None},
                "ray": to_dict(self.ray),
            },
        )
        return build(Stage1Config, data)

    def label_latents_config(self):
        """Latent labeling of the stage-1 data with the stage-1 export."""
        from conla.data.latents import LabelLatentsConfig

        out = Path(self.output.dir)
        return build(
            LabelLatentsConfig,
            {
                "data": {"dir": str(out / "prepare" / self.stage1_data)},
                "init": {"from": str(out / "stage1" / "export")},
                "inference": {"batch_size": 32, "workers": 2, "cpus_per_worker": 0.5},
                "output": {"dir": str(out / "latents"), "overwrite": True},
                "tracking": {**to_dict(self.tracking), "run_name": None},
                "ray": to_dict(self.ray),
            },
        )


def run_pipeline(cfg: PipelineConfig, echo=print) -> dict[str, Any]:
    from conla.data.prepare import prepare
    from conla.data.sample import generate_sample

    t0 = time.perf_counter()
    out = Path(cfg.output.dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.yaml")
    stage_configs = {name: cfg.prepare_config(name) for name in cfg.datasets}  # validates before any work
    results: dict[str, Any] = {}
    if cfg.sample.enabled:
        info = generate_sample(
            cfg.sample_dir(), clips=cfg.sample.clips, seed=cfg.sample.seed, corrupt=cfg.sample.corrupt
        )
        echo(
            f"sample data ({cfg.sample.clips} clips per layout, seed {cfg.sample.seed}) -> {cfg.sample_dir()}"
        )
        results["sample"] = {k: v for k, v in info.items() if isinstance(v, str | int | float)}
    stage1_cfg = cfg.stage1_config() if "stage1" in cfg.stages else None
    with start_run(cfg.tracking, "pipeline", cfg, f"pipeline-{out.name}") as run:
        if "prepare" in cfg.stages:
            for name, stage_cfg in stage_configs.items():
                result = prepare(stage_cfg, parent=run)
                echo(result.describe())
                results[f"prepare/{name}"] = {"output_dir": str(result.output_dir), **result.summary}
        if stage1_cfg is not None:
            from conla.train.stage1 import run_stage1

            trained = run_stage1(stage1_cfg, parent=run)
            echo(trained.describe())
            results["stage1"] = {"export": str(trained.export_dir), "step": trained.step, **trained.metrics}
        if "label-latents" in cfg.stages:
            from conla.data.latents import describe, label_latents

            labeled = label_latents(cfg.label_latents_config(), parent=run)
            echo(describe(labeled))
            results["label-latents"] = {k: v for k, v in labeled.items() if k != "run"}
        run.log_metrics({"seconds_total": time.perf_counter() - t0})
        echo(run.describe())
    return results
