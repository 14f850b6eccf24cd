"""The policy's 7-D Bridge action and ManiSkill3's ``pd_ee_delta_pose`` controller, both ways.

Bridge (and the policy's action head): ``(dx, dy, dz, droll, dpitch, dyaw, gripper)``: the end
effector's translation in metres and its rotation as extrinsic x-y-z Euler angles in radians
(``R = Rz(dyaw) Ry(dpitch) Rx(droll)``), both in the robot's base frame, and the gripper's target,
1 open and 0 closed.

The controller (``arm: pd_ee_delta_pose`` + ``gripper: pd_joint_pos``, ``normalize_action=True``,
frame ``root_translation:root_aligned_body_rotation``) takes 7 values in [-1, 1]:

- translation: ``a[0:3]`` is scaled linearly from [-1, 1] to ``[pos_lower, pos_upper]`` metres;
- rotation: ``a[3:6]`` is clipped to norm 1, multiplied by ``rot_lower`` (ManiSkill 3.0.1 scales by
  the *lower* bound, -0.1 for the Panda: the sign flips) and read as intrinsic X-Y-Z Euler angles of
  the delta, which left-multiplies the current orientation (a rotation about the base's axes);
- gripper: ``a[6]`` from [-1, 1] to the finger joint's ``[lower, upper]``: -1 closed, 1 open.

So a Bridge action becomes: translation / bound, the same rotation re-expressed in intrinsic XYZ
angles / ``rot_lower``, gripper ``2 g - 1``. The WidowX of the Bridge tasks has an arm controller with
``normalize_action=False`` (``arm_pd_ee_target_delta_pose_align2``): there the translation goes in
metres and the rotation in intrinsic XYZ radians as they are, clipped to the controller's bounds. Values beyond the controller's range are clipped (the
arm cannot move more than ``pos_upper`` in one step); inside it the round trip is exact up to float
error. The bounds are read from the environment's controller (:func:`limits_of`), not assumed.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

BRIDGE_DIMS = 7


@dataclasses.dataclass(frozen=True)
class ControllerLimits:
    pos_lower: float = -0.1  # metres per step, per axis
    pos_upper: float = 0.1
    rot_scale: float = -0.1  # radians per unit of the normalised rotation (ManiSkill: rot_lower)
    normalized: bool = True  # False: metres and radians as they are, clipped to the bounds below
    rot_lower: float = -0.1
    rot_upper: float = 0.1

    def __post_init__(self) -> None:
        if not self.pos_lower < self.pos_upper:
            raise ValueError(f"pos_lower {self.pos_lower} must be < pos_upper {self.pos_upper}")
        if self.rot_scale == 0:
            raise ValueError("rot_scale must not be 0")


def limits_of(env: Any) -> ControllerLimits:
    """The arm's bounds from a ManiSkill3 env whose control mode is ``pd_ee_delta_pose``."""
    controller = env.unwrapped.agent.controller
    config = controller.configs["arm"]
    if not getattr(config, "use_delta", False) or not hasattr(config, "rot_lower"):
        raise ValueError(
            "the arm controller must take end-effector deltas (control_mode pd_ee_delta_pose); "
            f"got {type(config).__name__} use_delta={getattr(config, 'use_delta', None)}"
        )
    if config.frame != "root_translation:root_aligned_body_rotation":
        raise ValueError(
            f"the arm controller's frame must be root_translation:root_aligned_body_rotation, got {config.frame}"
        )
    for key in ("pos_lower", "pos_upper", "rot_lower", "rot_upper"):
        if np.ndim(getattr(config, key)) != 0:
            raise ValueError(f"the arm controller's {key} must be one number, got {getattr(config, key)}")
    rot_lower, rot_upper = float(config.rot_lower), float(config.rot_upper)
    return ControllerLimits(
        float(config.pos_lower),
        float(config.pos_upper),
        rot_scale=rot_lower,
        normalized=bool(config.normalize_action),
        rot_lower=rot_lower,
        rot_upper=rot_upper,
    )


def bridge_to_controller(action: np.ndarray, limits: ControllerLimits = ControllerLimits()) -> np.ndarray:
    """(7,) or (N, 7) Bridge actions -> float32 controller actions in [-1, 1]."""
    a = np.atleast_2d(np.asarray(action, dtype=np.float64))
    if a.shape[1] != BRIDGE_DIMS:
        raise ValueError(f"a Bridge action has {BRIDGE_DIMS} values, got shape {a.shape}")
    out = np.empty_like(a)
    euler = Rotation.from_euler("xyz", a[:, 3:6]).as_euler("XYZ")
    if limits.normalized:
        centre = (limits.pos_upper + limits.pos_lower) / 2
        half = (limits.pos_upper - limits.pos_lower) / 2
        out[:, 0:3] = np.clip((a[:, 0:3] - centre) / half, -1.0, 1.0)
        rot = euler / limits.rot_scale
        norm = np.linalg.norm(rot, axis=1, keepdims=True)
        out[:, 3:6] = np.where(norm > 1, rot / np.maximum(norm, 1e-12), rot)
    else:
        out[:, 0:3] = np.clip(a[:, 0:3], limits.pos_lower, limits.pos_upper)
        out[:, 3:6] = np.clip(euler, limits.rot_lower, limits.rot_upper)
    out[:, 6] = np.where(a[:, 6] > 0.5, 1.0, -1.0)
    out = out.astype(np.float32)
    return out[0] if np.ndim(action) == 1 else out


def controller_to_bridge(action: np.ndarray, limits: ControllerLimits = ControllerLimits()) -> np.ndarray:
    """(7,) or (N, 7) controller actions -> Bridge actions (what the controller will do)."""
    a = np.atleast_2d(np.asarray(action, dtype=np.float64))
    if a.shape[1] != BRIDGE_DIMS:
        raise ValueError(f"a controller action has {BRIDGE_DIMS} values, got shape {a.shape}")
    out = np.empty_like(a)
    if limits.normalized:
        centre = (limits.pos_upper + limits.pos_lower) / 2
        half = (limits.pos_upper - limits.pos_lower) / 2
        out[:, 0:3] = centre + np.clip(a[:, 0:3], -1.0, 1.0) * half
        rot = a[:, 3:6]
        norm = np.linalg.norm(rot, axis=1, keepdims=True)
        euler = np.where(norm > 1, rot / np.maximum(norm, 1e-12), rot) * limits.rot_scale
    else:
        out[:, 0:3] = np.clip(a[:, 0:3], limits.pos_lower, limits.pos_upper)
        euler = np.clip(a[:, 3:6], limits.rot_lower, limits.rot_upper)
    out[:, 3:6] = Rotation.from_euler("XYZ", euler).as_euler("xyz")
    out[:, 6] = (a[:, 6] > 0).astype(np.float64)
    return out[0] if np.ndim(action) == 1 else out


def pose_delta(p0: np.ndarray, q0: np.ndarray, p1: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """The Bridge translation and rotation (6,) that take the end-effector pose (p0, q0) to (p1, q1),
    both in the base frame; quaternions are (w, x, y, z), as SAPIEN writes them."""
    r0 = Rotation.from_quat(np.asarray(q0, dtype=np.float64), scalar_first=True)
    r1 = Rotation.from_quat(np.asarray(q1, dtype=np.float64), scalar_first=True)
    delta = r1 * r0.inv()  # left-multiplied onto the current orientation, as the controller does
    return np.concatenate([np.asarray(p1, dtype=np.float64) - p0, delta.as_euler("xyz")])
