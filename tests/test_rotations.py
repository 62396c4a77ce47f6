"""Rotation helpers against hand-computed values: matrix -> quaternion (near and at 180 degrees) and the
ALOHA experts' quaternion algebra, which the env's MuJoCo-backed helpers must agree with."""

import math

import numpy as np
import pytest
import torch

from lerobot_flowpolicies.spatial.geometry import quaternion_to_matrix
from lerobot_flowpolicies.spatial.rotations import matrix_to_quaternion
from lerobot_flowpolicies.data import experts_aloha as ex


def _axis_angle(axis, angle: float) -> torch.Tensor:
    """(w, x, y, z) of a rotation by ``angle`` radians about ``axis``, in float64."""
    n = torch.tensor(axis, dtype=torch.float64)
    n = n / n.norm()
    return torch.cat([torch.tensor([math.cos(angle / 2)], dtype=torch.float64), math.sin(angle / 2) * n])


def _half_turn(axis) -> torch.Tensor:
    """R = 2 n n^T - I, the 180-degree rotation about unit n, exact in float64."""
    n = torch.tensor(axis, dtype=torch.float64)
    n = n / n.norm()
    return 2 * torch.outer(n, n) - torch.eye(3, dtype=torch.float64)


# -- matrix_to_quaternion --------------------------------------------------------------------------
def test_identity_and_quarter_turns_hand_computed():
    assert matrix_to_quaternion(torch.eye(3)).tolist() == [1.0, 0.0, 0.0, 0.0]
    # 90 degrees about z: R = [[0, -1, 0], [1, 0, 0], [0, 0, 1]] -> (cos 45, 0, 0, sin 45)
    r = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    s = math.sqrt(0.5)
    torch.testing.assert_close(matrix_to_quaternion(r), torch.tensor([s, 0, 0, s]))
    # -90 degrees about x: the w >= 0 convention keeps w positive and flips the axis instead
    r = torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    torch.testing.assert_close(matrix_to_quaternion(r), torch.tensor([s, -s, 0, 0]))


@pytest.mark.parametrize(("axis", "expected"), [
    ((1, 0, 0), (0, 1, 0, 0)),
    ((0, 1, 0), (0, 0, 1, 0)),
    ((0, 0, 1), (0, 0, 0, 1)),
    ((0, 0, -1), (0, 0, 0, 1)),  # the same rotation as about +z: one quaternion for it
    ((1, 1, 0), (0, math.sqrt(0.5), math.sqrt(0.5), 0)),
    ((1, -1, 0), (0, math.sqrt(0.5), -math.sqrt(0.5), 0)),  # 4 x^2 = 4 y^2 = 2 tie: the first (x) is positive
    # n = (0.6, 0, -0.8): 4 w^2 = 1 + trace = 0, 4 x^2 = 1.44, 4 z^2 = 2.56 -> z is the pivot and comes out
    # positive: (0, -0.6, 0, 0.8), i.e. -n, the same half turn
    ((0.6, 0, -0.8), (0, -0.6, 0, 0.8)),
])
def test_half_turns_give_w_zero_with_the_pivot_component_positive(axis, expected):
    """At 180 degrees w = 0 and q, -q are both w >= 0: the function's rule is that the largest component
    (the first of equal ones) is positive."""
    exact = {  # R = 2 n n^T - I written out where a float rounding could break the x/y tie
        (1, 1, 0): [[0.0, 1, 0], [1, 0, 0], [0, 0, -1]],
        (1, -1, 0): [[0.0, -1, 0], [-1, 0, 0], [0, 0, -1]],
    }
    r = torch.tensor(exact[axis], dtype=torch.float64) if axis in exact else _half_turn(axis)
    assert torch.allclose(r, _half_turn(axis), atol=1e-15)
    for dtype in (torch.float64, torch.float32):
        q = matrix_to_quaternion(r.to(dtype))
        torch.testing.assert_close(q, torch.tensor(expected, dtype=dtype), atol=1e-6, rtol=0)
        assert q[0] == 0  # exactly: the pivot candidate's w is (m_zy - m_yz) / (4 x), and R is symmetric


