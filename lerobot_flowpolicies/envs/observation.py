"""The observation dict every 3D env emits, built from rendered camera frames in one place."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from lerobot_flowpolicies.envs.cameras import CameraFrame
from lerobot_flowpolicies.integration.keys import env_depth_key
from lerobot_flowpolicies.spatial.geometry import point_cloud_numpy


def camera_observation(
    frames: dict[str, CameraFrame],
    cameras: tuple[str, ...],
    num_points: int,
    bounds: tuple,
    zfar: float,
    geom_body_ids: np.ndarray | None = None,
    rgb: bool = True,
) -> tuple[dict, np.ndarray | None]:
    """RGB, depth, calibration and the cropped FPS point cloud; plus each point's body id when
    ``geom_body_ids`` (model.geom_bodyid) is given and the frames carry segmentation.

    ``rgb=False`` (frames rendered without the RGB pass): no "pixels" entry, so nothing downstream can
    read a blank image as if it were one; the cloud keeps its (N, 6) layout with colour columns 0 (the
    sampling only looks at xyz, so the points are the same).
    """
    if rgb:
        colors = [frames[c].rgb.astype(np.float32) / 255.0 for c in cameras]
    else:
        colors = [np.zeros((*frames[c].depth.shape, 3), np.float32) for c in cameras]
    if geom_body_ids is not None:
        body_of_geom = np.append(geom_body_ids, -1)  # segmentation -1 (no geom) -> body -1
        colors = [
            np.concatenate([col, body_of_geom[frames[c].segmentation][..., None].astype(np.float32)], -1)
            for col, c in zip(colors, cameras, strict=True)
        ]
    cloud, mask = point_cloud_numpy(
        [frames[c].depth for c in cameras],
        [frames[c].intrinsics for c in cameras],
        [frames[c].extrinsics for c in cameras],
        num_points,
        colors=colors,
        bounds_min=bounds[0],
        bounds_max=bounds[1],
        zfar=zfar,
    )
    if not mask.any():  # the cloud would be num_points copies of one out-of-box point
        raise ValueError(
            f"point_cloud: expected >= 1 depth point of cameras {list(cameras)} inside the crop box {list(bounds[0])} "
            f".. {list(bounds[1])}, found 0; check --env.point_cloud_bounds_min/max (world metres) and --env.cameras"
        )
    body_ids = None
    if geom_body_ids is not None:
        body_ids = cloud[:, 6].astype(np.int64)
        cloud = cloud[:, :6]
    obs = {"pixels": {c: frames[c].rgb for c in cameras}} if rgb else {}
    obs["point_cloud"] = cloud
    for c in cameras:
        obs[env_depth_key(c)] = frames[c].depth[..., None]
        obs[f"intrinsics.{c}"] = frames[c].intrinsics
        obs[f"extrinsics.{c}"] = frames[c].extrinsics
    return obs, body_ids


def camera_observation_space(
    cameras: tuple[str, ...],
    height: int,
    width: int,
    num_points: int,
    state_dim: int,
    ee_pose_dim: int,
    rgb: bool = True,
) -> spaces.Dict:
    """The gym space of :func:`camera_observation`'s dict plus the env's ``agent_pos`` and ``ee_pose``;
    no "pixels" without the RGB pass (``rgb=False``), as in the dict itself."""
    obs = {}
    if rgb:
        obs["pixels"] = spaces.Dict({c: spaces.Box(0, 255, (height, width, 3), np.uint8) for c in cameras})
    obs["agent_pos"] = spaces.Box(-np.inf, np.inf, (state_dim,), np.float64)
    obs["point_cloud"] = spaces.Box(-np.inf, np.inf, (num_points, 6), np.float32)
    obs["ee_pose"] = spaces.Box(-np.inf, np.inf, (ee_pose_dim,), np.float32)
    for c in cameras:
        obs[env_depth_key(c)] = spaces.Box(0, np.inf, (height, width, 1), np.float32)
        obs[f"intrinsics.{c}"] = spaces.Box(-np.inf, np.inf, (3, 3), np.float32)
        obs[f"extrinsics.{c}"] = spaces.Box(-np.inf, np.inf, (4, 4), np.float32)
    return spaces.Dict(obs)
