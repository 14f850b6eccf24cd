"""The policy's 7-D Bridge action and the pd_ee_delta_pose controller's action, both ways (no simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from conla.sim.actions import ControllerLimits, bridge_to_controller, controller_to_bridge, pose_delta

PANDA = ControllerLimits()  # ManiSkill 3.0.1's Panda: +-0.1 m, rotation scaled by rot_lower = -0.1
WIDOWX = ControllerLimits(
    -1.0, 1.0, rot_scale=-np.pi / 2, normalized=False, rot_lower=-np.pi / 2, rot_upper=np.pi / 2
)


def bridge_actions(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [rng.uniform(-0.09, 0.09, (n, 3)), rng.uniform(-0.05, 0.05, (n, 3)), rng.integers(0, 2, n)]
    )


@pytest.mark.parametrize("limits", [PANDA, WIDOWX], ids=["panda-normalised", "widowx-metres"])
def test_bridge_actions_round_trip_through_the_controller(limits):
    actions = bridge_actions(200)
    controller = bridge_to_controller(actions, limits)
    assert controller.dtype == np.float32 and controller.shape == (200, 7)
    np.testing.assert_allclose(controller_to_bridge(controller, limits), actions, atol=1e-6)
    assert set(np.unique(controller[:, 6])) <= {-1.0, 1.0}  # -1 closed, 1 open
    np.testing.assert_array_equal(controller[:, 6] > 0, actions[:, 6] > 0.5)


def test_the_normalised_controller_gets_values_in_its_box_with_the_rotation_sign_flipped():
    single = np.array([0.05, -0.1, 0.02, 0.03, 0.0, 0.0, 1.0])
    out = bridge_to_controller(single, PANDA)
    assert out.shape == (7,)
    np.testing.assert_allclose(out[:3], [0.5, -1.0, 0.2], atol=1e-6)
    # ManiSkill 3.0.1 scales the rotation by rot_lower (-0.1): +0.03 rad about x is -0.3.
    np.testing.assert_allclose(out[3:6], [-0.3, 0.0, 0.0], atol=1e-6)


def test_actions_beyond_the_controllers_range_are_clipped_not_wrapped():
    big = np.array([[0.5, -0.5, 0.0, 0.0, 0.0, 0.0, 0.0]])
    out = bridge_to_controller(big, PANDA)
    np.testing.assert_allclose(out[0, :3], [1.0, -1.0, 0.0])
    np.testing.assert_allclose(controller_to_bridge(out, PANDA)[0, :3], [0.1, -0.1, 0.0], atol=1e-6)


def test_pose_delta_is_what_the_mapping_commands():
    """Rotating a pose by a Bridge action's Euler angles (about the base axes) and taking the delta back."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    q0 = Rotation.random(random_state=2)
    for action in bridge_actions(20, seed=3):
        p0 = rng.normal(size=3)
        r1 = Rotation.from_euler("xyz", action[3:6]) * q0
        delta = pose_delta(p0, q0.as_quat(scalar_first=True), p0 + action[:3], r1.as_quat(scalar_first=True))
        np.testing.assert_allclose(delta, action[:6], atol=1e-9)


def test_a_wrong_shape_is_refused():
    with pytest.raises(ValueError, match="7 values"):
        bridge_to_controller(np.zeros(6))
