"""``conla table1``: the paper's Table 1 in closed loop, at whatever scale the config gives.

For each stage-1 export named in ``stage1`` (e.g. ``lapa`` and ``conla``): label the human-video
pairs ``human_data`` with its latent actions, pretrain a policy on them (stage 2) and finetune it on
the robot demonstrations ``demos`` (stage 3). Next to them the same stage 3 from scratch (SCRATCH)
and a behaviour-cloning reference trained on the demonstrations alone (:mod:`conla.models.bc`).
Every policy is then run in closed loop on the same seeded episodes (``conla simulate``), and
``table1.md`` / ``table1.csv`` put the success rates beside the offline measures of the same
policies on the held-out demonstrations.

Each step writes ``<output.dir>/<step>/step.json`` when it ends; a rerun keeps the steps that have
one (``rerun: true`` does them all again), so an interrupted table resumes where it stopped.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from conla.config import (
    ConfigError,
    OutputConfig,
    RayConfig,
    Section,
    TrackingConfig,
    build,
    deep_merge,
    to_dict,
)
from conla.job import Job, JobContext, run_job
from conla.sim.config import SimulateConfig
from conla.train.policy_config import Stage2Config, Stage3Config

STEP_FILE = "step.json"
_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyz0123456789_-")


@dataclasses.dataclass
class BCSection(Section):
    """The behaviour-cloning reference (conla/train/bc.py); its held-out trajectories are stage 3's
    (the same ``stage3.data.val_fraction`` and ``stage3.data.seed``)."""

    enabled: bool = True
    steps: int = 3000
    batch_size: int = 64
    lr: float = 1.0e-3

    def validate(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError(
                f"steps, batch_size and lr must be positive, got {self.steps}, {self.batch_size}, {self.lr}"
            )


@dataclasses.dataclass
class Table1Config(Section):
    # name -> stage-1 export folder: each pretrains one policy on the latents it gives human_data.
    stage1: dict[str, str] = dataclasses.field(default_factory=dict)
    human_data: str | None = None  # a `conla prepare` folder of human video (stage 2's data, via its latents)
    demos: str | None = None  # a `conla prepare` folder of robot demonstrations with actions (stage 3, BC)
    scratch: bool = True  # also stage 3 from a random policy (the paper's SCRATCH)
    stage2: Stage2Config = dataclasses.field(default_factory=Stage2Config)
    stage3: Stage3Config = dataclasses.field(default_factory=Stage3Config)
    bc: BCSection = dataclasses.field(default_factory=BCSection)
    simulate: SimulateConfig = dataclasses.field(
        default_factory=SimulateConfig
    )  # init.from is set per policy
    rerun: bool = False  # redo the steps that a previous run of this table finished
    output: OutputConfig = dataclasses.field(default_factory=lambda: OutputConfig(dir="outputs/table1"))
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)

    def validate(self) -> None:
        for name in self.stage1:
            if not name or set(name) - _NAME_CHARS or name in ("scratch", "bc"):
                raise ValueError(
                    f"stage1: {name!r} must be a lowercase name of letters, digits, _ or - (not scratch or bc)"
                )
        if self.stage1 and not self.human_data:
            raise ValueError(
                "human_data: give the prepared human-video folder that stage 2 learns the latents of"
            )
        if not self.demos:
            raise ValueError(
                "demos: give the prepared robot demonstrations (conla sim-demos, then conla prepare)"
            )
        if not (self.stage1 or self.scratch or self.bc.enabled):
            raise ValueError("nothing to compare: give stage1 exports, or keep scratch or bc.enabled")

    def policies(self) -> list[str]:
        """The table's rows, in order."""
        return [*self.stage1, *(["scratch"] if self.scratch else []), *(["bc"] if self.bc.enabled else [])]

    def _job(self, cls, section, **sections: Any):
        data = deep_merge(to_dict(section), {**sections, "ray": to_dict(self.ray)})
        data["tracking"] = {**to_dict(self.tracking), "run_name": None}
        return build(cls, data)

    def latents_config(self, name: str):
        from conla.train.config import LabelLatentsConfig

        return build(
            LabelLatentsConfig,
            {
                "data": {"dir": self.human_data},
                "init": {"from": self.stage1[name]},
                "inference": {"batch_size": 32, "workers": 2, "cpus_per_worker": 0.5},
                "output": {"dir": str(Path(self.output.dir) / f"latents-{name}"), "overwrite": True},
                "tracking": {**to_dict(self.tracking), "run_name": None},
                "ray": to_dict(self.ray),
            },
        )

    def stage2_config(self, name: str) -> Stage2Config:
        out = Path(self.output.dir)
        return self._job(
            Stage2Config,
            self.stage2,
            data={"dir": str(out / f"latents-{name}")},
            output={"dir": str(out / f"stage2-{name}"), "overwrite": True},
        )

    def stage3_config(self, name: str) -> Stage3Config:
        out = Path(self.output.dir)
        init = None if name == "scratch" else str(out / f"stage2-{name}" / "export")
        return self._job(
            Stage3Config,
            self.stage3,
            data={"dir": self.demos},
            init={"from": init},
            output={"dir": str(out / f"stage3-{name}"), "overwrite": True},
        )

    def export_of(self, name: str) -> Path:
        out = Path(self.output.dir)
        return out / "bc" / "export" if name == "bc" else out / f"stage3-{name}" / "export"

    def simulate_config(self, name: str) -> SimulateConfig:
        out = Path(self.output.dir)
        return self._job(
            SimulateConfig,
            self.simulate,
            init={"from": str(self.export_of(name))},
            output={"dir": str(out / f"sim-{name}"), "overwrite": True},
        )