@pytest.mark.parametrize("delta", [1e-2, 1e-4, 1e-6])
def test_float32_rotations_just_short_of_a_half_turn_stay_accurate(delta):
    """Where 1 + trace(R) is ~delta^2 / 4 the trace formula for w loses every digit in float32; the
    best-conditioned candidate keeps the quaternion to float32 precision."""
    axis = (0.3, -0.5, 0.8)
    expected = _axis_angle(axis, math.pi - delta)  # w = sin(delta / 2) > 0
    r = quaternion_to_matrix(expected).to(torch.float32)
    q = matrix_to_quaternion(r)
    torch.testing.assert_close(q.double(), expected, atol=2e-6, rtol=0)
    assert q[0] >= 0
    torch.testing.assert_close(quaternion_to_matrix(q), r, atol=2e-6, rtol=0)


def test_batched_round_trip_from_random_quaternions_lands_on_the_w_nonnegative_one():
    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(4, 5, 4, generator=g, dtype=torch.float64), dim=-1)
    q[0, 0] = _axis_angle((1, 2, 3), math.pi)  # a half turn in the batch
    back = matrix_to_quaternion(quaternion_to_matrix(q))
    assert back.shape == (4, 5, 4) and (back[..., 0] >= 0).all()
    canonical = torch.where(q[..., :1] < 0, -q, q)
    torch.testing.assert_close(back[1:], canonical[1:], atol=1e-12, rtol=0)
    # the half turn: the function's sign rule, the largest component (z, 3 / sqrt(14)) positive
    torch.testing.assert_close(back[0, 0], torch.tensor([0, 1, 2, 3], dtype=torch.float64) / math.sqrt(14))


# -- the ALOHA experts' quaternion helpers (wxyz) ---------------------------------------------------
I, J, K, ONE = (np.eye(4)[i] for i in (1, 2, 3, 0))


def test_quat_mul_is_the_hamilton_product():
    np.testing.assert_array_equal(ex.quat_mul(I, J), K)
    np.testing.assert_array_equal(ex.quat_mul(J, I), -K)
    np.testing.assert_array_equal(ex.quat_mul(J, K), I)
    np.testing.assert_array_equal(ex.quat_mul(K, I), J)
    np.testing.assert_array_equal(ex.quat_mul(I, I), -ONE)
    # (1 + 2i + 3j + 4k)(5 + 6i + 7j + 8k) = -60 + 12i + 30j + 24k
    np.testing.assert_array_equal(ex.quat_mul(np.array([1.0, 2, 3, 4]), np.array([5.0, 6, 7, 8])), [-60, 12, 30, 24])
    q = np.array([1.0, 2, 3, 4])
    np.testing.assert_array_equal(ex.quat_conj(q), [1, -2, -3, -4])
    np.testing.assert_array_equal(ex.quat_mul(q, ex.quat_conj(q)), [30, 0, 0, 0])  # |q|^2


