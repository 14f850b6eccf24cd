"""``conla sim-demos``: successful demonstrations of a ManiSkill3 task, in the BridgeData V2 raw layout
that ``conla prepare`` (``dataset.format: bridge``) reads, so prepare and stage 3 take them as they
take Bridge trajectories::

    <output.dir>/raw/<scene>/<task>/<date>/raw/traj_group0/traj<N>/
        images0/im_<t>.jpg   lang.txt   policy_out.pkl   obs_dict.pkl   agent_data.pkl

The waypoints are those of ManiSkill3's motion-planning solutions, followed by screw motions in the
policy's own action space (:mod:`conla.sim.solutions` says why mplib's planner is not used). Every
step records the camera frame and the 7-D Bridge action that was commanded (through
:func:`conla.sim.actions.bridge_to_controller`, as ``conla simulate`` commands the policy's), so
``im_t`` is the frame the action of step t was chosen on; the last frame has no action.

Attempt i resets with ``seed + i``. A plan that fails (a waypoint not reached, or the solution
raised) or an episode that ends without the task's success is refused: nothing is written for it, and
it is counted (``refused.json`` lists each with its seed and reason). The job stops at ``demos``
successes or ``max_attempts`` attempts, and fails when it has fewer than ``demos``.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import time
from pathlib import Path
from typing import Any

import numpy as np

from conla.config import UserError
from conla.job import Job, JobContext, run_job
from conla.sim.config import SimDemosConfig
from conla.tracking import Run


@dataclasses.dataclass
class DemosResult:
    root: Path
    written: int
    attempts: int
    failed_plans: int
    unsuccessful: int
    steps: list[int]

    def describe(self) -> str:
        mean = f", {np.mean(self.steps):.0f} steps on average" if self.steps else ""
        return (
            f"wrote {self.written} demonstrations to {self.root} ({self.attempts} attempts: "
            f"{self.failed_plans} failed plans, {self.unsuccessful} plans that did not succeed{mean})\n"
            f"  next: conla prepare -c configs/prepare_finetune.yaml dataset.root={self.root}"
        )


def solver_for(env_id: str):
    from conla.sim.solutions import SOLUTIONS

    if env_id not in SOLUTIONS:
        raise UserError(
            f"task.env_id: no demonstration solution for {env_id}; there are {', '.join(SOLUTIONS)}"
        )
    return SOLUTIONS[env_id]


def check_demos(cfg: SimDemosConfig) -> dict[str, Any]:
    from conla.sim.envs import check_assets, import_maniskill

    if not cfg.task.instruction:
        raise UserError(
            "task.instruction: give the instruction written to each lang.txt (e.g. 'move the red cube to the green goal'; one action: prepare drops instructions that join two with 'and')"
        )
    solver_for(cfg.task.env_id)
    import_maniskill(cfg.env.render_backend)
    check_assets([cfg.task.env_id])
    return {}


def demonstrate(env, solve, seed: int, camera: str | None) -> tuple[list[np.ndarray], np.ndarray, bool]:
    """One attempt: the frames (T), the commanded Bridge actions (T - 1, 7) and the task's success
    at the end. Raises PlanFailed (or what the solution raises) when the plan fails."""
    from conla.sim.actions import bridge_to_controller, limits_of
    from conla.sim.envs import camera_frame, flags
    from conla.sim.solutions import follow

    obs, _ = env.reset(seed=seed)
    limits = limits_of(env)
    frames, actions = [camera_frame(obs, camera)], []

    def act(action: np.ndarray) -> dict:
        obs, _, _, _, info = env.step(bridge_to_controller(action, limits))
        frames.append(camera_frame(obs, camera))
        actions.append(action)
        return info

    info = follow(env, solve(env), act)
    success = flags(info or {}).get("success", False)
    return frames, np.asarray(actions, dtype=np.float64).reshape(-1, 7), success


def write_trajectory(
    traj: Path, frames: list[np.ndarray], actions: np.ndarray, instruction: str, info: dict
) -> None:
    import cv2

    (traj / "images0").mkdir(parents=True)
    for t, frame in enumerate(frames):
        cv2.imwrite(str(traj / "images0" / f"im_{t}.jpg"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    (traj / "lang.txt").write_text(f"{instruction}\nconfidence: 1\n")
    steps = [{"actions": a} for a in actions]
    for name, obj in (
        ("policy_out", steps),
        ("obs_dict", {"state": actions}),
        ("agent_data", {"traj_ok": True, **info}),
    ):
        with open(traj / f"{name}.pkl", "wb") as f:
            pickle.dump(obj, f, protocol=4)


def sim_demos_body(ctx: JobContext) -> DemosResult:
    from conla.data.sample import task_folder
    from conla.sim.envs import make_env

    cfg: SimDemosConfig = ctx.cfg
    task = cfg.task
    root = ctx.out / "raw"
    group = root / cfg.scene / task_folder(task.instruction) / cfg.date / "raw" / "traj_group0"
    solve = solver_for(task.env_id)
    env = make_env(task.env_id, cfg.env, control_mode=cfg.env.control_mode, max_steps=task.max_steps)
    written, failed_plans, unsuccessful, steps = 0, 0, 0, []
    refused: list[dict[str, Any]] = []
    from tqdm import tqdm

    bar = tqdm(total=cfg.demos, desc="demonstrations", unit="demo")
    attempt = 0
    started = time.perf_counter()
    try:
        for attempt in range(1, cfg.attempts + 1):
            seed = cfg.seed + attempt - 1
            try:
                frames, actions, success = demonstrate(env, solve, seed, cfg.env.camera)
            except Exception as err:  # PlanFailed, or a solution that cannot build its grasp
                failed_plans += 1
                reason = f"{type(err).__name__}: {err}".splitlines()[0][:300]
                refused.append({"seed": seed, "kind": "failed_plan", "reason": reason})
            else:
                if success:
                    write_trajectory(
                        group / f"traj{written}",
                        frames,
                        actions,
                        task.instruction,
                        {"env_id": task.env_id, "seed": seed},
                    )
                    written += 1
                    steps.append(len(actions))
                    bar.update(1)
                else:
                    unsuccessful += 1
                    refused.append(
                        {
                            "seed": seed,
                            "kind": "unsuccessful",
                            "reason": "the plan ran but the task did not succeed",
                        }
                    )
            bar.set_postfix_str(f"attempt {attempt}, refused {failed_plans + unsuccessful}")
            if written == cfg.demos:
                break
    finally:
        bar.close()
        env.close()
    (ctx.out / "refused.json").write_text(json.dumps(refused, indent=1))
    result = DemosResult(root, written, attempt, failed_plans, unsuccessful, steps)
    ctx.run.log_metrics(
        {
            "demos_written": written,
            "attempts": attempt,
            "failed_plans": failed_plans,
            "unsuccessful_plans": unsuccessful,
            "mean_steps": float(np.mean(steps)) if steps else 0.0,
            "seconds_planning": time.perf_counter() - started,
        }
    )
    ctx.run.log_artifact(ctx.out / "refused.json")
    if written < cfg.demos:
        raise UserError(
            f"only {written} of {cfg.demos} demonstrations succeeded in {attempt} attempts "
            f"({failed_plans} failed plans, {unsuccessful} unsuccessful; see {ctx.out / 'refused.json'}); "
            "raise max_attempts"
        )
    return result


SIM_DEMOS = Job(
    name="sim-demos",
    config=SimDemosConfig,
    check=check_demos,
    body=sim_demos_body,
    help="successful motion-planned ManiSkill3 demonstrations in the BridgeData V2 raw layout (for stage 3)",
    outputs=("raw", "refused.json"),
    holds="demonstrations",
    ray=False,
)


def run_sim_demos(cfg: SimDemosConfig, parent: Run | None = None) -> DemosResult:
    return run_job(SIM_DEMOS, cfg, parent=parent)
