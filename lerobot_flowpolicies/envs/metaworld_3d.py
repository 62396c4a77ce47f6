"""Meta-World v3 with RGB-D, calibration, point clouds and end-effector pose.

Same task names, 4-D state, 4-D delta action, success signal and seeding as LeRobot's own
``metaworld`` wrapper, plus the 3D observations a point-cloud policy needs.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_flowpolicies.envs.cameras import CameraRig, depth_preview
from lerobot_flowpolicies.envs.configs import check_video_frames
from lerobot_flowpolicies.envs.observation import camera_observation, camera_observation_space
from lerobot_flowpolicies.envs.tasks import metaworld_task_tables

# DP3 / LeRobot move `corner2` to this position so the workspace fills the view.
DP3_CORNER2_POS = (0.75, 0.075, 0.7)
# Cameras whose images come out rotated by 180 degrees (Meta-World's XML axes); we rotate them upright.
UPSIDE_DOWN_CAMERAS = ("corner", "corner2")

ACTION_DIM = 4
STATE_DIM = 4
EE_POSE_DIM = 8  # xyz (3) + quaternion wxyz (4) + gripper opening (1)


class MetaWorld3DEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(
        self,
        task: str,
        cameras: tuple[str, ...] = ("corner2",),
        image_height: int = 128,
        image_width: int = 128,
        num_points: int = 1024,
        point_cloud_bounds: tuple[tuple[float, float, float], tuple[float, float, float]] = (
            (-0.55, 0.3, 0.005),
            (0.38, 0.97, 0.8),
        ),
        episode_length: int = 200,
        render_mode: str = "rgb_array",
        visualization_height: int = 256,
        visualization_width: int = 256,
        segmentation: bool = False,
        video_frames: str = "observation",
        observe_rgb: bool = True,
    ):
        super().__init__()
        tables = metaworld_task_tables()
        self.task = task.removeprefix("metaworld-")
        if self.task not in tables.descriptions:
            raise ValueError(
                f"unknown Meta-World task {task!r}; expected one of the 50 v3 tasks, e.g. "
                f"{sorted(tables.descriptions)[:4]}... (full list: lerobot_flowpolicies.envs.tasks)"
            )
        self.task_description = tables.descriptions[self.task]
        self.cameras = tuple(cameras)
        self.image_height, self.image_width = image_height, image_width
        self.num_points = num_points
        self.bounds = point_cloud_bounds
        self.render_mode = render_mode
        self.visualization_size = (visualization_height, visualization_width)
        self.video_frames = check_video_frames(video_frames)
        self.observe_rgb = bool(observe_rgb)
        self.segmentation = segmentation
        self._max_episode_steps = episode_length
        self._env = None
        self._rig = None
        self._viz_rig = None
        self.last_raw_obs: np.ndarray | None = None
        self.last_frames = None
        self.last_point_body_ids: np.ndarray | None = None

        self.observation_space = camera_observation_space(
            self.cameras, image_height, image_width, num_points, STATE_DIM, EE_POSE_DIM, self.observe_rgb
        )
        self.action_space = spaces.Box(-1, 1, (ACTION_DIM,), np.float32)

    # -- MuJoCo access -----------------------------------------------------------------------
    def _ensure_env(self):
        """Build lazily so each vector-env worker owns its own GL context."""
        if self._env is not None:
            return
        import metaworld

        mt1 = metaworld.MT1(self.task, seed=42)
        env = mt1.train_classes[self.task](render_mode=None)
        env.set_task(mt1.train_tasks[0])
        cam_id = env.model.camera("corner2").id
        env.model.cam_pos[cam_id] = DP3_CORNER2_POS
        env.max_path_length = max(env.max_path_length, self._max_episode_steps)
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        self._env = env
        self._rig = CameraRig(
            env.model,
            list(self.cameras),
            self.image_height,
            self.image_width,
            flip_vertical={c: c in UPSIDE_DOWN_CAMERAS for c in self.cameras},
        )

    @property
    def model(self):
        self._ensure_env()
        return self._env.model

    @property
    def data(self):
        self._ensure_env()
        return self._env.data

    @property
    def rig(self) -> CameraRig:
        self._ensure_env()
        return self._rig

    def body_poses(self) -> np.ndarray:
        """(nbody, 12): world position (3) and row-major rotation (9) of every body."""
        return np.concatenate([self.data.xpos, self.data.xmat], axis=1).copy()

    # -- observations -------------------------------------------------------------------------
    def _observe(self, raw_obs: np.ndarray) -> dict[str, Any]:
        self.last_raw_obs = raw_obs
        frames = self._rig.render(self._env.data, rgb=self.observe_rgb, segmentation=self.segmentation)
        self.last_frames = frames
        obs, self.last_point_body_ids = camera_observation(
            frames,
            self.cameras,
            self.num_points,
            self.bounds,
            self._rig.zfar,
            self._env.model.geom_bodyid if self.segmentation else None,
            rgb=self.observe_rgb,
        )
        obs["agent_pos"] = raw_obs[:STATE_DIM].astype(np.float64)
        obs["ee_pose"] = self.ee_pose()
        return obs

    def ee_pose(self) -> np.ndarray:
        hand = self._env.data.body("hand")
        gripper = np.clip(self.last_raw_obs[3], 0.0, 1.0)
        return np.concatenate([self._env.tcp_center, hand.xquat, [gripper]]).astype(np.float32)

    # -- gym API ------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        raw_obs = self.reset_physics(seed)
        return self._observe(raw_obs), {"is_success": False, "task": self.task}

    def step(self, action: np.ndarray):
        raw_obs, reward, terminated, truncated, info = self.step_physics(action)
        return self._observe(raw_obs), reward, terminated, truncated, info

    def reset_physics(self, seed: int | None = None) -> np.ndarray:
        """Reset without rendering (expert acceptance, benchmarks); returns Meta-World's 39-D state."""
        self._ensure_env()
        if seed is not None:
            self._env.seed(seed)
        raw_obs, _ = self._env.reset()
        # Meta-World's reset writes qpos without forward kinematics: body poses (and so the first
        # rendered frame and its scene-flow labels) would still show the previous episode's objects.
        import mujoco

        mujoco.mj_forward(self._env.model, self._env.data)
        self.last_raw_obs = raw_obs
        return raw_obs

    def step_physics(self, action: np.ndarray):
        """One control step without rendering: (39-D state, reward, terminated, truncated, info)."""
        self._ensure_env()
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (ACTION_DIM,):
            raise ValueError(
                f"metaworld_3d expects a ({ACTION_DIM},) delta action (xyz * 0.01 m + gripper effort), "
                f"got shape {action.shape}"
            )
        raw_obs, reward, _, _, info = self._env.step(np.clip(action, -1.0, 1.0))
        self.last_raw_obs = raw_obs
        is_success = bool(info.get("success", 0))
        truncated = self._env.curr_path_length >= self._max_episode_steps
        info = {**info, "task": self.task, "is_success": is_success}
        return raw_obs, float(reward), is_success, truncated and not is_success, info

    def render(self) -> np.ndarray:
        self._ensure_env()
        if self.video_frames == "observation" and self.last_frames is not None:
            frame = self.last_frames[self.cameras[0]]
            return frame.rgb.copy() if self.observe_rgb else depth_preview(frame.depth)
        if self._viz_rig is None:
            h, w = self.visualization_size
            self._viz_rig = CameraRig(
                self._env.model,
                [self.cameras[0]],
                h,
                w,
                flip_vertical={self.cameras[0]: self.cameras[0] in UPSIDE_DOWN_CAMERAS},
            )
        return self._viz_rig.render(self._env.data, depth=False)[self.cameras[0]].rgb

    def close(self):
        if self._env is not None:
            self._env.close()
