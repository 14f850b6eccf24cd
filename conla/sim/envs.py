"""ManiSkill3 environments: the asset check that runs before any work, making one env, and reading
its camera frame, its instruction and its success / grasp / move flags.

ManiSkill downloads some tasks' assets at ``gym.make`` time and asks on the terminal first (an
``EOFError`` without stdin, ``exit()`` on "n"). :func:`missing_assets` finds every asset pack a task
needs (the task's own and its robot's) and :func:`check_assets` refuses, naming them and the command
that fetches them, so a run never reaches that prompt; :func:`make_env` checks again and closes stdin.
"""

from __future__ import annotations

import difflib
import inspect
import os
import sys
from typing import Any

import numpy as np

from conla.config import UserError
from conla.sim.vulkan import ensure_vulkan

# The episode-level flags the paper's appendix reports for the Bridge tasks, and the Panda tasks'
# nearest ones: the rate of episodes in which the flag was ever true.
GRASP_KEYS = ("is_src_obj_grasped", "is_grasped", "is_cube_grasped")
MOVE_KEYS = ("src_on_target", "is_obj_placed", "is_cube_placed")
BRIDGE_ROBOT_ASSETS = ("widowx250s",)  # the WidowX of BaseBridgeEnv, given there as a class


def import_maniskill(render_backend: str = "cpu"):
    """``mani_skill.envs`` (registers the tasks), after Vulkan is set; a UserError without the extra."""
    ensure_vulkan(render_backend)
    try:
        import mani_skill.envs  # noqa: F401
    except ImportError as err:
        raise UserError(
            f"the simulator is not installed ({err}); install the extra: pip install -e '.[sim]' "
            "(make install does)"
        ) from None
    import mani_skill

    return mani_skill


