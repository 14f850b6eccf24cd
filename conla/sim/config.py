"""The typed configs of ``conla simulate`` (a stage-3 export in closed loop in ManiSkill3) and
``conla sim-demos`` (motion-planned demonstrations written in the BridgeData V2 raw layout)."""

from __future__ import annotations

import dataclasses
import re
from typing import Literal

from conla.config import InitConfig, OutputConfig, RayConfig, Section, TrackingConfig

_ENV_ID = re.compile(r"^[A-Za-z0-9_]+-v\d+$")


@dataclasses.dataclass
class SimEnvConfig(Section):
    """How every environment is made: ``gym.make(task.env_id, **these)``, one per actor."""

    sim_backend: Literal["cpu", "gpu"] = "cpu"  # ManiSkill3 refuses num_envs > 1 on cpu: one env an actor
    render_backend: Literal["cpu", "gpu"] = "cpu"  # cpu: lavapipe (Mesa 25, see the Makefile)
    image_size: int = 128  # the camera's width and height; the policy resizes to its own input
    camera: str | None = None  # a sensor camera's uid; None: the task's first (Bridge: 3rd_view_camera)
    control_mode: str = "pd_ee_delta_pose"  # must take end-effector deltas (conla/sim/actions.py)
    # The task's goal marker in the camera frames (PickCube hides its goal from the sensors, so a
    # policy of frames and an instruction cannot know where the goal is); false: the task as shipped.
    show_goal: bool = False

    def validate(self) -> None:
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size: must be in 16..1024 pixels, got {self.image_size}")
        if not self.control_mode.strip():
            raise ValueError("control_mode: must not be empty; pd_ee_delta_pose for the Panda tasks")


@dataclasses.dataclass
class TaskConfig(Section):
    env_id: str = "PickCube-v1"
    episodes: int = 4
    # None: the task's own limit (its registered max_episode_steps).
    max_steps: int | None = None
    # None: the task's own (the Bridge tasks' get_language_instruction()); needed for the others.
    instruction: str | None = None
    # None: the env's default control mode when it differs by robot (the Bridge WidowX's own).
    control_mode: str | None = None

    def validate(self) -> None:
        if not _ENV_ID.match(self.env_id):
            raise ValueError(f"env_id: a ManiSkill3 environment id such as PickCube-v1, got {self.env_id!r}")
        if self.episodes < 1:
            raise ValueError(f"episodes: must be >= 1, got {self.episodes}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps: must be >= 1 or null (the task's own limit), got {self.max_steps}")
        if self.instruction is not None and not self.instruction.strip():
            raise ValueError("instruction: must not be empty; leave it out to use the task's own")


@dataclasses.dataclass
class ActorsConfig(Section):
    """Ray actors, one environment and one copy of the policy each."""

    num_actors: int = 2
    cpus_per_actor: float = 1.0  # also the actor's torch threads (at least 1)
    gpus_per_actor: float = 0.0  # e.g. 0.25: four actors share a GPU (sim_backend/render_backend gpu)

    def validate(self) -> None:
        if self.num_actors < 1:
            raise ValueError(f"num_actors: must be >= 1, got {self.num_actors}")
        if self.cpus_per_actor <= 0:
            raise ValueError(f"cpus_per_actor: must be > 0, got {self.cpus_per_actor}")
        if self.gpus_per_actor < 0:
            raise ValueError(f"gpus_per_actor: must be >= 0, got {self.gpus_per_actor}")


@dataclasses.dataclass
class SimulateConfig(Section):
    init: InitConfig = dataclasses.field(default_factory=InitConfig)  # init.from: the stage-3 export
    tasks: list[TaskConfig] = dataclasses.field(default_factory=lambda: [TaskConfig()])
    env: SimEnvConfig = dataclasses.field(default_factory=SimEnvConfig)
    actors: ActorsConfig = dataclasses.field(default_factory=ActorsConfig)
    seed: int = 0  # episode i of a task resets with seed + i: the same scenes for every policy
    videos: int = 2  # rollout mp4s logged per task (the first episodes)
    device: Literal["auto", "cpu", "cuda"] = "auto"  # the policy's, in each actor; auto: cuda with a GPU
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)
    output: OutputConfig = dataclasses.field(default_factory=lambda: OutputConfig(dir="outputs/simulate"))
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)

    def validate(self) -> None:
        if not self.tasks:
            raise ValueError("tasks: give at least one task (env_id, episodes)")
        ids = [t.env_id for t in self.tasks]
        if len(set(ids)) != len(ids):
            raise ValueError(f"tasks: each env_id once, got {ids}")
        if self.videos < 0:
            raise ValueError(f"videos: must be >= 0, got {self.videos}")


@dataclasses.dataclass
class SimDemosConfig(Section):
    """``conla sim-demos``: ``demos`` successful motion-planned episodes of ``task``."""

    task: TaskConfig = dataclasses.field(default_factory=TaskConfig)
    env: SimEnvConfig = dataclasses.field(default_factory=SimEnvConfig)
    demos: int = 100  # successful demonstrations to write
    max_attempts: int | None = None  # None: 3 x demos; failed plans count as attempts
    seed: int = 0  # attempt i resets with seed + i
    scene: str = "maniskill"  # the layout's <scene> folder
    date: str = "2026-01-01_00-00-00"  # the layout's <date> folder (a fixed one: reruns write the same paths)
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)
    output: OutputConfig = dataclasses.field(default_factory=lambda: OutputConfig(dir="outputs/sim_demos"))
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)

    def validate(self) -> None:
        if self.demos < 1:
            raise ValueError(f"demos: must be >= 1, got {self.demos}")
        if self.max_attempts is not None and self.max_attempts < self.demos:
            raise ValueError(
                f"max_attempts: must be >= demos ({self.demos}) or null, got {self.max_attempts}"
            )
        for key in ("scene", "date"):
            value = getattr(self, key)
            if not value or "/" in value or value.startswith("."):
                raise ValueError(f"{key}: a folder name without '/', got {value!r}")

    @property
    def attempts(self) -> int:
        return self.max_attempts if self.max_attempts is not None else 3 * self.demos
