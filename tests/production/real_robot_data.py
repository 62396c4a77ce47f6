"""Turn the recorded Meta-World fixture into a dataset laid out like a real RGB-D robot recording.

What a LeRobot recording of a real arm with a depth camera (e.g. `lerobot-record` with a RealSense)
holds, and nothing more: RGB as mp4 video, depth `observation.images.<cam>_depth` as uint16
millimetres (0 = no return) flagged `info.is_depth_map`, `observation.state`, `action` (and
`observation.ee_pose`, which a real arm gets from its forward kinematics). No point cloud, no
per-frame intrinsics/extrinsics, no flow labels: the camera calibration is written to a separate
file in the format of `lerobot_flowpolicies.spatial.calibration`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lerobot_flowpolicies.integration import keys

SRC_REPO_ID = "local/mw_test"
REAL_REPO_ID = "local/real_robot_like"
# A depth sensor returns nothing (0) beyond its range; MuJoCo writes its far plane (~5.8 m) there.
SENSOR_MAX_RANGE_M = 3.0


def read_fixture(src_root: Path) -> tuple[dict[str, np.ndarray], str, str]:
    """All columns of the recorded fixture as numpy, its camera name and task description."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = LeRobotDataset(SRC_REPO_ID, root=src_root)
    cameras = [k[len("observation.images.") :] for k in src.meta.camera_keys if not k.endswith("_depth")]
    if len(cameras) != 1:
        raise ValueError(f"expected one camera in the fixture, found {cameras}")
    cols = src.hf_dataset.with_format("numpy")
    names = [
        keys.OBS_STATE,
        keys.OBS_EE_POSE,
        keys.ACTION,
        "episode_index",
        "frame_index",
        keys.rgb_key(cameras[0]),
        keys.depth_key(cameras[0]),
        keys.intrinsics_key(cameras[0]),
        keys.extrinsics_key(cameras[0]),
    ]
    data = {n: np.asarray(cols[n]) for n in names}
    return data, cameras[0], src.meta.tasks.index[0]


def calibration_dict(intrinsics: np.ndarray, extrinsics: np.ndarray, camera: str) -> dict:
    """The calibration-file content for one fixed camera (checks it really is fixed)."""
    for name, arr in (("intrinsics", intrinsics), ("extrinsics", extrinsics)):
        if np.ptp(arr, axis=0).max() > 1e-6:
            raise ValueError(
                f"the fixture's camera {name} change over time; a calibration file holds one value"
            )
    return {
        "convention": "opencv",
        "cameras": {
            camera: {"intrinsics": intrinsics[0].tolist(), "world_from_camera": extrinsics[0].tolist()}
        },
    }


def metres_to_sensor_mm(depth_m: np.ndarray) -> np.ndarray:
    """Float metres -> uint16 millimetres as a depth camera delivers them (0 where there is no return)."""
    mm = np.rint(depth_m * 1000.0)
    mm[(depth_m <= 0) | (depth_m > SENSOR_MAX_RANGE_M) | ~np.isfinite(depth_m)] = 0
    return mm.astype(np.uint16)