def task_assets(env_id: str) -> list[str]:
    """The asset pack ids ``env_id`` needs: the task's own and its default robot's."""
    from mani_skill.agents.registration import REGISTERED_AGENTS
    from mani_skill.utils.registration import REGISTERED_ENVS

    if env_id not in REGISTERED_ENVS:
        close = difflib.get_close_matches(env_id, list(REGISTERED_ENVS), n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise UserError(f"{env_id}: not a ManiSkill3 task{hint}")
    spec = REGISTERED_ENVS[env_id]
    ids = list(spec.asset_download_ids or [])
    robot = inspect.signature(spec.cls.__init__).parameters.get("robot_uids")
    if robot is not None and isinstance(robot.default, str) and robot.default in REGISTERED_AGENTS:
        ids += list(REGISTERED_AGENTS[robot.default].asset_download_ids or [])
    if any(c.__name__ == "BaseBridgeEnv" for c in spec.cls.__mro__):
        ids += list(BRIDGE_ROBOT_ASSETS)
    return list(dict.fromkeys(ids))


def missing_assets(env_id: str) -> list[str]:
    from mani_skill.utils import assets

    missing = []
    for asset in task_assets(env_id):
        sources = (
            [asset]
            if asset in assets.DATA_SOURCES
            else assets.expand_data_group_into_individual_data_source_ids(asset)
        )
        for source in sources:
            if not assets.is_data_source_downloaded(source):
                missing.append(source)
    return list(dict.fromkeys(missing))


def check_assets(env_ids: list[str]) -> None:
    """A UserError naming every missing asset pack and how to fetch it, before any work."""
    from mani_skill import ASSET_DIR

    missing = {env_id: missing_assets(env_id) for env_id in env_ids}
    missing = {k: v for k, v in missing.items() if v}
    if not missing:
        return
    packs = list(dict.fromkeys(p for v in missing.values() for p in v))
    tasks = "; ".join(f"{k} needs {', '.join(v)}" for k, v in missing.items())
    raise UserError(
        f"ManiSkill3 asset packs missing from {ASSET_DIR}: {tasks}. Fetch them once on a machine with "
        f"internet access: python -m mani_skill.utils.download_asset {' '.join(packs)} -y "
        "(MS_ASSET_DIR chooses the folder; the Bridge pack is about 500 MB), then run again"
    )


def check_tasks(cfg) -> None:
    """A SimulateConfig's tasks, before any work: the simulator importable, every task known
    (an unknown one fails naming it) and its asset packs present."""
    import_maniskill(cfg.env.render_backend)
    ids = [t.env_id for t in cfg.tasks]
    for env_id in ids:
        task_assets(env_id)
    check_assets(ids)


def make_env(
    env_id: str, env_cfg, control_mode: str | None = None, obs_mode: str = "rgb", max_steps: int | None = None
):
    """One ManiSkill3 env (num_envs 1) for ``env_cfg`` (a SimEnvConfig), its assets checked first."""
    import_maniskill(env_cfg.render_backend)
    check_assets([env_id])
    _close_stdin()
    import gymnasium as gym

    kwargs: dict[str, Any] = dict(
        obs_mode=obs_mode,
        sim_backend=env_cfg.sim_backend,
        render_backend=env_cfg.render_backend,
        sensor_configs=dict(width=env_cfg.image_size, height=env_cfg.image_size),
        num_envs=1,
    )
    if control_mode:
        kwargs["control_mode"] = control_mode
    if max_steps is not None:
        kwargs["max_episode_steps"] = max_steps
    env = gym.make(env_id, **kwargs)
    return show_goal(env) if getattr(env_cfg, "show_goal", False) else env


# The goal markers that ManiSkill3's tasks build and hide from the sensor cameras (PickCube,
# PickSingleYCB, PickClutterYCB: a sphere the cube must reach, in the human render only).
GOAL_MARKERS = ("goal_site",)


def show_goal(env):
    """``env`` with its goal marker left in the camera frames. PickCube draws a new goal each episode
    and hides it from the sensors: a policy that sees only the frames and the instruction cannot know
    where to go. Each reset takes the marker off the task's hidden list (it is rebuilt when the scene
    is) and renders the observation again."""
    import gymnasium as gym

    class ShowGoal(gym.Wrapper):
        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            task = self.env.unwrapped
            hidden = list(task._hidden_objects)
            kept = [o for o in hidden if getattr(o, "name", "") not in GOAL_MARKERS]
            if len(kept) < len(hidden):
                for obj in hidden:
                    if getattr(obj, "name", "") in GOAL_MARKERS:
                        obj.show_visual()
                task._hidden_objects = kept
                obs = task.get_obs(info)
            return obs, info

    return ShowGoal(env)


def _close_stdin() -> None:
    """No prompt can wait for an answer: stdin reads end-of-file."""
    try:
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.close(devnull)
        sys.stdin = open(os.devnull)  # noqa: SIM115 (kept open for the process's life)
    except OSError:
        pass


def camera_frame(obs: dict, camera: str | None = None) -> np.ndarray:
    """The (H, W, 3) uint8 RGB frame of ``camera`` (None: the first sensor camera) from an rgb obs."""
    sensors = obs["sensor_data"]
    name = camera or next(iter(sensors))
    if name not in sensors:
        raise UserError(f"env.camera: no camera {name!r}; this task has {', '.join(sensors)}")
    rgb = sensors[name]["rgb"]
    rgb = rgb.cpu().numpy() if hasattr(rgb, "cpu") else np.asarray(rgb)
    return np.ascontiguousarray(rgb[0, ..., :3]).astype(np.uint8)


def instruction_of(env, given: str | None) -> str:
    if given:
        return given
    get = getattr(env.unwrapped, "get_language_instruction", None)
    if get is None:
        raise UserError(
            f"{env.unwrapped.spec.id if env.unwrapped.spec else 'this task'} has no language instruction "
            "of its own: give tasks[i].instruction (e.g. 'move the red cube to the green goal')"
        )
    text = get()
    return str(text[0] if isinstance(text, list | tuple) else text)


def flags(info: dict) -> dict[str, bool]:
    """The episode's boolean flags in a step's ``info`` (success and the keys above), as Python bools."""
    out = {}
    for key in ("success", *GRASP_KEYS, *MOVE_KEYS):
        if key in info:
            value = info[key]
            value = value.cpu().numpy() if hasattr(value, "cpu") else np.asarray(value)
            out[key] = bool(np.asarray(value).reshape(-1)[0])
    return out
