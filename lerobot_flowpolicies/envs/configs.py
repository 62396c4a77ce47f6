"""`--env.type=metaworld_3d` (and the shared base of our 3D env configs). Light to import: no simulator."""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import PolicyProcessorPipeline

from lerobot_flowpolicies.integration import keys

# What `render()` (LeRobot's eval videos) returns: the first camera's RGB frame of the last observation
# (its depth as a grey image with observe_rgb=false), at no cost, or a second render pass at the visualization size, which costs about as much as the
# observation itself in software GL and so doubles an evaluation episode's time.
VIDEO_FRAMES = ("observation", "render")


def check_video_frames(value: str, where: str = "video_frames") -> str:
    if value not in VIDEO_FRAMES:
        raise ValueError(f"{where}: expected one of {VIDEO_FRAMES}, got {value!r}")
    return value


@dataclass
class Env3DConfig(EnvConfig):
    """What every 3D env emits: RGB + metric depth + calibration per camera, a point cloud, ee pose."""

    cameras: list[str] = field(default_factory=list)
    image_height: int = 128
    image_width: int = 128
    num_points: int = 1024
    episode_length: int = 200
    # Unit of `observation.images.<cam>_depth` handed to the policy; must match the training
    # dataset's `--dataset.depth_output_unit` (LeRobot's default is millimetres).
    depth_unit: str = "mm"

    # Workspace crop of the point cloud, world metres.
    point_cloud_bounds_min: list[float] = field(default_factory=lambda: [-1.0, -1.0, 0.0])
    point_cloud_bounds_max: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    # Eval videos (`render()`): "observation" shows the first camera's frames the policy saw, for free;
    # "render" draws a second pass at the visualization size below (about as dear as the observation).
    video_frames: str = "observation"
    # Size of `render()` frames with video_frames="render".
    visualization_height: int = 256
    visualization_width: int = 256
    # false: no RGB pass (most of a step's time, docs/speed.md) for policies that never read RGB (3dfdp
    # with xyz-only clouds). The observation then has no "pixels" and the features no images, so a policy
    # that needs them fails naming the key; the point cloud stays (N, 6) with colour columns 0; depth,
    # calibration, xyz, state and ee pose are the same bytes. Videos (video_frames="observation") show
    # the first camera's depth.
    observe_rgb: bool = True

    state_dim: int = 0
    action_dim: int = 0
    ee_pose_dim: int = 0

    def _common_gym_kwargs(self) -> dict:
        return {
            "cameras": tuple(self.cameras),
            "image_height": self.image_height,
            "image_width": self.image_width,
            "num_points": self.num_points,
            "point_cloud_bounds": (tuple(self.point_cloud_bounds_min), tuple(self.point_cloud_bounds_max)),
            "episode_length": self.episode_length,
            "visualization_height": self.visualization_height,
            "visualization_width": self.visualization_width,
            "video_frames": self.video_frames,
            "observe_rgb": self.observe_rgb,
        }

    def _build_features(self):
        h, w = self.image_height, self.image_width
        self.features = {
            keys.ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(self.action_dim,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(self.state_dim,)),
            "point_cloud": PolicyFeature(type=FeatureType.STATE, shape=(self.num_points, 6)),
            "ee_pose": PolicyFeature(type=FeatureType.STATE, shape=(self.ee_pose_dim,)),
        }
        self.features_map = {
            keys.ACTION: keys.ACTION,
            "agent_pos": keys.OBS_STATE,
            "point_cloud": keys.OBS_POINT_CLOUD,
            "ee_pose": keys.OBS_EE_POSE,
        }
        for cam in self.cameras:
            if self.observe_rgb:
                self.features[f"pixels/{cam}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(h, w, 3))
                self.features_map[f"pixels/{cam}"] = keys.rgb_key(cam)
            self.features[f"depth/{cam}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(h, w, 1))
            self.features_map[f"depth/{cam}"] = keys.depth_key(cam)
            self.features[f"intrinsics/{cam}"] = PolicyFeature(type=FeatureType.STATE, shape=(3, 3))
            self.features_map[f"intrinsics/{cam}"] = keys.intrinsics_key(cam)
            self.features[f"extrinsics/{cam}"] = PolicyFeature(type=FeatureType.STATE, shape=(4, 4))
            self.features_map[f"extrinsics/{cam}"] = keys.extrinsics_key(cam)

    def get_env_processors(self):
        from lerobot_flowpolicies.envs.processor_env3d import Env3DObservationStep

        return (
            PolicyProcessorPipeline(
                steps=[Env3DObservationStep(cameras=list(self.cameras), depth_unit=self.depth_unit)]
            ),
            PolicyProcessorPipeline(steps=[]),
        )

    def make_single_env(self, task: str | None = None, segmentation: bool = False) -> gym.Env:
        """One unwrapped env (recorder, experts, tests); ``segmentation`` adds per-point body ids."""
        raise NotImplementedError

    def _vector_env(self, factories, n_envs: int, use_async_envs: bool):
        if use_async_envs and n_envs > 1:
            return gym.vector.AsyncVectorEnv(factories, context="forkserver")
        return gym.vector.SyncVectorEnv(factories)


@EnvConfig.register_subclass("metaworld_3d")
@dataclass
class MetaWorld3DEnvConfig(Env3DConfig):
    """Meta-World v3 with RGB-D and point clouds. `task` is a task name, a comma list or a difficulty group."""

    task: str | None = "drawer-open-v3"
    fps: int = 80
    cameras: list[str] = field(default_factory=lambda: ["corner2"])
    # Workspace crop in world metres: the table top without the retaining wall, up to the arm's reach.
    point_cloud_bounds_min: list[float] = field(default_factory=lambda: [-0.55, 0.3, 0.005])
    point_cloud_bounds_max: list[float] = field(default_factory=lambda: [0.38, 0.97, 0.8])
    visualization_height: int = 256
    visualization_width: int = 256

    state_dim: int = 4
    action_dim: int = 4
    ee_pose_dim: int = 8

    def __post_init__(self):
        check_video_frames(self.video_frames, "metaworld_3d --env.video_frames")
        if self.task is not None:  # fail at parse time with the valid names, not when the envs are built
            from lerobot_flowpolicies.envs.tasks import expand_metaworld_tasks

            expand_metaworld_tasks(self.task)
        self._build_features()

    @property
    def gym_kwargs(self) -> dict:
        return self._common_gym_kwargs()

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        from lerobot_flowpolicies.envs.tasks import expand_metaworld_tasks

        if self.task is None:
            raise ValueError(
                "metaworld_3d needs --env.task (a v3 task such as drawer-open-v3, or a difficulty group)"
            )
        tasks = expand_metaworld_tasks(self.task)
        out: dict[str, dict[int, gym.vector.VectorEnv]] = {}
        for group in [s.strip() for s in self.task.split(",") if s.strip()]:
            names = expand_metaworld_tasks(group)
            out[group] = {
                tid: self._vector_env(
                    [_SingleEnvFactory(self, name) for _ in range(n_envs)], n_envs, use_async_envs
                )
                for tid, name in enumerate(names)
            }
        assert sum(len(v) for v in out.values()) == len(tasks)
        return out

    def make_single_env(self, task: str | None = None, segmentation: bool = False):
        from lerobot_flowpolicies.envs.metaworld_3d import MetaWorld3DEnv

        return MetaWorld3DEnv(task or self.task, segmentation=segmentation, **self.gym_kwargs)


@EnvConfig.register_subclass("aloha_3d")
@dataclass
class Aloha3DEnvConfig(Env3DConfig):
    """gym-aloha's bimanual sims with RGB-D and point clouds; joint (14-D) or end-effector (16-D) control.

    Tasks: AlohaTransferCube-v0, AlohaInsertion-v0. Cameras among top, angle, front_close,
    left_wrist, right_wrist (and the two pillars). ``control="ee"`` acts through the mocap bodies.
    """

    task: str | None = "AlohaTransferCube-v0"
    fps: int = 50
    control: str = "joint"
    cameras: list[str] = field(default_factory=lambda: ["top"])
    image_height: int = 240
    image_width: int = 320
    episode_length: int = 400
    # Workspace crop in world metres: above the table top (z = 0), both arms' reach.
    point_cloud_bounds_min: list[float] = field(default_factory=lambda: [-0.6, 0.0, 0.005])
    point_cloud_bounds_max: list[float] = field(default_factory=lambda: [0.6, 1.1, 0.8])
    visualization_height: int = 480
    visualization_width: int = 640
    antialias: bool = False
    # false hides the red crosses the ee scenes draw at the mocap targets (see Aloha3DEnv); true keeps
    # gym-aloha's rendering, which every dataset recorded before this option has.
    mocap_markers: bool = True
    # Vertical field of view of the top camera in degrees; null keeps gym-aloha's 78. Every ALOHA motion
    # happens in a ~0.4 x 0.25 m patch under it, so a narrower view magnifies the cube at the same pixel
    # count (40 -> ~2.2x: the 4 cm cube spans ~8 px instead of ~4 at 120x160).
    top_fovy: float | None = None

    state_dim: int = 14
    action_dim: int = 14
    ee_pose_dim: int = 16

    def __post_init__(self):
        from lerobot_flowpolicies.envs.aloha_tasks import ALOHA_CAMERAS, ALOHA_CONTROL_MODES, aloha_task_spec

        self.task = aloha_task_spec(self.task).name
        check_video_frames(self.video_frames, "aloha_3d --env.video_frames")
        if self.control not in ALOHA_CONTROL_MODES:
            raise ValueError(
                f"aloha_3d --env.control must be one of {ALOHA_CONTROL_MODES}, got {self.control!r}"
            )
        unknown = [c for c in self.cameras if c not in ALOHA_CAMERAS]
        if unknown or not self.cameras:
            raise ValueError(
                f"aloha_3d --env.cameras: unknown or empty {unknown or self.cameras}; choose from {ALOHA_CAMERAS}"
            )
        if self.top_fovy is not None and not 0 < self.top_fovy < 180:
            raise ValueError(
                f"aloha_3d --env.top_fovy: expected degrees in (0, 180) or null, got {self.top_fovy}"
            )
        self.action_dim = 14 if self.control == "joint" else 16
        self._build_features()

    @property
    def gym_kwargs(self) -> dict:
        return {
            **self._common_gym_kwargs(),
            "control": self.control,
            "antialias": self.antialias,
            "mocap_markers": self.mocap_markers,
            "top_fovy": self.top_fovy,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        factories = [_SingleEnvFactory(self, self.task) for _ in range(n_envs)]
        return {self.task: {0: self._vector_env(factories, n_envs, use_async_envs)}}

    def make_single_env(self, task: str | None = None, segmentation: bool = False):
        from lerobot_flowpolicies.envs.aloha_3d import Aloha3DEnv

        return Aloha3DEnv(task or self.task, segmentation=segmentation, **self.gym_kwargs)


@dataclass
class _SingleEnvFactory:
    """Picklable env factory: forkserver workers rebuild the env from its config themselves."""

    config: Env3DConfig
    task: str

    def __call__(self):
        return self.config.make_single_env(self.task)
