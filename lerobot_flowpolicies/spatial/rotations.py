"""Every rotation and quaternion function of the package, with one convention.

Quaternions are (w, x, y, z), scalar first: MuJoCo's order, and the order of ``observation.ee_pose`` and
of ALOHA's end-effector actions (scipy and ROS use (x, y, z, w); reorder before calling). Products are
Hamilton's, ``quaternion_multiply(a, b)`` rotates by b first, then by a; rotations act on vectors
(a body's quaternion maps body coordinates to world coordinates). q and -q are the same rotation;
``canonical_quaternion`` picks the one with w >= 0.

Two halves, because two kinds of callers need them:

- numpy, float64, for the sim and the scripted experts: quaternion algebra and rigid poses. The
  product and the vector rotation are MuJoCo's ``mju_mulQuat`` and ``mju_rotVecQuat`` to the bit
  (same operations in the same order), so the envs read the same end-effector frames MuJoCo would.
- torch, batched, for the policies: quaternion <-> matrix <-> the continuous 6D representation
  (the matrix's first two columns, Zhou et al. 2019), differentiable and device-agnostic.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

# -- numpy: quaternion algebra and poses (float64) -------------------------------------------------


def quaternion_multiply(a, b) -> np.ndarray:
    """Hamilton product a * b of (..., 4) quaternions: the rotation b followed by a."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    w1, x1, y1, z1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w2, x2, y2, z2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quaternion_conjugate(q) -> np.ndarray:
    """(w, -x, -y, -z): the inverse rotation of a unit quaternion."""
    q = np.asarray(q, np.float64)
    return np.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def quaternion_rotate(q, v) -> np.ndarray:
    """Rotate (..., 3) vectors ``v`` by unit (..., 4) quaternions ``q``: v + 2 u x (w v + u x v), u = xyz.

    MuJoCo's shortcuts included (a zero vector gives +0, the identity copies ``v``), so even the signs of
    zeros match ``mju_rotVecQuat``.
    """
    q, v = np.asarray(q, np.float64), np.asarray(v, np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    t0 = w * v0 + y * v2 - z * v1
    t1 = w * v1 + z * v0 - x * v2
    t2 = w * v2 + x * v1 - y * v0
    out = np.stack([v0 + 2 * (y * t2 - z * t1), v1 + 2 * (z * t0 - x * t2), v2 + 2 * (x * t1 - y * t0)], -1)
    zero_v = ((v0 == 0) & (v1 == 0) & (v2 == 0))[..., None]
    identity = ((w == 1) & (x == 0) & (y == 0) & (z == 0))[..., None]
    return np.where(zero_v, 0.0, np.where(identity, v, out))


def quaternion_from_axis_angle(axis, degrees: float) -> np.ndarray:
    """Unit quaternion of a rotation by ``degrees`` about ``axis`` (any length but zero)."""
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    half = np.deg2rad(degrees) / 2.0
    return np.concatenate([[np.cos(half)], np.sin(half) * axis])


def quaternion_slerp(q0, q1, s: float) -> np.ndarray:
    """Constant-speed interpolation from ``q0`` (s = 0) to ``q1`` (s = 1) along the shorter arc.

    Inputs are normalised first; nearly equal ones (cos < 0.9995 apart) are interpolated linearly and
    renormalised, where sin(theta) would divide by almost zero.
    """
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)


def pose_in_frame(frame_pos, frame_quat, pos, quat) -> tuple[np.ndarray, np.ndarray]:
    """A world pose (pos, quat) expressed in the world frame (frame_pos, frame_quat): frame^-1 * pose."""
    inv = quaternion_conjugate(frame_quat)
    return quaternion_rotate(inv, np.asarray(pos) - frame_pos), quaternion_multiply(inv, quat)


def parent_pose(child_pos, child_quat, offset_pos, offset_quat) -> tuple[np.ndarray, np.ndarray]:
    """World pose of a frame whose child, at (offset_pos, offset_quat) in it, is at (child_pos, child_quat).

    child = parent * offset, so parent = child * offset^-1. The quaternion is not renormalised.
    """
    quat = quaternion_multiply(child_quat, quaternion_conjugate(offset_quat))
    return child_pos - quaternion_rotate(quat, offset_pos), quat


