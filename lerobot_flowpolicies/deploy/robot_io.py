"""What a robot client sends, checked against what a checkpoint reads, and made ready for its preprocessor.

LeRobot's `robot_client` describes the robot once (`RemotePolicyConfig.lerobot_features`, built by
`hw_to_dataset_features(robot.observation_features, "observation", use_video=False)`): its floats
packed into `observation.state`, (H, W, 3) uint8 RGB frames and, for a camera with `use_depth=true`,
`<cam>_depth` (H, W, 1) uint16 millimetres. Then it streams raw observations keyed by the robot's own
names (`hand_x`, `front`, `front_depth`, ...). The checks here run before anything reaches a model,
so a robot that does not fit gets an answer naming the key, what the checkpoint expects and what the
robot sent, instead of a stack trace in the server's log.

Images are compared at the checkpoint's resolution and never resized: the checkpoint's calibration
(intrinsics) holds for that resolution only, and resizing depth bilinearly (LeRobot's server would)
invents depths at object edges.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lerobot_flowpolicies.integration import keys

FLOW_POLICY_TYPES = ("3dfdp", "3dfa", "h3dp")
IMAGES_PREFIX = "observation.images."
DEPTH_SUFFIX = "_depth"
ROBOT_DEPTH_DTYPE = np.uint16  # LeRobot's depth cameras (RealSense `read_latest_depth`): millimetres
# Inputs a robot client cannot send: LeRobot's client has only joint/pose floats and camera frames.
NOT_FROM_A_ROBOT = {
    keys.OBS_POINT_CLOUD: "a recorded point cloud; train on depth + --policy.calibration_file so the server "
    "builds the cloud from the robot's depth",
    "observation.intrinsics.": "per-frame camera calibration; train with --policy.calibration_file so the "
    "checkpoint carries a fixed calibration",
    "observation.extrinsics.": "per-frame camera calibration; train with --policy.calibration_file so the "
    "checkpoint carries a fixed calibration",
}


class RobotInputError(ValueError):
    """What a robot client sent (its features or one observation) does not fit the checkpoint."""


def is_depth_key(key: str) -> bool:
    return key.startswith(IMAGES_PREFIX) and key.endswith(DEPTH_SUFFIX)


def robot_name(key: str) -> str:
    """`observation.images.front` -> `front`, the key of that frame in a raw robot observation."""
    return key.removeprefix(IMAGES_PREFIX)


def _describe(key: str, shape: tuple) -> str:
    if is_depth_key(key):
        return f"a {shape} uint16 depth map in millimetres (H, W, 1: a LeRobot camera with use_depth=true)"
    if key.startswith(IMAGES_PREFIX):
        return f"a {shape} uint8 RGB frame (H, W, 3)"
    return f"{shape[0]} floats"


def _listing(features: dict[str, dict]) -> str:
    return ", ".join(f"{k} {tuple(v['shape'])}" for k, v in sorted(features.items())) or "none"


def served_robot_features(
    policy_type: str, input_features: dict, robot_features: dict[str, dict], rename_map: dict[str, str]
) -> dict[str, dict]:
    """The robot features that feed the checkpoint (extra cameras dropped); RobotInputError if one is missing.

    ``input_features``: the checkpoint's `{key: PolicyFeature}` (channel-first images), already
    pruned by its config to what the policy reads. ``rename_map`` maps robot keys to checkpoint keys
    (as `--rename_map` does for lerobot-eval / rollout), e.g. {"observation.state": "observation.ee_pose"}.
    """
    renamed = {rename_map.get(k, k): k for k in robot_features}
    problems, used = [], {}
    for key, feature in input_features.items():
        blocked = next((why for prefix, why in NOT_FROM_A_ROBOT.items() if key.startswith(prefix)), None)
        if blocked is not None:
            problems.append(f"{key!r}: the checkpoint reads {blocked}; a robot client cannot send it")
            continue
        shape = tuple(feature.shape)
        expected = (shape[1], shape[2], shape[0]) if key.startswith(IMAGES_PREFIX) else shape
        source = renamed.get(key)
        if source is None:
            hint = ""
            if key == keys.OBS_EE_POSE:
                hint = (
                    " (a robot sends its floats as 'observation.state': send the end-effector pose "
                    "there and map it with --rename_map="
                    '\'{"observation.state": "observation.ee_pose"}\')'
                )
            problems.append(
                f"{key!r}: expected {_describe(key, expected)}, found no such robot feature{hint}"
            )
            continue
        found = tuple(robot_features[source]["shape"])
        if found != expected:
            via = f" (robot feature {source!r})" if source != key else ""
            problems.append(f"{key!r}{via}: expected {_describe(key, expected)}, found shape {found}")
            continue
        used[source] = robot_features[source]
    if problems:
        raise RobotInputError(
            f"the robot's features do not fit this {policy_type} checkpoint: "
            + "; ".join(problems)
            + f". The robot declared: {_listing(robot_features)}"
            + (f" (renamed with {rename_map})" if rename_map else "")
        )
    return used


def check_robot_observation(raw: dict[str, Any], robot_features: dict[str, dict]) -> None:
    """One raw observation against the features its robot declared (and the checkpoint reads)."""
    present = sorted(k for k in raw if k != "task")
    for key, feature in robot_features.items():
        if key.startswith(IMAGES_PREFIX):
            name, expected = robot_name(key), tuple(feature["shape"])
            if name not in raw:
                raise RobotInputError(
                    f"observation {name!r} ({key}): expected {_describe(key, expected)}, found no such key; "
                    f"the observation has {present}"
                )
            value = raw[name]
            shape, dtype = tuple(getattr(value, "shape", ())), getattr(value, "dtype", type(value).__name__)
            want = ROBOT_DEPTH_DTYPE if is_depth_key(key) else np.uint8
            if shape != expected or dtype != want:
                raise RobotInputError(
                    f"observation {name!r} ({key}): expected {_describe(key, expected)}, "
                    f"found shape {shape} {dtype}"
                )
        else:
            names = feature.get("names") or []
            missing = [n for n in names if n not in raw]
            if missing:
                raise RobotInputError(
                    f"{key}: expected the robot's {len(names)} floats {names}, found no {missing}; "
                    f"the observation has {present}"
                )


def depth_for_checkpoint(
    raw: dict[str, Any], robot_features: dict[str, dict], depth_unit: str
) -> dict[str, Any]:
    """A copy of ``raw`` with every depth frame as float32 in the checkpoint's ``depth_unit``.

    LeRobot's server turns frames into tensors and interpolates them, which uint16 does not support;
    millimetre integers are exact in float32, so the checkpoint's own depth step sees the same values
    as from a LeRobot dataset.
    """
    out = dict(raw)
    scale = keys.DEPTH_UNIT_SCALE["mm"] / keys.DEPTH_UNIT_SCALE[depth_unit]
    for key in robot_features:
        if is_depth_key(key):
            name = robot_name(key)
            depth = np.asarray(raw[name], dtype=np.float32)
            out[name] = depth if scale == 1.0 else depth * np.float32(scale)
    return out
