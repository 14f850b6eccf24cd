"""Demonstrations for ``conla sim-demos``: the waypoints of ManiSkill3's motion-planning solutions
(``mani_skill.examples.motionplanning.panda.solutions``), followed in the policy's own action space.

ManiSkill's solutions plan with ``mplib`` 0.1.1, whose planner segfaults on construction under
NumPy 2 (ManiSkill issues #1100 and #1359; the project pins NumPy 2.4 and mplib 0.2.1 requires
NumPy < 2). The waypoints are kept as those solutions compute them (the grasp from the object's
oriented bounding box, ``compute_grasp_info_by_obb`` and the agent's ``build_grasp_pose``; the
reach, grasp and goal poses), and each move to a waypoint is a straight screw motion, as their
``move_to_pose_with_screw`` is, driven through ``pd_ee_delta_pose``: every step commands the 7-D
Bridge action toward the waypoint (at most ``max_step_m`` metres and ``max_step_rad`` radians), so
the recorded actions are exactly the commands that produced the recorded frames.

A solution is a function ``(env) -> list of segments``: ``("move", pose, gripper)`` moves the TCP to
``pose`` (world frame) with the gripper held at ``gripper`` (1 open, 0 closed); ``("hold", steps,
gripper)`` stays put for ``steps`` steps while the gripper goes to ``gripper``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from conla.sim.actions import pose_delta

OPEN, CLOSED = 1.0, 0.0
FINGER_LENGTH = 0.025  # the Panda's, as in ManiSkill's solutions


class PlanFailed(RuntimeError):
    """A waypoint was not reached within the segment's step budget."""


def pick_cube(env) -> list[tuple]:
    """ManiSkill's ``solutions/pick_cube.py``: reach 5 cm above the grasp, grasp, close, move to the goal."""
    import sapien
    from mani_skill.examples.motionplanning.base_motionplanner.utils import (
        compute_grasp_info_by_obb,
        get_actor_obb,
    )

    u = env.unwrapped
    obb = get_actor_obb(u.cube)
    approaching = np.array([0, 0, -1])
    target_closing = u.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
    info = compute_grasp_info_by_obb(
        obb, approaching=approaching, target_closing=target_closing, depth=FINGER_LENGTH
    )
    grasp = u.agent.build_grasp_pose(approaching, info["closing"], u.cube.pose.sp.p)
    reach = grasp * sapien.Pose([0, 0, -0.05])
    goal = sapien.Pose(u.goal_site.pose.sp.p, grasp.q)
    return [
        ("move", reach, OPEN),
        ("move", grasp, OPEN),
        ("hold", 6, CLOSED),
        ("move", goal, CLOSED),
        ("hold", 2, CLOSED),
    ]


# PickCube only so far. PushCube's waypoints (reach behind the cube at its height, push) are not
# reached this way: the closed fingers stop about 1.7 cm above the reach pose, on the table.
SOLUTIONS: dict[str, Callable[[Any], list[tuple]]] = {"PickCube-v1": pick_cube}


def toward(
    p, q, target_p, target_q, max_step_m: float, max_step_rad: float
) -> tuple[np.ndarray, float, float]:
    """The Bridge translation + rotation (6,) one step toward the target, and the remaining distance
    (metres) and angle (radians)."""
    delta = pose_delta(p, q, target_p, target_q)
    move, distance = delta[:3], float(np.linalg.norm(delta[:3]))
    if distance > max_step_m:
        move = move * (max_step_m / distance)
    rotvec = Rotation.from_euler("xyz", delta[3:]).as_rotvec()
    angle = float(np.linalg.norm(rotvec))
    if angle > max_step_rad:
        rotvec = rotvec * (max_step_rad / angle)
    return np.concatenate([move, Rotation.from_rotvec(rotvec).as_euler("xyz")]), distance, angle


def follow(
    env,
    segments: list[tuple],
    act: Callable[[np.ndarray], Any],
    max_step_m: float = 0.03,
    max_step_rad: float = 0.1,
    tolerance_m: float = 0.004,
    tolerance_rad: float = 0.03,
    budget: int = 40,
) -> Any:
    """Drive the TCP through ``segments``; ``act(bridge_action)`` steps the env and returns its info.
    Raises PlanFailed when a waypoint is not reached in ``budget`` steps; the last info otherwise."""
    u = env.unwrapped
    base = u.agent.robot.pose
    info = None
    for segment in segments:
        if segment[0] == "hold":
            _, steps, gripper = segment
            for _ in range(steps):
                info = act(np.array([0, 0, 0, 0, 0, 0, gripper], dtype=np.float64))
            continue
        _, pose, gripper = segment
        target = base.inv().sp * pose  # the waypoint in the base frame
        for _ in range(budget):
            tcp = base.inv() * u.agent.tcp.pose
            p, q = tcp.p[0].cpu().numpy(), tcp.q[0].cpu().numpy()
            step, distance, angle = toward(p, q, target.p, target.q, max_step_m, max_step_rad)
            if distance < tolerance_m and angle < tolerance_rad:
                break
            info = act(np.concatenate([step, [gripper]]))
        else:
            raise PlanFailed(
                f"waypoint not reached in {budget} steps ({distance * 100:.1f} cm, {angle:.2f} rad off)"
            )
    return info
