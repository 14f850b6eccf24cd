"""``conla simulate``: a stage-3 export in closed loop in ManiSkill3, episodes in parallel as Ray actors.

Before any work (``check``): the export is a stage-3 policy, the simulator is installed, Vulkan is
set (conla/sim/vulkan.py), every task exists and its asset packs are present (else the error names
them and how to fetch them: no download prompt is ever reached). Then ``actors.num_actors`` actors
(one env and one policy each) take the episodes one at a time: episode i of a task resets with
``seed + i``, so every policy meets the same scenes. Outputs in ``output.dir``:

- ``results.csv`` / ``results.md``: per task, the episodes, success rate (at the last step, as
  SimplerEnv counts), success at any step, grasp and move rates (where the task reports them: the
  Bridge tasks' ``is_src_obj_grasped`` and ``src_on_target``, PickCube's ``is_grasped`` and
  ``is_obj_placed``), mean steps, failed episodes;
- ``episodes.csv``: one row per episode (an episode that raised is a row with its error);
- ``videos/<task>_ep<i>.mp4``: the first ``videos`` episodes of each task.

MLflow: the rates as ``<task>/success_rate`` etc., the tables and the videos as artifacts.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from conla.config import ConfigError, UserError
from conla.job import Job, JobContext, run_job
from conla.sim.config import SimulateConfig
from conla.tracking import Run

RATE_KEYS = ("success", "success_once", "grasp", "move")
EPISODE_FIELDS = (
    "task",
    "episode",
    "seed",
    "steps",
    "success",
    "success_once",
    "grasp",
    "move",
    "instruction",
    "seconds",
    "error",
)


@dataclasses.dataclass
class SimulateResult:
    tasks: list[dict[str, Any]]
    episodes: list[dict[str, Any]]
    out: Path

    def describe(self) -> str:
        lines = [f"closed-loop results in {self.out}/results.md:"]
        for t in self.tasks:
            rates = ", ".join(
                f"{k} {t[k + '_rate']:.2f}" for k in RATE_KEYS if t.get(k + "_rate") is not None
            )
            failed = f", {t['failed']} failed" if t["failed"] else ""
            lines.append(f"  {t['task']}: {t['episodes']} episodes, {rates}{failed}")
        return "\n".join(lines)


def check_simulate(cfg: SimulateConfig) -> dict[str, Any]:
    from conla.models.bc import BC_WEIGHTS, is_bc_export
    from conla.models.policy_export import check_action_export
    from conla.sim.envs import check_tasks

    if cfg.init.from_ and is_bc_export(
        cfg.init.from_
    ):  # the behaviour-cloning reference (conla/models/bc.py)
        folder = Path(cfg.init.from_).expanduser().resolve()
        if not (folder / BC_WEIGHTS).is_file():
            raise ConfigError(f"init.from: {folder} lacks {BC_WEIGHTS}; train the reference again")
    else:
        folder, _ = check_action_export(cfg.init.from_, "simulate")
    check_tasks(cfg)
    return {"export": str(folder)}


def simulate_body(ctx: JobContext) -> SimulateResult:
    import os

    import ray
    from ray.util import ActorPool

    from conla.sim.rollout import EpisodeRunner

    cfg: SimulateConfig = ctx.cfg
    out: Path = ctx.out
    jobs = [(task, i, cfg.seed + i, i < cfg.videos) for task in cfg.tasks for i in range(task.episodes)]
    env_vars = {k: os.environ[k] for k in ("VK_ICD_FILENAMES", "MS_ASSET_DIR") if os.environ.get(k)}
    Runner = ray.remote(EpisodeRunner).options(
        num_cpus=cfg.actors.cpus_per_actor,
        num_gpus=cfg.actors.gpus_per_actor,
        runtime_env={"env_vars": env_vars} if env_vars else None,
    )
    threads = max(1, int(cfg.actors.cpus_per_actor))
    actors = [
        Runner.remote(ctx.info["export"], cfg.env, cfg.device, threads, ctx.fetched)
        for _ in range(min(cfg.actors.num_actors, len(jobs)))
    ]
    pool = ActorPool(actors)
    rows, videos = [], []
    bar = _progress(len(jobs))
    try:
        for row, frames in pool.map_unordered(lambda a, job: a.run.remote(*job), jobs):
            rows.append(row)
            if frames:
                videos.append(_write_video(out / "videos", row, frames))
            bar.update(1)
            bar.set_postfix_str(
                f"{row['task']} ep{row['episode']}: {'success' if row['success'] else 'fail'}"
            )
    finally:
        bar.close()
        for actor in actors:
            ray.kill(actor)
    failed = [r for r in rows if r["error"]]
    if failed and len(failed) == len(rows):
        first = failed[0]
        raise UserError(
            f"every episode failed; the first ({first['task']} seed {first['seed']}): {first['error']}\n"
            f"{first.get('traceback', '')}"
        )
    rows.sort(key=lambda r: ([t.env_id for t in cfg.tasks].index(r["task"]), r["episode"]))
    tasks = [summarise(task.env_id, [r for r in rows if r["task"] == task.env_id]) for task in cfg.tasks]
    write_tables(out, tasks, rows)
    _log(ctx.run, tasks, out, videos)
    return SimulateResult(tasks, rows, out)


def summarise(task: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Rates over the episodes that ran (failed ones are counted apart)."""
    ran = [r for r in rows if not r["error"]]
    summary: dict[str, Any] = {"task": task, "episodes": len(ran), "failed": len(rows) - len(ran)}
    for key in RATE_KEYS:
        values = [r[key] for r in ran if r[key] is not None]
        summary[key + "_rate"] = float(np.mean(values)) if values and len(values) == len(ran) else None
    summary["mean_steps"] = float(np.mean([r["steps"] for r in ran])) if ran else 0.0
    return summary


