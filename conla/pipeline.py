"""``conla pipeline``: every stage in order. Its defaults are the local pipeline: generate the
synthetic sample data, prepare both of its layouts (SSv2 and Bridge), train the debug latent action
model on one of them, write its latent-action quality report (``conla evaluate``), label its pairs
with latent action tokens, pretrain the debug policy on those
tokens (stage 2), and finetune it on robot actions (stage 3) next to the same policy finetuned from
scratch (the paper's Table 1 comparison, offline). Stage 3 uses the real Bridge sample when it is
present (``real_bridge.dir``), else the sample's Bridge layout. Everything runs under one parent
MLflow run with a child run per stage, and the comparison is written to ``table1.md``."""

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
    to_dict,
)
from conla.data.config import DatasetConfig, DecodeConfig, LabelingConfig, PairsConfig, PrepareConfig
from conla.job import Job, JobContext, run_job
from conla.train.config import Stage1Config
from conla.train.policy_config import Stage2Config, Stage3Config

STAGES = ("prepare", "stage1", "evaluate", "label-latents", "stage2", "stage3")
StageName = Literal["prepare", "stage1", "evaluate", "label-latents", "stage2", "stage3"]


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
            "log": {"every": 10, "print_every": 50, "images_every": 100},
        },
    )


def _policy_stage(cls, steps: int):
    """Stages 2 and 3 of the local pipeline: the debug policy, ZeRO-3 on 2 CPU workers."""
    return build(
        cls,
        {
            "model": {"preset": "debug"},
            "optim": {"steps": steps, "batch_size": 16, "lr": 1e-3, "weight_decay": 0.0},
            "data": {"val_fraction": 0.2},
            "scaling": {"num_workers": 2, "cpus_per_worker": 0.5},
            "checkpoint": {"every": steps},
            "log": {"every": 10, "print_every": 50},
        },
    )


