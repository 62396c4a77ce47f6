"""gym-aloha's bimanual ViperX sims with RGB-D, calibration, point clouds and end-effector control.

Same task names, 50 Hz control, 14-D joint state/action, object seeding and reward ladder
(success = reward 4) as gym-aloha 0.1.5 / LeRobot's ``aloha`` env, but the physics is built
directly with ``mujoco`` from gym-aloha's XML assets, and only the emitted cameras are rendered
at the emitted size with shadows off (the stock env renders three 480x640 views per step).

``control="joint"``: 14-D absolute joint targets (6 arm joints + normalized gripper per arm).
``control="ee"``: 16-D absolute end-effector targets [xyz, quat wxyz, gripper] per arm, executed
through the mocap bodies of gym-aloha's end-effector scenes, with the welds stiffened so the
grippers track the mocaps to ~1 cm (docs/design.md). The end-effector frame is the mocap frame:
the point between the fingertips (13.5 cm ahead of ``gripper_link``) with the orientation of the
weld's reference, so ``observation.ee_pose`` converges to the commanded ee action.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported (headless rendering)

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

from lerobot_flowpolicies.envs.aloha_tasks import ALOHA_CONTROL_MODES, aloha_task_spec  # noqa: E402
from lerobot_flowpolicies.envs.cameras import CameraRig, depth_preview  # noqa: E402
from lerobot_flowpolicies.envs.configs import check_video_frames  # noqa: E402
from lerobot_flowpolicies.envs.observation import camera_observation, camera_observation_space  # noqa: E402
from lerobot_flowpolicies.spatial.rotations import canonical_quaternion, parent_pose  # noqa: E402

DT = 0.02  # 50 Hz control, as gym-aloha
STATE_DIM = 14
JOINT_ACTION_DIM = 14
EE_ACTION_DIM = 16  # per arm: xyz (3) + quaternion wxyz (4) + gripper (1)
EE_POSE_DIM = 16

# gym_aloha.constants (copied so the env does not depend on dm_control being importable)
START_ARM_POSE = np.array(
    [0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239, 0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239]
)
PUPPET_GRIPPER_POSITION_OPEN = 0.05800
PUPPET_GRIPPER_POSITION_CLOSE = 0.01844
# Stiffer welds than the shipped solimp="0.25 0.25 0.001": with those the arms lag the mocap
# by 4-14 cm and every scripted episode fails (docs/design.md, "Simulation").
STIFF_WELD_SOLIMP = (0.9, 0.95, 0.001)
ARMS = ("left", "right")


def normalize_gripper_position(x):
    return (x - PUPPET_GRIPPER_POSITION_CLOSE) / (
        PUPPET_GRIPPER_POSITION_OPEN - PUPPET_GRIPPER_POSITION_CLOSE
    )


def unnormalize_gripper_position(x):
    return x * (PUPPET_GRIPPER_POSITION_OPEN - PUPPET_GRIPPER_POSITION_CLOSE) + PUPPET_GRIPPER_POSITION_CLOSE


def _assets_dir() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("gym_aloha")
    if spec is None or spec.origin is None:
        raise ImportError("aloha_3d needs gym-aloha's XML assets: install lerobot[aloha] (gym-aloha)")
    return Path(spec.origin).parent / "assets"


class Aloha3DEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        task: str = "AlohaTransferCube-v0",
        control: str = "joint",
        cameras: tuple[str, ...] = ("top",),
        image_height: int = 240,
        image_width: int = 320,
        num_points: int = 1024,
        point_cloud_bounds: tuple[tuple[float, float, float], tuple[float, float, float]] = (
            (-0.6, 0.0, 0.005),
            (0.6, 1.1, 0.8),
        ),
        episode_length: int = 400,
        render_mode: str = "rgb_array",
        visualization_height: int = 480,
        visualization_width: int = 640,
        segmentation: bool = False,
        video_frames: str = "observation",
        observe_rgb: bool = True,
        antialias: bool = False,
        mocap_markers: bool = True,
        top_fovy: float | None = None,
    ):
        super().__init__()
        self.antialias = antialias
        self.mocap_markers = mocap_markers
        self.top_fovy = top_fovy
        self.spec_ = aloha_task_spec(task)
        self.task = self.spec_.name
        if control not in ALOHA_CONTROL_MODES:
            raise ValueError(f"aloha_3d control must be one of {ALOHA_CONTROL_MODES}, got {control!r}")
        self.control = control
        self.task_description = self.spec_.description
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
        self._model = None
        self._data = None
        self._rig = None
        self._viz_rig = None
        self._steps = 0
        self.last_frames = None
        self.last_point_body_ids: np.ndarray | None = None
        self.last_reward = 0

        self.observation_space = camera_observation_space(
            self.cameras, image_height, image_width, num_points, STATE_DIM, EE_POSE_DIM, self.observe_rgb
        )
        if control == "joint":
            # gym-aloha declares Box(-1, 1); these are the true actuator ranges (grippers normalized).
            lo = np.array([-3.14158, -1.85005, -1.76278, -3.14158, -1.8675, -3.14158, 0.0] * 2, np.float32)
            hi = np.array([3.14158, 1.25664, 1.6057, 3.14158, 2.23402, 3.14158, 1.0] * 2, np.float32)
            self.action_space = spaces.Box(lo, hi, (JOINT_ACTION_DIM,), np.float32)
        else:
            lo = np.array([-np.inf] * 3 + [-1.0] * 4 + [0.0], np.float32)
            hi = np.array([np.inf] * 3 + [1.0] * 4 + [1.0], np.float32)
            self.action_space = spaces.Box(np.tile(lo, 2), np.tile(hi, 2), (EE_ACTION_DIM,), np.float32)

    # -- MuJoCo access -----------------------------------------------------------------------
    def _ensure_env(self):
        """Build lazily so each vector-env worker owns its own GL context."""
        if self._model is not None:
            return
        xml = self.spec_.joint_xml if self.control == "joint" else self.spec_.ee_xml
        model = mujoco.MjModel.from_xml_path(str(_assets_dir() / xml))
        self._n_substeps = int(round(DT / model.opt.timestep))
        if self.control == "ee":
            model.eq_solimp[:, :3] = STIFF_WELD_SOLIMP
        # gym-aloha's scene asks for 4x multisampling: much slower RGB on a software renderer
        # (docs/notes.md) for barely visible edge smoothing at 240x320, so it is off unless asked for.
        model.vis.quality.offsamples = 4 if self.antialias else 0
        if not self.mocap_markers:
            # The ee scenes draw each mocap target as a red cross: a controller marker, not a scene object.
            # It shows the last commanded pose (a copy of the previous action) and, in the wrist views, sits
            # over the (also red) cube. Alpha 0 is how gym-aloha's own XML hides its helper sites.
            mocap_sites = model.body_mocapid[model.site_bodyid] >= 0
            model.site_rgba[mocap_sites, 3] = 0.0
        if self.top_fovy is not None:  # the rig derives the intrinsics from cam_fovy, so calibration follows
            model.cam_fovy[model.camera("top").id] = self.top_fovy
        data = mujoco.MjData(model)
        self._model, self._data = model, data
        body = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
        geom = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
        self._gripper_body = [body(f"vx300s_{a}/gripper_link") for a in ARMS]
        # ee frame = gripper_link composed with the inverse weld reference (= the mocap frame when
        # the weld is satisfied). Both scenes share the arm XML, so the joint scene uses the
        # ee scene's weld reference too and ee_pose means the same in both control modes.
        ee_model = (
            model
            if self.control == "ee"
            else mujoco.MjModel.from_xml_path(str(_assets_dir() / self.spec_.ee_xml))
        )
        self._weld_rel = []  # (pos, quat) of gripper_link in the mocap frame
        for a in ARMS:
            eq = next(
                i
                for i in range(ee_model.neq)
                if ee_model.eq_obj2id[i]
                == mujoco.mj_name2id(ee_model, mujoco.mjtObj.mjOBJ_BODY, f"vx300s_{a}/gripper_link")
            )
            self._weld_rel.append((ee_model.eq_data[eq, 3:6].copy(), ee_model.eq_data[eq, 6:10].copy()))
        # geom ids of the reward's contact pairs
        self._g_table = geom("table")
        self._g_left_finger = geom("vx300s_left/10_left_gripper_finger")
        self._g_right_finger = geom("vx300s_right/10_right_gripper_finger")
        if self.task == "AlohaTransferCube-v0":
            self._g_box = geom("red_box")
            self._obj_joints = [model.joint("red_box_joint").qposadr[0]]
        else:
            self._g_peg, self._g_pin = geom("red_peg"), geom("pin")
            self._g_socket = {geom(f"socket-{i}") for i in range(1, 5)}
            self._obj_joints = [
                model.joint("red_peg_joint").qposadr[0],
                model.joint("blue_socket_joint").qposadr[0],
            ]
        self._rig = CameraRig(model, list(self.cameras), self.image_height, self.image_width)

    @property
    def model(self) -> mujoco.MjModel:
        self._ensure_env()
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        self._ensure_env()
        return self._data

    @property
    def rig(self) -> CameraRig:
        self._ensure_env()
        return self._rig

    def body_poses(self) -> np.ndarray:
        """(nbody, 12): world position (3) and row-major rotation (9) of every body."""
        return np.concatenate([self.data.xpos, self.data.xmat], axis=1).copy()

    # -- state ------------------------------------------------------------------------------
    def qpos14(self) -> np.ndarray:
        """gym-aloha's ``agent_pos``: 6 arm joints + normalized finger position, per arm."""
        q = self._data.qpos
        return np.concatenate(
            [q[:6], [normalize_gripper_position(q[6])], q[8:14], [normalize_gripper_position(q[14])]]
        ).astype(np.float64)

    def ee_frame(self, arm: int) -> tuple[np.ndarray, np.ndarray]:
        """World (xyz, quat wxyz) of arm ``arm``'s end-effector (mocap-equivalent) frame."""
        b = self._gripper_body[arm]
        g_pos, g_quat = self._data.xpos[b], self._data.xquat[b]
        ee_pos, ee_quat = parent_pose(g_pos, g_quat, *self._weld_rel[arm])  # gripper = ee * rel
        return ee_pos, ee_quat / np.linalg.norm(ee_quat)

    def ee_pose(self) -> np.ndarray:
        out = []
        q14 = self.qpos14()
        for arm in range(2):
            pos, quat = self.ee_frame(arm)
            quat = canonical_quaternion(quat)  # one hemisphere: no sign flips in the data
            out.append(np.concatenate([pos, quat, [np.clip(q14[6 + 7 * arm], 0.0, 1.0)]]))
        return np.concatenate(out).astype(np.float32)

    def gripper_ctrl(self) -> np.ndarray:
        """(2,) normalized gripper commands currently applied (left, right)."""
        c = self._data.ctrl
        idx = (6, 14) if self.control == "joint" else (0, 2)
        return np.array([normalize_gripper_position(c[i]) for i in idx])

    def _reward(self) -> int:
        pairs = set()
        d = self._data
        for i in range(d.ncon):
            g1, g2 = int(d.contact.geom1[i]), int(d.contact.geom2[i])
            pairs.add((g1, g2))
            pairs.add((g2, g1))
        if self.task == "AlohaTransferCube-v0":
            touch_left = (self._g_box, self._g_left_finger) in pairs
            touch_right = (self._g_box, self._g_right_finger) in pairs
            touch_table = (self._g_box, self._g_table) in pairs
            reward = 0
            if touch_right:
                reward = 1
            if touch_right and not touch_table:
                reward = 2
            if touch_left:
                reward = 3
            if touch_left and not touch_table:
                reward = 4
            return reward
        touch_right = (self._g_peg, self._g_right_finger) in pairs
        touch_left = any((s, self._g_left_finger) in pairs for s in self._g_socket)
        peg_table = (self._g_peg, self._g_table) in pairs
        socket_table = any((s, self._g_table) in pairs for s in self._g_socket)
        peg_socket = any((self._g_peg, s) in pairs for s in self._g_socket)
        reward = 0
        if touch_left and touch_right:
            reward = 1
        if touch_left and touch_right and not peg_table and not socket_table:
            reward = 2
        if peg_socket and not peg_table and not socket_table:
            reward = 3
        if (self._g_peg, self._g_pin) in pairs:
            reward = 4
        return reward

    # -- observations -------------------------------------------------------------------------
    def _observe(self) -> dict[str, Any]:
        frames = self._rig.render(self._data, rgb=self.observe_rgb, segmentation=self.segmentation)
        self.last_frames = frames
        obs, self.last_point_body_ids = camera_observation(
            frames,
            self.cameras,
            self.num_points,
            self.bounds,
            self._rig.zfar,
            self._model.geom_bodyid if self.segmentation else None,
            rgb=self.observe_rgb,
        )
        obs["agent_pos"] = self.qpos14()
        obs["ee_pose"] = self.ee_pose()
        return obs

    # -- gym API ------------------------------------------------------------------------------
    def object_poses(self, seed: int | None) -> list[np.ndarray]:
        """gym-aloha's own samplers, so a seed places the objects exactly as the stock env does."""
        from gym_aloha.utils import sample_box_pose, sample_insertion_pose

        if self.task == "AlohaTransferCube-v0":
            return [sample_box_pose(seed)]
        return list(sample_insertion_pose(seed))

    def reset_physics(self, seed: int | None = None) -> None:
        """Arms at gym-aloha's start pose, objects placed by ``seed``; no rendering."""
        self._ensure_env()
        m, d = self._model, self._data
        mujoco.mj_resetData(m, d)
        d.qpos[:16] = START_ARM_POSE
        for adr, pose in zip(self._obj_joints, self.object_poses(seed), strict=True):
            d.qpos[adr : adr + 7] = pose
        if self.control == "joint":
            d.ctrl[:] = START_ARM_POSE
        else:
            mujoco.mj_kinematics(m, d)
            for arm in range(2):  # mocaps on the grippers: the arms start at rest
                d.mocap_pos[arm], d.mocap_quat[arm] = self.ee_frame(arm)
            d.ctrl[:] = [PUPPET_GRIPPER_POSITION_CLOSE, -PUPPET_GRIPPER_POSITION_CLOSE] * 2
        mujoco.mj_forward(m, d)
        self._steps = 0
        self.last_reward = 0

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        self.reset_physics(seed)
        return self._observe(), {"is_success": False, "task": self.task}

    def apply_action(self, action: np.ndarray) -> None:
        action = np.asarray(action, dtype=np.float64)
        d = self._data
        if self.control == "joint":
            if action.shape != (JOINT_ACTION_DIM,):
                raise ValueError(
                    f"aloha_3d control='joint' expects a ({JOINT_ACTION_DIM},) action (per arm 6 absolute joint "
                    f"positions in rad + normalized gripper), got shape {action.shape}"
                )
            gl, gr = unnormalize_gripper_position(action[6]), unnormalize_gripper_position(action[13])
            d.ctrl[:] = np.concatenate([action[:6], [gl, -gl], action[7:13], [gr, -gr]])
        else:
            if action.shape != (EE_ACTION_DIM,):
                raise ValueError(
                    f"aloha_3d control='ee' expects a ({EE_ACTION_DIM},) action (per arm xyz, quaternion wxyz, "
                    f"gripper), got shape {action.shape}"
                )
            ctrl = []
            for arm in range(2):
                a = action[8 * arm : 8 * arm + 8]
                quat = a[3:7]
                norm = np.linalg.norm(quat)
                if not np.isfinite(norm) or norm < 1e-8:
                    raise ValueError(
                        f"aloha_3d ee action: arm {ARMS[arm]} quaternion {quat} is not a rotation"
                    )
                d.mocap_pos[arm] = a[:3]
                d.mocap_quat[arm] = quat / norm
                g = unnormalize_gripper_position(a[7])
                ctrl += [g, -g]
            d.ctrl[:] = ctrl

    def step_physics(self, action: np.ndarray) -> int:
        """One 20 ms control step without rendering; returns the reward.

        Stepping follows dm_control's legacy order (mj_step2, mj_step x n-1, mj_step1) so that
        positions and contacts are current when the reward is read, as in gym-aloha.
        """
        self._ensure_env()
        self.apply_action(action)
        m, d = self._model, self._data
        mujoco.mj_step2(m, d)
        if self._n_substeps > 1:
            mujoco.mj_step(m, d, self._n_substeps - 1)
        mujoco.mj_step1(m, d)
        self._steps += 1
        self.last_reward = self._reward()
        return self.last_reward

    def step(self, action: np.ndarray):
        self._ensure_env()
        reward = self.step_physics(action)
        is_success = reward == 4
        truncated = self._steps >= self._max_episode_steps
        info = {"task": self.task, "is_success": is_success}
        return self._observe(), float(reward), is_success, truncated and not is_success, info

    def render(self) -> np.ndarray:
        self._ensure_env()
        if self.video_frames == "observation" and self.last_frames is not None:
            frame = self.last_frames[self.cameras[0]]
            return frame.rgb.copy() if self.observe_rgb else depth_preview(frame.depth)
        if self._viz_rig is None:
            h, w = self.visualization_size
            self._viz_rig = CameraRig(self._model, [self.cameras[0]], h, w)
        return self._viz_rig.render(self._data, depth=False)[self.cameras[0]].rgb

    def close(self):
        pass  # renderers stay alive for the process (closing them corrupts other EGL contexts)