def write_tables(out: Path, tasks: list[dict[str, Any]], rows: list[dict[str, Any]]) -> None:
    columns = ["task", "episodes", *(k + "_rate" for k in RATE_KEYS), "mean_steps", "failed"]
    with open(out / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows([{k: ("" if t[k] is None else t[k]) for k in columns} for t in tasks])
    with open(out / "episodes.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=EPISODE_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)

    def cell(value) -> str:
        if value is None:
            return "-"
        return f"{value:.2f}" if isinstance(value, float) else str(value)

    lines = [
        "| task | episodes | success | success (any step) | grasp | move | mean steps | failed |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    lines += ["| " + " | ".join(cell(t[c]) for c in columns) + " |" for t in tasks]
    (out / "results.md").write_text(
        "# Closed-loop results\n\nSuccess: the task's `success` at the last step; grasp / move: ever "
        "during the episode ('-': the task reports no such flag).\n\n" + "\n".join(lines) + "\n"
    )


def _write_video(folder: Path, row: dict[str, Any], frames: list[np.ndarray]) -> Path:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{row['task']}_ep{row['episode']}.mp4"
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (w, h))
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def _log(run: Run, tasks: list[dict[str, Any]], out: Path, videos: list[Path]) -> None:
    metrics = {}
    for t in tasks:
        for key in (*(k + "_rate" for k in RATE_KEYS), "mean_steps", "episodes", "failed"):
            if t[key] is not None:
                metrics[f"{t['task']}/{key}"] = float(t[key])
    ran = [t for t in tasks if t["success_rate"] is not None]
    if ran:
        metrics["success_rate_mean"] = float(np.mean([t["success_rate"] for t in ran]))
    run.log_metrics(metrics)
    for name in ("results.csv", "results.md", "episodes.csv"):
        run.log_artifact(out / name)
    for video in videos:
        run.log_artifact(video, "videos")
    run.log_dict(tasks, "results.json")


def _progress(total: int):
    from tqdm import tqdm

    return tqdm(total=total, desc="episodes", unit="ep")


SIMULATE = Job(
    name="simulate",
    config=SimulateConfig,
    check=check_simulate,
    body=simulate_body,
    help="closed-loop success rates of a stage-3 export in ManiSkill3 (seeded episodes on Ray actors)",
    outputs=("results.csv", "results.md", "episodes.csv", "videos"),
    holds="a simulation's results",
)


def run_simulate(cfg: SimulateConfig, parent: Run | None = None) -> SimulateResult:
    return run_job(SIMULATE, cfg, parent=parent)


__all__ = ["SIMULATE", "SimulateResult", "run_simulate"]
