"""One closed-loop episode, and the Ray actor that runs them: one environment and one copy of the
policy per actor, episodes handed to it one at a time.

Each step: the camera frame (uint8 RGB) and the instruction go through ``predict_action``, the same
preprocessing as training (resize to the vision tower's input, CLIP normalisation) and the same
action bins on the way out; the 7-D Bridge action is mapped to the controller
(:mod:`conla.sim.actions`). Terminations are ignored, as SimplerEnv does: an episode runs to its step
limit, and success is the task's ``success`` at the last step (``success_once``: at any step).
"""

from __future__ import annotations

import time
import traceback
from typing import Any

import numpy as np

from conla.sim.actions import bridge_to_controller, limits_of
from conla.sim.envs import GRASP_KEYS, MOVE_KEYS, camera_frame, flags, instruction_of, make_env


def episode_row(task: str, episode: int, seed: int) -> dict[str, Any]:
    return {
        "task": task,
        "episode": episode,
        "seed": seed,
        "steps": 0,
        "success": False,
        "success_once": False,
        "grasp": None,  # None: the task reports no such flag
        "move": None,
        "instruction": "",
        "seconds": 0.0,
        "error": "",
    }


def run_episode(env, policy, task, seed: int, camera: str | None, record: bool) -> tuple[dict, list]:
    """Reset with ``seed``, act until the step limit; the episode's row (less its ids) and frames."""
    started = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    instruction = instruction_of(env, task.instruction)
    limits = limits_of(env)
    frames: list[np.ndarray] = []
    ever: dict[str, bool] = {}
    last: dict[str, bool] = {}
    steps = 0
    while True:
        frame = camera_frame(obs, camera)
        if record:
            frames.append(frame)
        action = bridge_to_controller(policy.predict_action(frame, instruction), limits)
        obs, _, _, truncated, info = env.step(action)
        steps += 1
        last = flags(info)
        for key, value in last.items():
            ever[key] = ever.get(key, False) or value
        if bool(np.asarray(truncated.cpu() if hasattr(truncated, "cpu") else truncated).reshape(-1)[0]):
            break
    if record:
        frames.append(camera_frame(obs, camera))
    grasp = next((ever[k] for k in GRASP_KEYS if k in ever), None)
    move = next((ever[k] for k in MOVE_KEYS if k in ever), None)
    row = {
        "steps": steps,
        "success": last.get("success", False),
        "success_once": ever.get("success", False),
        "grasp": grasp,
        "move": move,
        "instruction": instruction,
        "seconds": time.perf_counter() - started,
    }
    return row, frames


class EpisodeRunner:
    """A Ray actor's state: the policy, loaded once, and one env per task (made on first use)."""

    def __init__(
        self,
        export: str,
        env_cfg,
        device: str = "auto",
        threads: int = 1,
        fetched: dict[str, str] | None = None,
    ):
        import torch

        from conla import storage
        from conla.models.bc import load_policy
        from conla.sim.vulkan import ensure_vulkan

        storage.node_copies(fetched)  # an export from an object store, on this actor's node too
        ensure_vulkan(env_cfg.render_backend)
        torch.set_num_threads(max(1, threads))
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.policy = load_policy(export, device=device)  # a stage-3 export or the BC reference
        self.env_cfg = env_cfg
        self.envs: dict[str, Any] = {}

    def _env(self, task):
        if task.env_id not in self.envs:
            for env in self.envs.values():  # one env at a time: an actor's memory is for one scene
                env.close()
            self.envs = {task.env_id: self._make(task)}
        return self.envs[task.env_id]

    def _make(self, task):
        return make_env(
            task.env_id,
            self.env_cfg,
            task.control_mode or self.env_cfg.control_mode,
            max_steps=task.max_steps,
        )

    def run(self, task, episode: int, seed: int, record: bool) -> tuple[dict, list]:
        row = episode_row(task.env_id, episode, seed)
        try:
            done, frames = run_episode(self._env(task), self.policy, task, seed, self.env_cfg.camera, record)
            row.update(done)
        except Exception as err:  # one episode's failure is a row, not a lost run
            row["error"] = f"{type(err).__name__}: {err}".splitlines()[0][:500]
            row["traceback"] = traceback.format_exc()[-2000:]
            frames = []
        return row, frames