def check_table1(cfg: Table1Config) -> dict[str, Any]:
    """Every input folder and the simulator's tasks and assets, before any work."""
    from conla.data.tables import pairs_path
    from conla.models.io import ExportError, read_lam
    from conla.sim.envs import check_tasks

    for name, folder in cfg.stage1.items():
        try:
            read_lam(folder)
        except ExportError as err:
            raise ConfigError(f"stage1.{name}: {err}") from None
    for key in ("human_data", "demos"):
        folder = getattr(cfg, key)
        if folder:
            try:
                pairs_path(folder)
            except ConfigError as err:
                raise ConfigError(f"{key}: {str(err).removeprefix('data.dir: ')}") from None
    check_tasks(cfg.simulate)
    return {}


def table1_body(ctx: JobContext) -> dict[str, Any]:
    from conla.registry import JOBS
    from conla.train.bc import train_bc

    cfg: Table1Config = ctx.cfg
    out: Path = ctx.out
    echo = ctx.options.get("echo") or print
    steps: dict[str, dict[str, Any]] = {}

    def step(folder: str, work) -> dict[str, Any]:
        record = out / folder / STEP_FILE
        if record.is_file() and not cfg.rerun:
            echo(f"{folder}: done in an earlier run, kept ({record})")
            steps[folder] = json.loads(record.read_text())
            return steps[folder]
        started = time.perf_counter()
        result = work()
        result = {**result, "seconds": round(time.perf_counter() - started, 1)}
        record.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(json.dumps(result, indent=1, default=str))
        steps[folder] = result
        return result

    def job(name: str, job_cfg):
        result = run_job(JOBS[name], job_cfg, parent=ctx.run)
        echo(JOBS[name].describe(result))
        return result

    def stage3(name: str) -> dict[str, Any]:
        finetuned = job("stage3", cfg.stage3_config(name))
        return {"export": str(finetuned.export_dir), "evaluation": _offline(finetuned.evaluation)}

    for name in cfg.stage1:
        step(f"latents-{name}", lambda n=name: _plain(job("label-latents", cfg.latents_config(n))))
        step(f"stage2-{name}", lambda n=name: _stage2(job("stage2", cfg.stage2_config(n))))
        step(f"stage3-{name}", lambda n=name: stage3(n))
    if cfg.scratch:
        step("stage3-scratch", lambda: stage3("scratch"))
    if cfg.bc.enabled:
        step(
            "bc",
            lambda: {
                "export": str(cfg.export_of("bc")),
                "evaluation": train_bc(
                    cfg.demos,
                    cfg.export_of("bc"),
                    steps=cfg.bc.steps,
                    batch_size=cfg.bc.batch_size,
                    lr=cfg.bc.lr,
                    seed=cfg.stage3.data.seed,
                    val_fraction=cfg.stage3.data.val_fraction,
                    echo=echo,
                ),
            },
        )
    for name in cfg.policies():
        step(f"sim-{name}", lambda n=name: {"tasks": job("simulate", cfg.simulate_config(n)).tasks})
    rows = table_rows(cfg, steps)
    write_table(cfg, out, rows)
    ctx.run.log_artifact(out / "table1.md")
    ctx.run.log_artifact(out / "table1.csv")
    echo((out / "table1.md").read_text())
    return {"rows": rows, "out": str(out)}


