"""Exact 3D scene flow from simulator body poses: each point is attached to its body (docs/design.md).

A point p seen at frame t on body b has body-frame coordinates q = R_b(t)^T (p - x_b(t)); at frame
t+k it is at R_b(t+k) q + x_b(t+k). Points on no body (id -1) are treated as static.
"""

from __future__ import annotations

import numpy as np
import torch

from lerobot_flowpolicies.spatial.geometry import farthest_point_sampling


def split_poses(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., nbody, 12) -> positions (..., nbody, 3), rotations (..., nbody, 3, 3)."""
    return poses[..., :3], poses[..., 3:12].reshape(poses.shape[:-1] + (3, 3))


def to_body_frame(points: np.ndarray, body_ids: np.ndarray, poses: np.ndarray) -> np.ndarray:
    pos, rot = split_poses(poses)
    ids = np.where(body_ids < 0, 0, body_ids)
    local = np.einsum("mji,mj->mi", rot[ids], points - pos[ids])
    return np.where((body_ids < 0)[:, None], points, local)


def from_body_frame(local: np.ndarray, body_ids: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """local (M, 3), poses (K, nbody, 12) -> world positions (K, M, 3)."""
    pos, rot = split_poses(poses)
    ids = np.where(body_ids < 0, 0, body_ids)
    world = np.einsum("kmij,mj->kmi", rot[:, ids], local) + pos[:, ids]
    return np.where((body_ids < 0)[None, :, None], local[None], world)


def select_query_points(point_cloud_xyz: np.ndarray, num_queries: int) -> np.ndarray:
    """Deterministic FPS indices on one frame's cloud: the very rule the policy uses at inference."""
    idx, _ = farthest_point_sampling(
        torch.as_tensor(point_cloud_xyz[None, :, :3], dtype=torch.float32), num_queries
    )
    return idx[0].numpy()


def tracked_points(points: np.ndarray, body_ids: np.ndarray, poses: np.ndarray, t0: int = 0) -> np.ndarray:
    """Where ``points`` (M, 3), seen at frame t0 on bodies ``body_ids``, are at every frame of ``poses``
    (K, nbody, 12): (K, M, 3). Exact tracking, the recorder's --flow_query_points=tracked."""
    return from_body_frame(to_body_frame(points, body_ids, poses[t0]), body_ids, poses)


def scene_flow_labels(
    points: np.ndarray, body_ids: np.ndarray, episode_poses: np.ndarray, t: int, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-step displacements (horizon, M, 3) of ``points`` seen at frame t, and validity (horizon, M).

    Step k (1-based) is q(t+k) - q(t+k-1); steps past the episode's last frame are zero with
    validity 0 (the recorder's padding rule).
    """
    num_frames = episode_poses.shape[0]
    local = to_body_frame(points, body_ids, episode_poses[t])
    last = min(t + horizon, num_frames - 1)
    future = from_body_frame(local, body_ids, episode_poses[t : last + 1])  # (last - t + 1, M, 3)
    steps = np.diff(future, axis=0)
    displacements = np.zeros((horizon, len(points), 3), dtype=np.float32)
    valid = np.zeros((horizon, len(points)), dtype=np.float32)
    displacements[: len(steps)] = steps
    valid[: len(steps)] = 1.0
    return displacements, valid