def build_real_robot_dataset(
    src_root: Path, dst_root: Path, repo_id: str = REAL_REPO_ID, depth_as_video: bool = False
) -> tuple[Path, Path, str]:
    """Copy every frame of the fixture into a real-robot-like dataset; -> (root, calibration file, camera).

    ``depth_as_video``: store depth as LeRobot's 12-bit depth video (what `lerobot-record` does with
    its default `--dataset.video=true`) instead of lossless uint16 PNG frames.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    data, cam, task = read_fixture(src_root)
    h, w = data[keys.rgb_key(cam)].shape[1:3]
    features = {
        keys.OBS_STATE: {
            "dtype": "float32",
            "shape": (4,),
            "names": ["hand_x", "hand_y", "hand_z", "gripper"],
        },
        keys.OBS_EE_POSE: {"dtype": "float32", "shape": (8,), "names": None},
        keys.ACTION: {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grip"]},
        keys.rgb_key(cam): {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
        keys.depth_key(cam): {
            "dtype": "video" if depth_as_video else "image",
            "shape": (h, w, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},
        },
    }
    ds = LeRobotDataset.create(
        repo_id, fps=80, features=features, root=dst_root, robot_type="real_arm", use_videos=True
    )
    episodes = data["episode_index"]
    for ep in np.unique(episodes):
        for i in np.nonzero(episodes == ep)[0]:
            ds.add_frame(
                {
                    keys.OBS_STATE: data[keys.OBS_STATE][i].astype(np.float32),
                    keys.OBS_EE_POSE: data[keys.OBS_EE_POSE][i].astype(np.float32),
                    keys.ACTION: data[keys.ACTION][i].astype(np.float32),
                    keys.rgb_key(cam): data[keys.rgb_key(cam)][i],
                    keys.depth_key(cam): metres_to_sensor_mm(data[keys.depth_key(cam)][i])[..., None],
                    "task": task,
                }
            )
        ds.save_episode()
    ds.finalize()
    calib = calibration_dict(data[keys.intrinsics_key(cam)], data[keys.extrinsics_key(cam)], cam)
    calib_path = dst_root.parent / f"{dst_root.name}_calibration.json"
    calib_path.write_text(json.dumps(calib, indent=2))
    return dst_root, calib_path, cam


def ideal_tracks(src_root: Path, num_tracks: int = 300, visibility_tol_m: float = 0.01) -> dict:
    """What a perfect 2D point tracker would output on the fixture's camera, from the simulator's truth.

    Each episode is replayed from its seed (physics only; the fixture's depth is the rendering of
    the same states). ``num_tracks`` points of the first frame's cloud, spread by FPS, are attached to
    the body they lie on and moved with it; their projections are the tracks, visible where the
    recorded depth at that pixel matches the point's own depth (not occluded). -> {episode:
    {"tracks" (T, N, 2), "visible" (T, N), "world" (T, N, 3) true positions}}.
    """
    import torch
    from lerobot.envs.configs import EnvConfig

    from lerobot_flowpolicies.data.record import load_recording_meta
    from lerobot_flowpolicies.data.scene_flow import from_body_frame, select_query_points, to_body_frame
    from lerobot_flowpolicies.spatial import geometry

    data, cam, _ = read_fixture(src_root)
    meta = load_recording_meta(src_root)
    cls = EnvConfig.get_choice_class(meta["env"])
    env = cls(
        **{k: v for k, v in meta["env_config"].items() if k in cls.__dataclass_fields__}
    ).make_single_env(segmentation=True)
    k = torch.as_tensor(data[keys.intrinsics_key(cam)][0], dtype=torch.float64)
    e = torch.as_tensor(data[keys.extrinsics_key(cam)][0], dtype=torch.float64)
    out = {}
    for ep, seed in enumerate(meta["episode_seeds"]):
        rows = np.nonzero(data["episode_index"] == ep)[0]
        obs, _ = env.reset(seed=seed)
        cloud, body_ids = obs["point_cloud"][:, :3].astype(np.float64), env.last_point_body_ids.copy()
        pick = select_query_points(cloud, num_tracks)
        poses = []
        for i in rows:
            poses.append(env.body_poses())
            env.step_physics(data[keys.ACTION][i])
        poses = np.stack(poses)
        local = to_body_frame(cloud[pick], body_ids[pick], poses[0])
        world = from_body_frame(local, body_ids[pick], poses)  # (T, N, 3)
        uv, z = geometry.project_points(torch.as_tensor(world), k, e)
        uv, z = uv.numpy(), z.numpy()
        depth = data[keys.depth_key(cam)][rows]
        h, w = depth.shape[1:]
        ui, vi = np.rint(uv[..., 0]).astype(int), np.rint(uv[..., 1]).astype(int)
        inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & (z > 0)
        seen = depth[np.arange(len(rows))[:, None], vi.clip(0, h - 1), ui.clip(0, w - 1)]
        out[ep] = {"tracks": uv, "visible": inside & (np.abs(seen - z) < visibility_tol_m), "world": world}
    env.close()
    return out
