"""3dfdp flow labels for real-robot data: a point tracker's 2D tracks lifted to 3D with depth + calibration.

On a real robot there is no simulator to say where each point goes, so (as in the 3D FDP paper's
real-world setup) a 2D point tracker (CoTracker, TAPIR, ...) follows pixels through each episode and
the tracks are lifted to world 3D with the recorded depth and the camera calibration. This module
turns those lifted tracks into exactly the columns `flowpolicies-record --scene_flow=true` writes:

    observation.scene_flow.query_points   (M, 3)       world xyz of the frame's query points
    observation.scene_flow.displacements  (T_f, M, 3)  step k (1-based): x(t+k) - x(t+k-1), metres
    observation.scene_flow.valid          (T_f, M)     1 where step k is known

Tracks: per episode an array (T, N, 2) of pixel coordinates (u along the width, v along the height,
integer values at pixel centres, the convention of `spatial/geometry.py`) at the stored image
resolution, and a visibility array (T, N) (the tracker's occlusion flag). Track a dense set of points
(e.g. a 30 x 30 grid on the first frame, N = 900): each frame's M query points are chosen among the
tracks visible there by the farthest point sampling the policy uses on its cloud at inference.

A track point is known at frame t when the tracker sees it, it falls inside the image and the depth
at its pixel (nearest pixel: no depth is invented across an edge) is a measurement. Step k of a query
is valid only while the point stays known at every frame t..t+k and t+k is inside the episode: the
first occlusion ends its label, so summing the valid steps always gives a true future position.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from lerobot_flowpolicies.integration import keys
from lerobot_flowpolicies.integration.processor_steps import check_depth_metres
from lerobot_flowpolicies.spatial import geometry
from lerobot_flowpolicies.spatial.calibration import load_calibration_file, parse_calibration

log = logging.getLogger(__name__)


class TrackError(ValueError):
    pass


def lift_tracks(
    tracks: np.ndarray,
    visible: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: np.ndarray,
    world_from_camera: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """2D tracks (T, N, 2) + visibility (T, N) + metric depth (T, H, W) -> world points (T, N, 3), known (T, N).

    The point at pixel (u, v) with depth z is K^-1 [u, v, 1] z in the camera (OpenCV axes), then
    world_from_camera maps it to the world. Unknown points are NaN.
    """
    tracks = np.asarray(tracks, dtype=np.float64)
    visible = np.asarray(visible).astype(bool)
    depth_m = np.asarray(depth_m, dtype=np.float64)
    if depth_m.ndim == 4 and depth_m.shape[1] == 1:
        depth_m = depth_m[:, 0]  # (T, 1, H, W) as LeRobot returns depth
    if tracks.ndim != 3 or tracks.shape[-1] != 2:
        raise TrackError(f"tracks must be (T, N, 2) pixel coordinates (u, v), got shape {tracks.shape}")
    t_len, n = tracks.shape[:2]
    if visible.shape != (t_len, n):
        raise TrackError(
            f"visibility must be (T, N) = {(t_len, n)} like the tracks, got shape {visible.shape}"
        )
    if depth_m.ndim != 3 or depth_m.shape[0] != t_len:
        raise TrackError(
            f"depth must be (T, H, W) with T = {t_len} frames like the tracks, got shape {depth_m.shape}"
        )
    h, w = depth_m.shape[1:]
    finite = np.isfinite(tracks).all(axis=-1)
    ui = np.rint(np.where(finite, tracks[..., 0], -1)).astype(np.int64)
    vi = np.rint(np.where(finite, tracks[..., 1], -1)).astype(np.int64)
    inside = finite & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    frame = np.broadcast_to(np.arange(t_len)[:, None], (t_len, n))
    z = np.where(inside, depth_m[frame, np.clip(vi, 0, h - 1), np.clip(ui, 0, w - 1)], 0.0)
    known = visible & inside & np.isfinite(z) & (z > 0)
    k = np.asarray(intrinsics, dtype=np.float64)
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    cam = np.stack([(tracks[..., 0] - cx) / fx * z, (tracks[..., 1] - cy) / fy * z, z], axis=-1)
    world = geometry.transform_points(
        torch.as_tensor(np.nan_to_num(cam), dtype=torch.float64),
        torch.as_tensor(world_from_camera, dtype=torch.float64),
    ).numpy()
    world[~known] = np.nan
    return world, known


def flow_labels_from_points(
    points: np.ndarray,
    known: np.ndarray,
    num_queries: int = 100,
    horizon: int = 16,
    bounds_min: Sequence[float] | None = None,
    bounds_max: Sequence[float] | None = None,
) -> dict[str, np.ndarray]:
    """Lifted tracks of one episode (T, N, 3) + known (T, N) -> the recorder's three label columns, per frame.

    Query candidates at frame t: tracks known at t (and inside the workspace box when given, as the
    policy's cropped cloud). Fewer than ``num_queries`` candidates: FPS's padding (the first query
    repeated) with validity 0, so such a query is never supervised.
    """
    points = np.asarray(points, dtype=np.float64)
    known = np.asarray(known).astype(bool)
    t_len, n = known.shape
    if points.shape != (t_len, n, 3):
        raise TrackError(
            f"points must be (T, N, 3) = {(t_len, n, 3)} like the known mask, got shape {points.shape}"
        )
    candidates = known.copy()
    if (bounds_min is None) != (bounds_max is None):
        raise TrackError("give both bounds_min and bounds_max, or neither")
    if bounds_min is not None:
        candidates &= geometry.crop_mask(
            torch.as_tensor(np.nan_to_num(points)), bounds_min, bounds_max
        ).numpy()
    query = np.zeros((t_len, num_queries, 3), dtype=np.float32)
    disp = np.zeros((t_len, horizon, num_queries, 3), dtype=np.float32)
    valid = np.zeros((t_len, horizon, num_queries), dtype=np.float32)
    filled = np.nan_to_num(points)
    idx_all, mask_all = geometry.farthest_point_sampling(
        torch.as_tensor(filled, dtype=torch.float32), num_queries, valid=torch.as_tensor(candidates)
    )
    idx_all, mask_all = idx_all.numpy(), mask_all.numpy()
    for t in range(t_len):
        idx, mask = idx_all[t], mask_all[t]
        query[t] = filled[t, idx]
        still_known = mask.copy()
        for k in range(1, horizon + 1):
            if t + k >= t_len:
                break
            still_known = still_known & known[t + k, idx]
            step = filled[t + k, idx] - filled[t + k - 1, idx]
            disp[t, k - 1] = np.where(still_known[:, None], step, 0.0)
            valid[t, k - 1] = still_known
    return {keys.FLOW_QUERY_POINTS: query, keys.FLOW_DISPLACEMENTS: disp, keys.FLOW_VALID: valid}


def _calibration_for(calibration: Mapping | str | Path, camera: str) -> tuple[np.ndarray, np.ndarray]:
    parsed = (
        parse_calibration(dict(calibration))
        if isinstance(calibration, Mapping)
        else load_calibration_file(calibration)
    )
    if camera not in parsed:
        raise TrackError(f"calibration has no camera {camera!r}; it has {sorted(parsed)}")
    return parsed[camera]["intrinsics"], parsed[camera]["extrinsics"]


def episode_depth_metres(dataset, episode: int, depth_key: str) -> np.ndarray:
    """Depth frames (T, H, W) of one episode in metres, decoded the way training decodes them."""
    ep = dataset.meta.episodes[episode]
    start, stop = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
    scale = keys.DEPTH_UNIT_SCALE[dataset.depth_output_unit]
    frames = []
    for i in range(start, stop):
        d = torch.as_tensor(dataset[i][depth_key]).float() * scale
        frames.append(
            check_depth_metres(d, f"{depth_key} (episode {episode}, frame {i - start})", "m")[0].numpy()
        )
    return np.stack(frames)


def add_flow_labels_from_tracks(
    dataset,
    tracks: Mapping[int, tuple[np.ndarray, np.ndarray]],
    camera: str,
    calibration: Mapping | str | Path,
    output_dir: str | Path,
    repo_id: str | None = None,
    num_queries: int = 100,
    horizon: int = 16,
    bounds_min: Sequence[float] | None = None,
    bounds_max: Sequence[float] | None = None,
):
    """A copy of ``dataset`` (a LeRobotDataset) with the three `observation.scene_flow.*` columns from tracks.

    ``tracks``: {episode index: (tracks (T, N, 2), visibility (T, N))} for every episode, T its length.
    ``calibration``: the calibration file (or its JSON object) for ``camera``. Videos are copied, not
    re-encoded; the new columns' stats are computed as LeRobot computes the recorder's.
    """
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from lerobot.datasets.dataset_tools import add_features
    from lerobot.datasets.io_utils import write_stats

    depth_key = keys.depth_key(camera)
    if depth_key not in dataset.meta.features:
        raise TrackError(
            f"dataset {dataset.repo_id!r} has no {depth_key!r} to lift tracks of camera {camera!r} with"
        )
    present = [k for k in keys.SCENE_FLOW_KEYS if k in dataset.meta.features]
    if present:
        raise TrackError(f"dataset {dataset.repo_id!r} already has flow labels {present}")
    missing = sorted(set(range(dataset.meta.total_episodes)) - set(tracks))
    if missing:
        raise TrackError(f"tracks are missing for episode(s) {missing} of {dataset.repo_id!r}")
    intrinsics, extrinsics = _calibration_for(calibration, camera)
    labels: dict[int, dict[str, np.ndarray]] = {}
    for ep in range(dataset.meta.total_episodes):
        track, vis = tracks[ep]
        depth = episode_depth_metres(dataset, ep, depth_key)
        if len(track) != len(depth):
            raise TrackError(f"episode {ep}: tracks cover {len(track)} frames, the episode has {len(depth)}")
        points, known = lift_tracks(track, vis, depth, intrinsics, extrinsics)
        labels[ep] = flow_labels_from_points(points, known, num_queries, horizon, bounds_min, bounds_max)
        log.info(
            "episode %d: %.0f%% of track points known, %.0f%% of label steps valid",
            ep,
            100 * known.mean(),
            100 * labels[ep][keys.FLOW_VALID].mean(),
        )

    shapes = {
        keys.FLOW_QUERY_POINTS: (num_queries, 3),
        keys.FLOW_DISPLACEMENTS: (horizon, num_queries, 3),
        keys.FLOW_VALID: (horizon, num_queries),
    }
    features = {
        name: (
            (lambda row, ep, i, name=name: labels[int(ep)][name][int(i)]),
            {"dtype": "float32", "shape": shape, "names": None},
        )
        for name, shape in shapes.items()
    }
    out = add_features(dataset, features, output_dir=output_dir, repo_id=repo_id or f"{dataset.repo_id}_flow")
    feats = {k: {"dtype": "float32", "shape": s} for k, s in shapes.items()}
    stats = aggregate_stats([compute_episode_stats(labels[ep], feats) for ep in sorted(labels)])
    write_stats({**out.meta.stats, **stats}, Path(output_dir))
    (Path(output_dir) / "meta" / "flowpolicies_flow_from_tracks.json").write_text(
        json.dumps(
            {
                "camera": camera,
                "num_queries": num_queries,
                "flow_horizon": horizon,
                "bounds_min": list(bounds_min) if bounds_min is not None else None,
                "bounds_max": list(bounds_max) if bounds_max is not None else None,
            },
            indent=2,
        )
    )
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(out.repo_id, root=output_dir)
