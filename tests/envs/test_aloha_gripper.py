"""aloha_3d's gripper scale: the normalised [0, 1] command and state against gym-aloha's finger positions."""

import numpy as np
import pytest

from lerobot_flowpolicies.envs import aloha_3d
from lerobot_flowpolicies.envs.aloha_3d import (
    PUPPET_GRIPPER_POSITION_CLOSE,
    PUPPET_GRIPPER_POSITION_OPEN,
    normalize_gripper_position,
    unnormalize_gripper_position,
)


def test_endpoints_hand_computed():
    # gym-aloha's puppet finger travel: 0.01844 m closed .. 0.058 m open
    assert (PUPPET_GRIPPER_POSITION_CLOSE, PUPPET_GRIPPER_POSITION_OPEN) == (0.01844, 0.058)
    assert normalize_gripper_position(0.01844) == 0.0
    assert normalize_gripper_position(0.058) == 1.0
    assert unnormalize_gripper_position(0.0) == 0.01844
    assert unnormalize_gripper_position(1.0) == pytest.approx(0.058, abs=1e-15)
    # halfway: (0.01844 + 0.058) / 2 = 0.03822; a quarter: 0.01844 + 0.25 * 0.03956 = 0.02833
    assert unnormalize_gripper_position(0.5) == pytest.approx(0.03822, abs=1e-15)
    assert normalize_gripper_position(0.02833) == pytest.approx(0.25, abs=1e-12)
    # the scale is affine, not clipped: past the stops maps past [0, 1] (the env clips where it must)
    assert normalize_gripper_position(0.0) == pytest.approx(-0.01844 / 0.03956, abs=1e-12)


def test_normalise_unnormalise_round_trip_both_ways():
    x = np.linspace(-0.25, 1.25, 61)
    np.testing.assert_allclose(
        normalize_gripper_position(unnormalize_gripper_position(x)), x, atol=1e-14, rtol=0
    )
    metres = np.linspace(0.0, 0.07, 71)
    np.testing.assert_allclose(
        unnormalize_gripper_position(normalize_gripper_position(metres)), metres, atol=1e-16, rtol=0
    )


def test_same_scale_as_gym_aloha():
    constants = pytest.importorskip("gym_aloha.constants")
    assert PUPPET_GRIPPER_POSITION_OPEN == constants.PUPPET_GRIPPER_POSITION_OPEN
    assert PUPPET_GRIPPER_POSITION_CLOSE == constants.PUPPET_GRIPPER_POSITION_CLOSE
    x = np.linspace(0.0, 1.0, 11)
    np.testing.assert_array_equal(
        unnormalize_gripper_position(x), constants.unnormalize_puppet_gripper_position(x)
    )
    m = unnormalize_gripper_position(x)
    np.testing.assert_array_equal(
        normalize_gripper_position(m), constants.normalize_puppet_gripper_position(m)
    )


@pytest.mark.parametrize("control", ["joint", "ee"])
def test_commanded_gripper_reaches_the_fingers_in_metres_and_reads_back(control):
    """An action's gripper values become the two finger actuators' targets (+g, -g in metres) and the env
    reports the same normalised command back."""
    env = aloha_3d.Aloha3DEnv(
        "AlohaTransferCube-v0", control=control, image_height=16, image_width=16, num_points=32
    )
    try:
        env.reset(seed=0)
        left, right = 0.25, 1.0
        if control == "joint":
            action = np.concatenate(
                [aloha_3d.START_ARM_POSE[:6], [left], aloha_3d.START_ARM_POSE[8:14], [right]]
            )
            fingers = (6, 7, 14, 15)
        else:
            action = np.concatenate([env.ee_pose()[:7], [left], env.ee_pose()[8:15], [right]]).astype(
                np.float64
            )
            fingers = (0, 1, 2, 3)
        env.apply_action(action)
        ctrl = env._data.ctrl[list(fingers)]
        np.testing.assert_allclose(ctrl, [0.02833, -0.02833, 0.058, -0.058], atol=1e-12)
        np.testing.assert_allclose(env.gripper_ctrl(), [left, right], atol=1e-12)
    finally:
        env.close()