def _plain(result: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in result.items() if isinstance(v, str | int | float | bool)}


def _offline(evaluation: dict[str, Any]) -> dict[str, Any]:
    """The evaluation's figures, without the per-row predictions."""
    return {
        split: {k: v for k, v in ev.items() if k not in ("predicted", "true")}
        for split, ev in evaluation.items()
    }


def _stage2(result) -> dict[str, Any]:
    return {"export": str(result.export_dir), "evaluation": _offline(result.evaluation)}


COLUMNS = (
    "policy",
    "pretrained on",
    "episodes",
    "success",
    "success at any step",
    "grasp",
    "move",
    "val action L1",
    "val L1 of the median",
    "val gripper accuracy",
    "val token accuracy",
    "train token accuracy",
    "stage-2 val token accuracy",
)


def table_rows(cfg: Table1Config, steps: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for name in cfg.policies():
        trained = steps["bc" if name == "bc" else f"stage3-{name}"]["evaluation"]
        val, train = trained.get("val", {}), trained.get("train", {})
        pre = steps.get(f"stage2-{name}", {}).get("evaluation", {}).get("val", {})
        for task in steps[f"sim-{name}"]["tasks"]:
            rows.append(
                {
                    "policy": name,
                    "pretrained on": (
                        f"{name} latents of {cfg.human_data}"
                        if name in cfg.stage1
                        else "nothing (no language, no pretraining)"
                        if name == "bc"
                        else "nothing"
                    ),
                    "task": task["task"],
                    "episodes": task["episodes"],
                    "success": task.get("success_rate"),
                    "success at any step": task.get("success_once_rate"),
                    "grasp": task.get("grasp_rate"),
                    "move": task.get("move_rate"),
                    "val action L1": val.get("l1"),
                    "val L1 of the median": val.get("l1_median"),
                    "val gripper accuracy": val.get("gripper_accuracy"),
                    "val token accuracy": val.get("token_accuracy"),
                    "train token accuracy": train.get("token_accuracy"),
                    "stage-2 val token accuracy": pre.get("token_accuracy"),
                }
            )
    return rows


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}" if abs(value) >= 0.01 or value == 0 else f"{value:.4f}"
    return str(value)


def write_table(cfg: Table1Config, out: Path, rows: list[dict[str, Any]]) -> None:
    with open(out / "table1.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["task", *COLUMNS])
        writer.writeheader()
        writer.writerows(rows)
    tasks = sorted({r["task"] for r in rows})
    s3 = cfg.stage3
    lines = [
        f"# Table 1 in closed loop: {', '.join(tasks)}",
        "",
        f"Stage 3: {s3.optim.steps} steps of batch {s3.optim.batch_size} on {cfg.demos} "
        f"(held out: {s3.data.val_fraction:.0%} of the trajectories, data.seed {s3.data.seed}); stage 2: "
        f"{cfg.stage2.optim.steps} steps of batch {cfg.stage2.optim.batch_size}; BC reference: "
        f"{cfg.bc.steps} steps of batch {cfg.bc.batch_size}. Episodes: seeds {cfg.simulate.seed} to "
        f"{cfg.simulate.seed + max(t.episodes for t in cfg.simulate.tasks) - 1}, the same for every policy.",
        "",
        "| " + " | ".join(c for c in COLUMNS if c != "pretrained on") + " |",
        "|" + "---|" * (len(COLUMNS) - 1),
    ]
    for r in rows:
        lines.append("| " + " | ".join(_cell(r[c]) for c in COLUMNS if c != "pretrained on") + " |")
    lines += ["", *(f"- `{r['policy']}`: pretrained on {r['pretrained on']}" for r in rows), ""]
    (out / "table1.md").write_text("\n".join(lines))


TABLE1 = Job(
    name="table1",
    config=Table1Config,
    check=check_table1,
    body=table1_body,
    help="the paper's Table 1 in closed loop: latent-pretrained, SCRATCH and BC policies in the simulator",
    ray=False,  # each step starts or joins Ray itself
    describe=lambda results: "",  # every step printed its own summary, and the table at the end
)
