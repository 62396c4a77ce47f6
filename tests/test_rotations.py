"""spatial.rotations against hand-computed values: the (w, x, y, z) convention, products, inverses and vector
rotations (to the bit against MuJoCo's own routines), poses, slerp, matrix <-> quaternion near and at
180 degrees, and the 6D representation; plus the ALOHA experts' uses of them."""

import math

import mujoco
import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose, assert_array_equal
from torch.testing import assert_close

from lerobot_flowpolicies.data import experts_aloha as ex
from lerobot_flowpolicies.spatial.rotations import (
    canonical_quaternion,
    matrix_to_quaternion,
    orthonormalize_rotation_6d,
    parent_pose,
    pose_in_frame,
    quaternion_conjugate,
    quaternion_from_axis_angle,
    quaternion_multiply,
    quaternion_rotate,
    quaternion_slerp,
    quaternion_to_6d,
    quaternion_to_matrix,
    rotation_6d_to_matrix,
    rotation_6d_to_quaternion,
    rotation_matrix_to_6d,
)

S = math.sqrt(0.5)
RZ90 = [[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z


def _about_z(degrees: float) -> np.ndarray:
    return quaternion_from_axis_angle([0, 0, 1], degrees)


def _random_unit_quaternions(seed: int, n: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _axis_angle(axis, angle: float) -> torch.Tensor:
    """(w, x, y, z) of a rotation by ``angle`` radians about ``axis``, in float64."""
    n = torch.tensor(axis, dtype=torch.float64)
    n = n / n.norm()
    return torch.cat([torch.tensor([math.cos(angle / 2)], dtype=torch.float64), math.sin(angle / 2) * n])


def _half_turn(axis) -> torch.Tensor:
    """R = 2 n n^T - QI, the 180-degree rotation about unit n, exact in float64."""
    n = torch.tensor(axis, dtype=torch.float64)
    n = n / n.norm()
    return 2 * torch.outer(n, n) - torch.eye(3, dtype=torch.float64)


# -- matrix_to_quaternion --------------------------------------------------------------------------
def test_identity_and_quarter_turns_hand_computed():
    assert matrix_to_quaternion(torch.eye(3)).tolist() == [1.0, 0.0, 0.0, 0.0]
    # 90 degrees about z: R = [[0, -1, 0], [1, 0, 0], [0, 0, 1]] -> (cos 45, 0, 0, sin 45)
    r = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    s = math.sqrt(0.5)
    assert_close(matrix_to_quaternion(r), torch.tensor([s, 0, 0, s]))
    # -90 degrees about x: the w >= 0 convention keeps w positive and flips the axis instead
    r = torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    assert_close(matrix_to_quaternion(r), torch.tensor([s, -s, 0, 0]))


@pytest.mark.parametrize(
    ("axis", "expected"),
    [
        ((1, 0, 0), (0, 1, 0, 0)),
        ((0, 1, 0), (0, 0, 1, 0)),
        ((0, 0, 1), (0, 0, 0, 1)),
        ((0, 0, -1), (0, 0, 0, 1)),  # the same rotation as about +z: one quaternion for it
        ((1, 1, 0), (0, math.sqrt(0.5), math.sqrt(0.5), 0)),
        (
            (1, -1, 0),
            (0, math.sqrt(0.5), -math.sqrt(0.5), 0),
        ),  # 4 x^2 = 4 y^2 = 2 tie: the first (x) is positive
        # n = (0.6, 0, -0.8): 4 w^2 = 1 + trace = 0, 4 x^2 = 1.44, 4 z^2 = 2.56 -> z is the pivot and comes out
        # positive: (0, -0.6, 0, 0.8), i.e. -n, the same half turn
        ((0.6, 0, -0.8), (0, -0.6, 0, 0.8)),
    ],
)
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
        assert_close(q, torch.tensor(expected, dtype=dtype), atol=1e-6, rtol=0)
        assert q[0] == 0  # exactly: the pivot candidate's w is (m_zy - m_yz) / (4 x), and R is symmetric


@pytest.mark.parametrize("delta", [1e-2, 1e-4, 1e-6])
def test_float32_rotations_just_short_of_a_half_turn_stay_accurate(delta):
    """Where 1 + trace(R) is ~delta^2 / 4 the trace formula for w loses every digit in float32; the
    best-conditioned candidate keeps the quaternion to float32 precision."""
    axis = (0.3, -0.5, 0.8)
    expected = _axis_angle(axis, math.pi - delta)  # w = sin(delta / 2) > 0
    r = quaternion_to_matrix(expected).to(torch.float32)
    q = matrix_to_quaternion(r)
    assert_close(q.double(), expected, atol=2e-6, rtol=0)
    assert q[0] >= 0
    assert_close(quaternion_to_matrix(q), r, atol=2e-6, rtol=0)


def test_batched_round_trip_from_random_quaternions_lands_on_the_w_nonnegative_one():
    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(4, 5, 4, generator=g, dtype=torch.float64), dim=-1)
    q[0, 0] = _axis_angle((1, 2, 3), math.pi)  # a half turn in the batch
    back = matrix_to_quaternion(quaternion_to_matrix(q))
    assert back.shape == (4, 5, 4) and (back[..., 0] >= 0).all()
    canonical = torch.where(q[..., :1] < 0, -q, q)
    assert_close(back[1:], canonical[1:], atol=1e-12, rtol=0)
    # the half turn: the function's sign rule, the largest component (z, 3 / sqrt(14)) positive
    assert_close(back[0, 0], torch.tensor([0, 1, 2, 3], dtype=torch.float64) / math.sqrt(14))


# -- the (w, x, y, z) convention --------------------------------------------------------------------
def test_quaternions_are_scalar_first():
    """(cos 45, 0, 0, sin 45) is 90 degrees about z; the identity written (x, y, z, w) = (0, 0, 0, 1) and
    read scalar-first is a half turn about z: the mistake this convention guards against."""
    assert_close(quaternion_to_matrix(torch.tensor([S, 0, 0, S])), torch.tensor(RZ90))
    half_turn_z = torch.tensor([[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]])
    assert_close(quaternion_to_matrix(torch.tensor([0.0, 0, 0, 1])), half_turn_z)
    assert_allclose(quaternion_rotate([S, 0, 0, S], [1.0, 0, 0]), [0, 1, 0], atol=1e-15)


def test_matches_scipy_after_reordering_to_its_scalar_last_order():
    rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    q = _random_unit_quaternions(1, 50)
    xyzw = q[:, [1, 2, 3, 0]]
    matrices = quaternion_to_matrix(torch.from_numpy(q)).numpy()
    assert_allclose(matrices, rotation.from_quat(xyzw).as_matrix(), atol=1e-12)
    v = np.random.default_rng(2).normal(size=(50, 3))
    assert_allclose(quaternion_rotate(q, v), rotation.from_quat(xyzw).apply(v), atol=1e-12)
    # scipy's a * b is also "b first"; its quaternions come back scalar last
    ab = (rotation.from_quat(xyzw[:25]) * rotation.from_quat(xyzw[25:])).as_quat()[:, [3, 0, 1, 2]]
    ours = quaternion_multiply(q[:25], q[25:])
    assert_allclose(canonical_quaternion(ours), canonical_quaternion(ab), atol=1e-12)


# -- numpy algebra ----------------------------------------------------------------------------------
QI, QJ, QK, ONE = (np.eye(4)[i] for i in (1, 2, 3, 0))  # i, j, k, 1


def test_quaternion_multiply_is_the_hamilton_product():
    assert_array_equal(quaternion_multiply(QI, QJ), QK)
    assert_array_equal(quaternion_multiply(QJ, QI), -QK)
    assert_array_equal(quaternion_multiply(QJ, QK), QI)
    assert_array_equal(quaternion_multiply(QK, QI), QJ)
    assert_array_equal(quaternion_multiply(QI, QI), -ONE)
    # (1 + 2i + 3j + 4k)(5 + 6i + 7j + 8k) = -60 + 12i + 30j + 24k
    assert_array_equal(quaternion_multiply([1.0, 2, 3, 4], [5.0, 6, 7, 8]), [-60, 12, 30, 24])
    q = np.array([1.0, 2, 3, 4])
    assert_array_equal(quaternion_conjugate(q), [1, -2, -3, -4])
    assert_array_equal(quaternion_multiply(q, quaternion_conjugate(q)), [30, 0, 0, 0])  # |q|^2
    # batched: row by row, broadcasting a single quaternion
    assert_array_equal(quaternion_multiply(np.stack([QI, QJ]), QK), np.stack([-QJ, QI]))


def test_composition_applies_the_right_factor_first():
    """a = 90 deg about z, b = 90 deg about x. (a b) y: b takes y to z, a keeps z. (b a) y: a takes y to -x,
    b keeps -x."""
    a, b = np.array([S, 0, 0, S]), np.array([S, S, 0, 0])
    y = np.array([0.0, 1, 0])
    assert_allclose(quaternion_rotate(quaternion_multiply(a, b), y), [0, 0, 1], atol=1e-15)
    assert_allclose(quaternion_rotate(quaternion_multiply(b, a), y), [-1, 0, 0], atol=1e-15)
    # a b = (1/2)(1 + i + j + k): 120 degrees about (1, 1, 1)
    assert_allclose(quaternion_multiply(a, b), [0.5, 0.5, 0.5, 0.5], atol=1e-15)


def test_conjugate_is_the_inverse_rotation():
    q = quaternion_from_axis_angle([0.2, -0.4, 0.9], 73.0)
    assert_allclose(quaternion_multiply(q, quaternion_conjugate(q)), ONE, atol=1e-15)
    v = np.array([0.3, -1.2, 2.0])
    assert_allclose(quaternion_rotate(quaternion_conjugate(q), quaternion_rotate(q, v)), v, atol=1e-15)


@pytest.mark.parametrize(
    ("axis", "v", "expected"),
    [
        ((0, 0, 1), (1.0, 0, 0), (0, 1, 0)),  # 90 about z: x -> y
        ((0, 1, 0), (1.0, 0, 0), (0, 0, -1)),  # 90 about y: x -> -z
        ((1, 0, 0), (0.0, 1, 0), (0, 0, 1)),  # 90 about x: y -> z
    ],
)
def test_quarter_turns_of_unit_vectors(axis, v, expected):
    assert_allclose(quaternion_rotate(quaternion_from_axis_angle(axis, 90), v), expected, atol=1e-15)


def test_half_turns_with_w_about_zero():
    """cos(90 deg) = 6e-17, not 0: the half turns still reverse the perpendicular vectors to 1e-15."""
    for axis, v in (((0, 0, 1), (1.0, 2, 0)), ((1, 0, 0), (0.0, 1, -3)), ((1, 1, 0), (1.0, -1, 0))):
        q = quaternion_from_axis_angle(axis, 180)
        assert 0 < q[0] < 1e-16
        assert_allclose(quaternion_rotate(q, v), -np.asarray(v), atol=1e-15)
        assert_allclose(quaternion_rotate(q, axis), axis, atol=1e-15)  # the axis stays
    # 120 degrees about (1, 1, 1) permutes the axes: x -> y -> z -> x
    q = quaternion_from_axis_angle([1, 1, 1], 120)
    assert_allclose(quaternion_rotate(q, [1.0, 0, 0]), [0, 1, 0], atol=1e-15)
    assert_allclose(quaternion_rotate(q, [0.0, 0, 1]), [1, 0, 0], atol=1e-15)


def test_product_and_rotation_are_mujocos_to_the_bit():
    """The env composes its ee frames with these: byte-identical observations need MuJoCo's arithmetic."""
    qs = _random_unit_quaternions(0, 300)
    vs = np.random.default_rng(1).normal(size=(300, 3))
    for a, b, v in zip(qs[:150], qs[150:], vs, strict=False):
        out = np.empty(4)
        mujoco.mju_mulQuat(out, a, b)
        assert_array_equal(quaternion_multiply(a, b), out)
        out = np.empty(3)
        mujoco.mju_rotVecQuat(out, v, a)
        assert_array_equal(quaternion_rotate(a, v), out)
    # batched = one by one
    one_by_one = [quaternion_rotate(q, v) for q, v in zip(qs, vs, strict=True)]
    assert_array_equal(quaternion_rotate(qs, vs), np.stack(one_by_one))
    # MuJoCo's shortcuts, down to the signs of zeros: a zero vector gives +0, the identity copies
    for q, v in (((S, S, 0, 0), (-0.0, 0.0, -0.0)), ((1.0, 0, 0, 0), (-0.0, 2.0, -0.0))):
        out = np.empty(3)
        mujoco.mju_rotVecQuat(out, np.array(v), np.array(q))
        assert quaternion_rotate(q, v).tobytes() == out.tobytes()


def test_rotation_agrees_with_the_matrix():
    q = quaternion_from_axis_angle([1, 1, 1], 120)
    r = quaternion_to_matrix(torch.from_numpy(q)).numpy()
    v = np.array([0.3, -1.2, 2.0])
    assert_allclose(quaternion_rotate(q, v), r @ v, atol=1e-12)


def test_axis_angle_hand_computed():
    assert_allclose(quaternion_from_axis_angle([0, 0, 2], 90), [S, 0, 0, S])  # axis normalised
    assert_allclose(quaternion_from_axis_angle([0, -1, 0], -60), [math.cos(math.pi / 6), 0, 0.5, 0])
    assert_array_equal(quaternion_from_axis_angle([1, 0, 0], 0), ONE)


def test_canonical_quaternion_numpy_and_torch():
    q = np.array([[-0.5, 0.5, -0.5, 0.5], [0.5, -0.5, 0.5, -0.5], [0.0, 0, 0, -1]])
    expected = [[0.5, -0.5, 0.5, -0.5], [0.5, -0.5, 0.5, -0.5], [0.0, 0, 0, -1]]  # w = 0: left as it is
    assert_array_equal(canonical_quaternion(q), expected)
    assert_array_equal(canonical_quaternion(q[0]), expected[0])
    assert_close(canonical_quaternion(torch.from_numpy(q)), torch.tensor(expected).double())


def test_slerp_hand_computed_shortest_path_and_near_identical_branch():
    q0, q90 = _about_z(0), _about_z(90)
    assert_allclose(quaternion_slerp(q0, q90, 0.0), q0, atol=1e-15)
    assert_allclose(quaternion_slerp(q0, q90, 1.0), q90, atol=1e-15)
    assert_allclose(quaternion_slerp(q0, q90, 0.5), _about_z(45), atol=1e-15)
    assert_allclose(quaternion_slerp(q0, q90, 0.25), _about_z(22.5), atol=1e-15)
    # -q90 is the same rotation: slerp takes the short way (45 degrees), not the 315-degree long one
    assert_allclose(quaternion_slerp(q0, -q90, 0.5), _about_z(45), atol=1e-15)
    # halfway to a half turn (q . q180 = cos 90 deg = 6e-17): a quarter turn
    q180 = _about_z(180)
    assert_allclose(quaternion_slerp(q0, q180, 0.5), q90, atol=1e-15)
    # inputs need not be unit; nearly equal ones go through the normalised linear branch
    tiny = quaternion_from_axis_angle([1, 0, 0], 0.01)
    out = quaternion_slerp(2 * q0, tiny, 0.5)
    assert_allclose(out, quaternion_from_axis_angle([1, 0, 0], 0.005), atol=1e-9)
    assert np.linalg.norm(out) == pytest.approx(1.0, abs=1e-15)


def test_pose_in_frame_and_parent_pose_hand_computed():
    """A frame at (1, 0, 0) turned 90 deg about z; a child 0.5 m along the frame's x, unrotated in it."""
    frame_p, frame_q = np.array([1.0, 0, 0]), np.array([S, 0, 0, S])
    child_p, child_q = np.array([1.0, 0.5, 0]), frame_q  # the frame's x is the world's y
    p, q = pose_in_frame(frame_p, frame_q, child_p, child_q)
    assert_allclose(p, [0.5, 0, 0], atol=1e-15)
    assert_allclose(q, ONE, atol=1e-15)
    p, q = parent_pose(child_p, child_q, [0.5, 0, 0], ONE)
    assert_allclose(p, frame_p, atol=1e-15)
    assert_allclose(q, frame_q, atol=1e-15)
    # round trip with a rotated offset
    rng = np.random.default_rng(2)
    frame_q = quaternion_from_axis_angle(rng.normal(size=3), 131.0)
    child_p, child_q = rng.normal(size=3), quaternion_from_axis_angle(rng.normal(size=3), -47.0)
    offset_p, offset_q = pose_in_frame(frame_p, frame_q, child_p, child_q)
    p, q = parent_pose(child_p, child_q, offset_p, offset_q)
    assert_allclose(p, frame_p, atol=1e-14)
    assert_allclose(q, frame_q, atol=1e-15)


# -- torch: 6D ------------------------------------------------------------------------------------
def test_rotation_6d_hand_computed():
    rz90 = torch.tensor(RZ90)
    assert_close(rotation_matrix_to_6d(rz90), torch.tensor([0.0, 1, 0, -1, 0, 0]))  # two columns
    assert_close(quaternion_to_6d(torch.tensor([S, 0, 0, S])), torch.tensor([0.0, 1, 0, -1, 0, 0]))
    assert_close(rotation_6d_to_matrix(rotation_matrix_to_6d(rz90)), rz90)
    # Gram-Schmidt: (2, 0, 0), (1, 1, 0) -> x, y, and z = x cross y
    messy = torch.tensor([2.0, 0, 0, 1, 1, 0])
    assert_close(rotation_6d_to_matrix(messy), torch.eye(3))
    assert_close(orthonormalize_rotation_6d(messy), torch.tensor([1.0, 0, 0, 0, 1, 0]))
    assert_close(rotation_6d_to_quaternion(messy), torch.tensor([1.0, 0, 0, 0]))
    assert_close(rotation_6d_to_quaternion(torch.tensor([0.0, 1, 0, -1, 0, 0])), torch.tensor([S, 0, 0, S]))


def test_rotation_6d_round_trip():
    q = torch.randn(200, 4, generator=torch.Generator().manual_seed(0))
    q = canonical_quaternion(torch.nn.functional.normalize(q, dim=-1))
    back = rotation_6d_to_quaternion(quaternion_to_6d(q))
    assert_close(back, q, atol=1e-5, rtol=0)
    r6 = quaternion_to_6d(q)
    assert_close(orthonormalize_rotation_6d(r6), r6, atol=1e-5, rtol=0)


# -- the ALOHA experts -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("arm", "offset", "degrees"),
    [
        (0, (1.0, 0.0), 0.0),
        (0, (1.0, 1.0), 45.0),
        (0, (0.0, 1.0), 90.0),
        (0, (1.0, -1.0), -45.0),
        (1, (-1.0, 0.0), 0.0),
        (1, (-1.0, -1.0), 45.0),
        (1, (-1.0, 1.0), -45.0),
    ],
)
def test_yaw_towards_turns_the_arms_forward_direction_onto_the_target(arm, offset, degrees):
    target = np.array([*(ex.ARM_BASE_XY[arm] + np.array(offset)), 0.3])
    q = ex.yaw_towards(arm, target)
    assert_allclose(q, _about_z(degrees), atol=1e-12)
    forward = np.array([*ex.ARM_FORWARD_XY[arm], 0.0])
    towards = np.array([*offset, 0.0]) / np.linalg.norm(offset)
    assert_allclose(quaternion_rotate(q, forward), towards, atol=1e-12)


def test_interpolate_is_linear_in_position_and_gripper_and_slerps_the_orientation():
    a = ex.Waypoint(t=10, xyz=np.array([0.0, 0, 0]), quat=_about_z(0), gripper=1.0)
    b = ex.Waypoint(t=20, xyz=np.array([1.0, 2, 3]), quat=_about_z(90), gripper=0.0)
    assert_allclose(ex.interpolate([a, b], 0), [0, 0, 0, 1, 0, 0, 0, 1])  # before the first: held
    assert_allclose(ex.interpolate([a, b], 15), [0.5, 1, 1.5, *_about_z(45), 0.5])
    assert_allclose(ex.interpolate([a, b], 30), [1, 2, 3, *b.quat, 0])  # after the last: held


def test_quaternion_sign_alignment_and_normalisation_by_hand():
    from lerobot_flowpolicies.spatial.rotations import align_quaternion_signs, normalize_quaternions

    ref = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    q = torch.tensor([[-0.6, 0.8, 0.0, 0.0], [0.0, 0.6, 0.8, 0.0]])  # dots -0.6 (flipped), 0.6 (kept)
    assert torch.equal(
        align_quaternion_signs(q, ref), torch.tensor([[0.6, -0.8, 0.0, 0.0], [0.0, 0.6, 0.8, 0.0]])
    )
    orthogonal = torch.tensor([[0.0, 0.0, 1.0, 0.0]])  # dot 0: kept as it is
    assert torch.equal(align_quaternion_signs(orthogonal, ref[:1]), orthogonal)
    mean = torch.tensor([[0.5, 0.5, 0.5, 0.5], [3.0, 0.0, 4.0, 0.0]]) * 0.5  # norms 0.5, 2.5
    torch.testing.assert_close(
        normalize_quaternions(mean), torch.tensor([[0.5, 0.5, 0.5, 0.5], [0.6, 0.0, 0.8, 0.0]])
    )
    assert torch.equal(normalize_quaternions(torch.zeros(1, 4)), torch.zeros(1, 4))  # no division by zero
