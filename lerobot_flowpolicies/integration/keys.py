"""Observation key names shared by envs, recorder, datasets and policies (see docs/usage.md)."""

OBS_STATE = "observation.state"
OBS_POINT_CLOUD = "observation.point_cloud"
OBS_EE_POSE = "observation.ee_pose"
ACTION = "action"

# Training-only scene-flow labels written by `flowpolicies-record --scene_flow=true` (3D FDP).
FLOW_QUERY_POINTS = "observation.scene_flow.query_points"  # (M, 3) world xyz at frame t
FLOW_DISPLACEMENTS = "observation.scene_flow.displacements"  # (T_f, M, 3) per-step displacements
FLOW_VALID = "observation.scene_flow.valid"  # (T_f, M) 1 where frame t+k exists in the episode
SCENE_FLOW_KEYS = (FLOW_QUERY_POINTS, FLOW_DISPLACEMENTS, FLOW_VALID)


def rgb_key(camera: str) -> str:
    return f"observation.images.{camera}"


def depth_key(camera: str) -> str:
    """LeRobot's own name for a depth stream of a camera (as real depth-camera datasets use)."""
    return f"observation.images.{camera}_depth"


def env_depth_key(camera: str) -> str:
    """The depth entry of our envs' raw observation, (H, W, 1) metres, before any processing."""
    return f"depth.{camera}"


def env_observation_depth_key(camera: str) -> str:
    """`env_depth_key` once LeRobot's `preprocess_observation` has prefixed it (every extra env key gets
    ``observation.``); the env processor (`flowpolicies_env_3d`) renames it to `depth_key`."""
    return f"observation.{env_depth_key(camera)}"


def intrinsics_key(camera: str) -> str:
    return f"observation.intrinsics.{camera}"


def extrinsics_key(camera: str) -> str:
    """World-from-camera 4x4, OpenCV axes."""
    return f"observation.extrinsics.{camera}"


# Depth units LeRobot datasets can return (`--dataset.depth_output_unit`), as metres per unit.
DEPTH_UNIT_SCALE = {"m": 1.0, "mm": 0.001}