# -- either: one quaternion per rotation ------------------------------------------------------------


def canonical_quaternion(q):
    """q or -q, whichever has w >= 0 (numpy arrays or tensors, (..., 4)): the same rotation, one sign."""
    if isinstance(q, Tensor):
        return torch.where(q[..., :1] < 0, -q, q)
    q = np.asarray(q)
    return np.where(q[..., :1] < 0, -q, q)


def align_quaternion_signs(q: Tensor, reference: Tensor) -> Tensor:
    """q or -q (wxyz, (..., 4)), whichever has a non-negative dot product with ``reference``: the same
    rotations, signed so that averaging them with the reference does not cancel them out."""
    return torch.where((q * reference).sum(-1, keepdim=True) < 0, -q, q)


def normalize_quaternions(q: Tensor, eps: float = 1e-8) -> Tensor:
    """(..., 4) scaled to unit norm (a mean of unit quaternions is shorter than 1)."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


# -- torch: matrices and the 6D representation (batched) ---------------------------------------------


def quaternion_to_matrix(quat_wxyz: Tensor) -> Tensor:
    """(..., 4) quaternions (normalised here) -> (..., 3, 3) rotation matrices."""
    q = torch.nn.functional.normalize(quat_wxyz, dim=-1)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(rotation: Tensor) -> Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions with w >= 0.

    Picks, per matrix, the best-conditioned of the four closed-form candidates (Shepperd's method),
    so it is accurate near 180-degree rotations too.
    """
    m = rotation
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # 4 * |component|^2 for w, x, y, z
    sq = torch.stack([1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1)
    best = sq.argmax(dim=-1, keepdim=True)
    r = torch.sqrt(sq.clamp_min(1e-12))  # 2 * |component|
    candidates = torch.stack(
        [
            torch.stack(
                [
                    r[..., 0] ** 2,
                    m[..., 2, 1] - m[..., 1, 2],
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] - m[..., 0, 1],
                ],
                -1,
            )
            / (2 * r[..., 0:1]),
            torch.stack(
                [
                    m[..., 2, 1] - m[..., 1, 2],
                    r[..., 1] ** 2,
                    m[..., 1, 0] + m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                ],
                -1,
            )
            / (2 * r[..., 1:2]),
            torch.stack(
                [
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] + m[..., 0, 1],
                    r[..., 2] ** 2,
                    m[..., 2, 1] + m[..., 1, 2],
                ],
                -1,
            )
            / (2 * r[..., 2:3]),
            torch.stack(
                [
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 2, 1] + m[..., 1, 2],
                    r[..., 3] ** 2,
                ],
                -1,
            )
            / (2 * r[..., 3:4]),
        ],
        dim=-2,
    )  # (..., 4 candidates, 4)
    quat = torch.gather(candidates, -2, best[..., None].expand(best.shape[:-1] + (1, 4))).squeeze(-2)
    return canonical_quaternion(torch.nn.functional.normalize(quat, dim=-1))


def rotation_matrix_to_6d(rotation: Tensor) -> Tensor:
    """First two columns of R (..., 3, 3) -> (..., 6): continuous, unlike quaternions (no q / -q jump)."""
    return torch.cat([rotation[..., :, 0], rotation[..., :, 1]], dim=-1)


def rotation_6d_to_matrix(rot6d: Tensor) -> Tensor:
    """Gram-Schmidt of (..., 6) -> (..., 3, 3): any 6 numbers (two independent columns) give a rotation."""
    a1, a2 = rot6d[..., :3], rot6d[..., 3:6]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def orthonormalize_rotation_6d(rot6d: Tensor) -> Tensor:
    """(..., 6) -> the 6D of the nearest-by-Gram-Schmidt rotation (a dataset's or a prediction's 6D)."""
    return rotation_matrix_to_6d(rotation_6d_to_matrix(rot6d))


def quaternion_to_6d(quat_wxyz: Tensor) -> Tensor:
    return rotation_matrix_to_6d(quaternion_to_matrix(quat_wxyz))


def rotation_6d_to_quaternion(rot6d: Tensor) -> Tensor:
    """(..., 6) -> (..., 4) unit quaternions with w >= 0."""
    return matrix_to_quaternion(rotation_6d_to_matrix(rot6d))