@dataclasses.dataclass
class RealBridgeConfig(Section):
    """The real Bridge trajectories stage 3 finetunes on when they are present (a missing folder is
    skipped with a note, so the pipeline runs anywhere); every frame and its action become a row."""

    dir: str | None = None  # the Bridge raw layout, e.g. ../shared/data/bridge/raw_sample
    interval: int = 1  # one row per (frame, action) step
    per_clip: int = 16

    def present(self) -> bool:
        return bool(self.dir) and Path(self.dir).is_dir()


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
    stages: list[StageName] = dataclasses.field(default_factory=lambda: list(STAGES))
    # Stage 1 trains on this prepared layout, as this Table 3 variant (lapa, action, action_visual_noinv, conla).
    stage1_data: Literal["ssv2", "bridge"] = "ssv2"
    stage1_variant: Literal["lapa", "action", "action_visual_noinv", "conla"] = "conla"
    stage1: Stage1Config = dataclasses.field(default_factory=local_stage1)
    stage2: Stage2Config = dataclasses.field(default_factory=lambda: _policy_stage(Stage2Config, 60))
    stage3: Stage3Config = dataclasses.field(default_factory=lambda: _policy_stage(Stage3Config, 300))
    real_bridge: RealBridgeConfig = dataclasses.field(default_factory=RealBridgeConfig)
    # Stage 3 also from scratch (init.from=null, the same budget and seed): the Table 1 comparison.
    compare_scratch: bool = True
    pairs: PairsConfig = dataclasses.field(default_factory=lambda: PairsConfig(size=64, per_clip=2))
    decode: DecodeConfig = dataclasses.field(default_factory=DecodeConfig)
    labeling: LabelingConfig = dataclasses.field(default_factory=lambda: LabelingConfig(min_class_count=2))
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)

    def validate(self) -> None:
        if not self.datasets:
            raise ValueError("datasets: list at least one of ssv2, bridge")
        for stage, needs in (
            ("evaluate", "stage1"),
            ("label-latents", "stage1"),
            ("stage2", "label-latents"),
            ("stage3", "stage2"),
        ):
            if stage in self.stages and needs not in self.stages:
                raise ValueError(f"stages: {stage} needs {needs} (its output) in the same run")
        if "stage3" in self.stages and "bridge" not in self.datasets and not self.real_bridge.present():
            raise ValueError(
                "stages: stage3 needs robot actions: keep 'bridge' in datasets or set real_bridge.dir"
            )
        if "stage1" in self.stages and self.stage1_data not in self.datasets:
            raise ValueError(
                f"stage1_data: {self.stage1_data!r} is not among the prepared datasets {self.datasets}"
            )
        if self.stage1.model.image_size != self.pairs.size:
            raise ValueError(
                f"pairs.size ({self.pairs.size}) must equal the stage-1 model's image size ({self.stage1.model.image_size})"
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

    def policy_config(self, stage: int, init: str | None = None, name: str | None = None):
        """Stage 2 on the latent labels, or stage 3 on the Bridge data (real when present)."""
        out = Path(self.output.dir)
        if stage == 2:
            cls, section, data, folder = Stage2Config, self.stage2, out / "latents", "stage2"
        else:
            data = out / "prepare" / ("bridge-real" if self.real_bridge.present() else "bridge")
            cls, section, folder = Stage3Config, self.stage3, name or "stage3"
        return build(
            cls,
            deep_merge(
                to_dict(section),
                {
                    "data": {"dir": str(data)},
                    "init": {"from": init},
                    "output": {"dir": str(out / folder), "overwrite": True},
                    "tracking": {**to_dict(self.tracking), "run_name": None},
                    "ray": to_dict(self.ray),
                },
            ),
        )

    def real_bridge_config(self) -> PrepareConfig:
        """The prepare job of the real Bridge sample: every step a row."""
        prep = self.prepare_config("bridge")
        return dataclasses.replace(
            prep,
            dataset=DatasetConfig(
                format="bridge", root=str(Path(self.real_bridge.dir).resolve()), name="bridge-real"
            ),
            pairs=dataclasses.replace(
                self.pairs, interval=self.real_bridge.interval, per_clip=self.real_bridge.per_clip
            ),
            output=OutputConfig(dir=str(Path(self.output.dir) / "prepare" / "bridge-real"), overwrite=True),
        )

    def evaluate_config(self):
        """The latent-action quality report of the stage-1 export on its own training data."""
        from conla.eval.config import EvaluateConfig

        out = Path(self.output.dir)
        return build(
            EvaluateConfig,
            {
                "data": {"dir": str(out / "prepare" / self.stage1_data)},
                "init": {"from": str(out / "stage1" / "export")},
                "device": "cpu",
                "output": {"dir": str(out / "evaluate"), "overwrite": True},
                "tracking": {**to_dict(self.tracking), "run_name": None},
            },
        )

    def label_latents_config(self):
        """Latent labeling of the stage-1 data with the stage-1 export."""
        from conla.train.config import LabelLatentsConfig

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


def check_pipeline(cfg: PipelineConfig) -> dict[str, Any]:
    """Every stage's config, built (and so validated) before any work."""
    return {
        "prepare": {name: cfg.prepare_config(name) for name in cfg.datasets},
        "stage1": cfg.stage1_config() if "stage1" in cfg.stages else None,
    }


def pipeline_body(ctx: JobContext) -> dict[str, Any]:
    from conla.data.sample import generate_sample
    from conla.registry import JOBS

    cfg, out, run = ctx.cfg, ctx.out, ctx.run
    echo = ctx.options.get("echo") or print
    results: dict[str, Any] = {}
    if cfg.sample.enabled:
        info = generate_sample(
            cfg.sample_dir(),
            clips=cfg.sample.clips,
            seed=cfg.sample.seed,
            corrupt=cfg.sample.corrupt,
            manifest=False,  # the pipeline prepares the SSv2 and Bridge layouts only
        )
        echo(
            f"sample data ({cfg.sample.clips} clips per layout, seed {cfg.sample.seed}) -> {cfg.sample_dir()}"
        )
        results["sample"] = {k: v for k, v in info.items() if isinstance(v, str | int | float)}
    if "stage3" in cfg.stages and not cfg.real_bridge.present():
        where = cfg.real_bridge.dir or "real_bridge.dir (not set)"
        echo(f"real Bridge sample not found at {where}: stage 3 finetunes on the sample's Bridge layout")

    def stage(name: str, stage_cfg):
        result = run_job(JOBS[name], stage_cfg, parent=run)
        echo(JOBS[name].describe(result))
        return result

    if "prepare" in cfg.stages:
        for name, stage_cfg in ctx.info["prepare"].items():
            result = stage("prepare", stage_cfg)
            results[f"prepare/{name}"] = {"output_dir": str(result.output_dir), **result.summary}
    if ctx.info["stage1"] is not None:
        trained = stage("stage1", ctx.info["stage1"])
        results["stage1"] = {"export": str(trained.export_dir), "step": trained.step, **trained.metrics}
    if "evaluate" in cfg.stages:
        evaluated = stage("evaluate", cfg.evaluate_config())
        results["evaluate"] = {"output_dir": str(evaluated.output_dir), "metrics": evaluated.metrics}
    if "label-latents" in cfg.stages:
        labeled = stage("label-latents", cfg.label_latents_config())
        results["label-latents"] = {k: v for k, v in labeled.items() if k != "run"}
    if "stage2" in cfg.stages:
        pretrained = stage("stage2", cfg.policy_config(2))
        results["stage2"] = {"export": str(pretrained.export_dir), **pretrained.evaluation}
    if "stage3" in cfg.stages:
        results.update(_stage3(cfg, out, stage, run, echo))
    from conla.train.rank0 import format_duration

    took = format_duration(time.perf_counter() - ctx.started)
    echo(f"pipeline finished in {took} -> {out}\n  {run.describe()}")
    if run.enabled:
        echo("  every stage's run above is a child of this one")
    return results


PIPELINE = Job(
    name="pipeline",
    config=PipelineConfig,
    check=check_pipeline,
    body=pipeline_body,
    help="every stage in order; the default needs no data",
    ray=False,  # each stage starts or joins Ray itself
    needs_config=False,
    describe=lambda results: "",  # every stage printed its own summary as it ended
)


def run_pipeline(cfg: PipelineConfig, echo=print) -> dict[str, Any]:
    """Every stage in order under one parent MLflow run; ``echo`` gets each stage's summary."""
    return run_job(PIPELINE, cfg, echo=echo)


def _stage3(cfg: PipelineConfig, out: Path, stage, run, echo) -> dict[str, Any]:
    """Stage 3 from the stage-2 export and, with ``compare_scratch``, from scratch; then table1.md."""
    results: dict[str, Any] = {}
    if cfg.real_bridge.present():
        prepared = stage("prepare", cfg.real_bridge_config())
        results["prepare/bridge-real"] = {"output_dir": str(prepared.output_dir), **prepared.summary}
    runs = {"latent-pretrained": cfg.policy_config(3, init=str(out / "stage2" / "export"))}
    if cfg.compare_scratch:
        runs["scratch"] = cfg.policy_config(3, init=None, name="stage3-scratch")
    rows = {}
    for label, stage_cfg in runs.items():
        finetuned = stage("stage3", stage_cfg)
        results["stage3" if label == "latent-pretrained" else "stage3-scratch"] = {
            "export": str(finetuned.export_dir),
            **{
                k: {m: v for m, v in ev.items() if m not in ("predicted", "true")}
                for k, ev in finetuned.evaluation.items()
            },
        }
        rows[label] = finetuned.evaluation
    if rows and all("val" in ev for ev in rows.values()):
        table = table1_markdown(rows, cfg)
        (out / "table1.md").write_text(table)
        run.log_artifact(out / "table1.md")
        echo(table)
    return results


def table1_markdown(rows: dict[str, dict[str, Any]], cfg: PipelineConfig) -> str:
    """The offline proxy of the paper's Table 1: held-out action tokens and L1, per initialisation."""
    source = (
        f"real Bridge sample ({cfg.real_bridge.dir})"
        if cfg.real_bridge.present()
        else "the sample's Bridge layout"
    )
    any_val = next(iter(rows.values()))["val"]
    lines = [
        f"# Stage 3 on {source}: latent-pretrained vs from scratch",
        "",
        f"Held-out clips: {any_val['clips']} ({any_val['rows']} frames), split by trajectory; "
        f"{cfg.stage3.optim.steps} steps, batch {cfg.stage3.optim.batch_size}, seed {cfg.stage3.model.seed}, debug policy.",
        "",
        "| init | val token accuracy | val action L1 | val gripper accuracy | train token accuracy |",
        "|---|---|---|---|---|",
    ]
    for label, ev in rows.items():
        v, t = ev["val"], ev["train"]
        lines.append(
            f"| {label} | {v['token_accuracy']:.3f} | {v['l1']:.4f} | {v['gripper_accuracy']:.3f} | {t['token_accuracy']:.3f} |"
        )
    lines += [
        "",
        f"References on the same held-out frames: predicting the training median action gives L1 {any_val['l1_median']:.4f}; "
        f"the 256 bins alone (true action encoded and decoded) give L1 {any_val['l1_floor']:.4f}.",
        "",
    ]
    return "\n".join(lines)