def test_axis_angle_and_rotate_hand_computed():
    np.testing.assert_allclose(ex.axis_angle_quat([0, 0, 2], 90), [math.sqrt(0.5), 0, 0, math.sqrt(0.5)])  # axis normalised
    np.testing.assert_allclose(ex.rotate(ex.axis_angle_quat([0, 0, 1], 90), np.array([1.0, 0, 0])), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(ex.rotate(ex.axis_angle_quat([0, 1, 0], 90), np.array([1.0, 0, 0])), [0, 0, -1], atol=1e-15)
    # 120 degrees about (1, 1, 1) permutes the axes: x -> y -> z -> x
    q = ex.axis_angle_quat([1, 1, 1], 120)
    np.testing.assert_allclose(ex.rotate(q, np.array([1.0, 0, 0])), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(ex.rotate(q, np.array([0.0, 0, 1])), [1, 0, 0], atol=1e-15)
    # the same rotation as the geometry module's matrix
    r = quaternion_to_matrix(torch.from_numpy(q)).numpy()
    v = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(ex.rotate(q, v), r @ v, atol=1e-12)


def test_slerp_hand_computed_shortest_path_and_near_identical_branch():
    q0, q90 = ex.axis_angle_quat([0, 0, 1], 0), ex.axis_angle_quat([0, 0, 1], 90)
    np.testing.assert_allclose(ex.slerp(q0, q90, 0.0), q0, atol=1e-15)
    np.testing.assert_allclose(ex.slerp(q0, q90, 1.0), q90, atol=1e-15)
    np.testing.assert_allclose(ex.slerp(q0, q90, 0.5), ex.axis_angle_quat([0, 0, 1], 45), atol=1e-15)
    np.testing.assert_allclose(ex.slerp(q0, q90, 0.25), ex.axis_angle_quat([0, 0, 1], 22.5), atol=1e-15)
    # -q90 is the same rotation: slerp takes the short way (45 degrees), not the 315-degree long one
    np.testing.assert_allclose(ex.slerp(q0, -q90, 0.5), ex.axis_angle_quat([0, 0, 1], 45), atol=1e-15)
    # inputs need not be unit; nearly equal ones go through the normalised linear branch
    tiny = ex.axis_angle_quat([1, 0, 0], 0.01)
    out = ex.slerp(2 * q0, tiny, 0.5)
    np.testing.assert_allclose(out, ex.axis_angle_quat([1, 0, 0], 0.005), atol=1e-9)
    assert np.linalg.norm(out) == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize(("arm", "offset", "degrees"), [
    (0, (1.0, 0.0), 0.0), (0, (1.0, 1.0), 45.0), (0, (0.0, 1.0), 90.0), (0, (1.0, -1.0), -45.0),
    (1, (-1.0, 0.0), 0.0), (1, (-1.0, -1.0), 45.0), (1, (-1.0, 1.0), -45.0),
])
def test_yaw_towards_turns_the_arms_forward_direction_onto_the_target(arm, offset, degrees):
    target = np.array([*(ex.ARM_BASE_XY[arm] + np.array(offset)), 0.3])
    q = ex.yaw_towards(arm, target)
    np.testing.assert_allclose(q, ex.axis_angle_quat([0, 0, 1], degrees), atol=1e-12)
    forward = np.array([*ex.ARM_FORWARD_XY[arm], 0.0])
    np.testing.assert_allclose(ex.rotate(q, forward), np.array([*offset, 0.0]) / np.linalg.norm(offset), atol=1e-12)


def test_interpolate_is_linear_in_position_and_gripper_and_slerps_the_orientation():
    a = ex.Waypoint(t=10, xyz=np.array([0.0, 0, 0]), quat=ex.axis_angle_quat([0, 0, 1], 0), gripper=1.0)
    b = ex.Waypoint(t=20, xyz=np.array([1.0, 2, 3]), quat=ex.axis_angle_quat([0, 0, 1], 90), gripper=0.0)
    np.testing.assert_allclose(ex.interpolate([a, b], 0), [0, 0, 0, 1, 0, 0, 0, 1])  # before the first: held
    np.testing.assert_allclose(ex.interpolate([a, b], 15), [0.5, 1, 1.5, *ex.axis_angle_quat([0, 0, 1], 45), 0.5])
    np.testing.assert_allclose(ex.interpolate([a, b], 30), [1, 2, 3, *b.quat, 0])  # after the last: held


def test_env_quaternion_helpers_agree_with_the_experts():
    """The env composes ee frames with MuJoCo's quaternion routines, the experts plan with their own."""
    from lerobot_flowpolicies.envs import aloha_3d

    rng = np.random.default_rng(0)
    for _ in range(5):
        a, b = (q / np.linalg.norm(q) for q in rng.normal(size=(2, 4)))
        v = rng.normal(size=3)
        np.testing.assert_allclose(aloha_3d._quat_mul(a, b), ex.quat_mul(a, b), atol=1e-12)
        np.testing.assert_array_equal(aloha_3d._quat_conj(a), ex.quat_conj(a))
        np.testing.assert_allclose(aloha_3d._rotate(a, v), ex.rotate(a, v), atol=1e-12)
