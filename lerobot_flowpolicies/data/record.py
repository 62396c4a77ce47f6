"""`flowpolicies-record`: scripted-expert demonstrations -> LeRobotDataset v3 with depth and scene flow.

    flowpolicies-record --env.type=metaworld_3d --env.task=drawer-open-v3 --num_episodes=10 \
        --dataset.repo_id=local/mw_drawer --dataset.root=DIR

Episodes are simulated in worker processes (one env each) and written in seed order by the main
process, so the dataset does not depend on the worker count. Seeds are tried from `seed_start`
upward; only successful episodes are kept, and every kept episode's seed is stored (per frame as
`episode_seed` and in `meta/flowpolicies_recording.json`) so any episode can be regenerated
(with `action_noise_std`, the DART-style execution noise is seeded by the episode seed too).

Bad input loses nothing: the task, cameras and crop box are checked on a probe env before the dataset
root is created; each episode is checked whole (finite values, plausible metric depth, valid
calibration; `check_frame`) before its first frame is written; an error stops the recording with the
finished episodes saved and `meta/flowpolicies_recording.json` listing their seeds.
"""

import json
import logging
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from lerobot.envs.configs import EnvConfig

from lerobot_flowpolicies.data.experts import ExecutionNoise, make_expert
from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig
from lerobot_flowpolicies.integration import keys
from lerobot_flowpolicies.integration.recording import RECORDING_META, env_config_from_recording
from lerobot_flowpolicies.spatial.calibration import validate_extrinsics, validate_intrinsics

FLOW_QUERY_POINTS_MODES = ("per_frame", "tracked")  # the 3dfdp policy's query_points values


@dataclass
class DatasetOutputConfig:
    repo_id: str = "local/flowpolicies_demo"
    # Where the dataset goes; default: LeRobot's cache ($HF_LEROBOT_HOME/<repo_id>).
    root: str | None = None
    # RGB as mp4 video (LeRobot's default for real robots) or lossless PNG frames; depth is always lossless.
    video: bool = False
    private: bool = False


@dataclass
class RecordConfig:
    env: EnvConfig = field(default_factory=MetaWorld3DEnvConfig)
    dataset: DatasetOutputConfig = field(default_factory=DatasetOutputConfig)
    num_episodes: int = 10
    seed_start: int = 0
    # Stop after this many tried seeds even if fewer episodes succeeded (default 5 x num_episodes).
    max_attempts: int | None = None
    # Exact 3D scene-flow labels for 3D FDP (observation.scene_flow.*).
    scene_flow: bool = True
    flow_num_queries: int = 100
    flow_horizon: int = 16
    # Query points of the flow labels: "per_frame" (FPS on every frame's cloud) or "tracked" (FPS on the
    # episode's first frame, those points followed exactly through the body poses: the 3D FDP paper's).
    flow_query_points: str = "per_frame"
    # DART-style execution noise (metres, stationary std of a drifting offset on the executed end-effector
    # positions; the stored action stays the expert's clean one): demos that show the way back to the
    # expert's path. 0 = off. Needs a control mode with absolute ee positions (aloha_3d control=ee).
    action_noise_std: float = 0.0
    # Per-step correlation of that offset (0.95 at 50 Hz: it drifts over ~0.4 s).
    action_noise_correlation: float = 0.95
    # One of the task's alternative scripted demonstrations (None: its default script); aloha_3d
    # AlohaTransferCube-v0 has "continuous" (the receiving arm never stops before its grasp).
    expert_variant: str | None = None
    num_workers: int = 1
    overwrite: bool = False
    push_to_hub: bool = False

    def __post_init__(self):
        if self.num_episodes < 1:
            raise ValueError(f"num_episodes must be >= 1, got {self.num_episodes}")
        if self.num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {self.num_workers}")
        ExecutionNoise.check(self.action_noise_std, self.action_noise_correlation)
        if not getattr(self.env, "observe_rgb", True):
            raise ValueError(
                "env.observe_rgb: a recording stores every camera's RGB (observation.images.<camera>), "
                "expected true, got false; --env.observe_rgb=false is for evaluating policies that read no RGB"
            )
        if self.flow_query_points not in FLOW_QUERY_POINTS_MODES:
            raise ValueError(
                f"flow_query_points must be one of {FLOW_QUERY_POINTS_MODES}, got {self.flow_query_points!r}"
            )


# -- features ------------------------------------------------------------------------------


def dataset_features(cfg: RecordConfig, state_dim: int, action_dim: int, ee_dim: int) -> dict:
    env = cfg.env
    h, w = env.image_height, env.image_width
    rgb_dtype = "video" if cfg.dataset.video else "image"
    feats: dict[str, dict] = {
        keys.OBS_STATE: {"dtype": "float32", "shape": (state_dim,), "names": None},
        keys.ACTION: {"dtype": "float32", "shape": (action_dim,), "names": None},
        keys.OBS_POINT_CLOUD: {
            "dtype": "float32",
            "shape": (env.num_points, 6),
            "names": ["point", "xyzrgb"],
        },
        keys.OBS_EE_POSE: {"dtype": "float32", "shape": (ee_dim,), "names": None},
        "episode_seed": {"dtype": "int64", "shape": (1,), "names": None},
    }
    for cam in env.cameras:
        feats[keys.rgb_key(cam)] = {
            "dtype": rgb_dtype,
            "shape": (h, w, 3),
            "names": ["height", "width", "channels"],
        }
        feats[keys.depth_key(cam)] = {
            "dtype": "image",
            "shape": (h, w, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},
        }
        feats[keys.intrinsics_key(cam)] = {"dtype": "float32", "shape": (3, 3), "names": None}
        feats[keys.extrinsics_key(cam)] = {"dtype": "float32", "shape": (4, 4), "names": None}
    if cfg.scene_flow:
        m, t_f = cfg.flow_num_queries, cfg.flow_horizon
        feats[keys.FLOW_QUERY_POINTS] = {"dtype": "float32", "shape": (m, 3), "names": None}
        feats[keys.FLOW_DISPLACEMENTS] = {"dtype": "float32", "shape": (t_f, m, 3), "names": None}
        feats[keys.FLOW_VALID] = {"dtype": "float32", "shape": (t_f, m), "names": None}
    return feats


# -- one episode (runs in a worker) ------------------------------------------------------------

_WORKER: dict = {}


def _worker_init(cfg_dict: dict, env_type: str):
    import torch

    torch.set_num_threads(1)
    from lerobot.envs.configs import EnvConfig

    env_cfg = EnvConfig.get_choice_class(env_type)(**cfg_dict["env"])
    _WORKER["cfg"] = cfg_dict
    _WORKER["env"] = env_cfg.make_single_env(segmentation=cfg_dict["scene_flow"])
    _WORKER["expert"] = make_expert(env_cfg, cfg_dict["expert_variant"])


def run_episode(seed: int) -> dict:
    """Roll out the expert from ``seed``; returns frames (and labels) or just the failure."""
    env, expert, cfg = _WORKER["env"], _WORKER["expert"], _WORKER["cfg"]
    obs, _ = env.reset(seed=seed)
    expert.reset(env, seed)
    noise = ExecutionNoise.for_episode(
        expert, env, seed, cfg["action_noise_std"], cfg["action_noise_correlation"]
    )
    frames, poses, body_ids = [], [], []
    success = False
    for _ in range(env._max_episode_steps):
        action = np.asarray(expert.act(env, obs), dtype=np.float32)
        frames.append((obs, action))
        if cfg["scene_flow"]:
            poses.append(env.body_poses())
            body_ids.append(env.last_point_body_ids.copy())
        obs, _, terminated, truncated, info = env.step(action if noise is None else noise(action))
        if info.get("is_success"):
            success = True
            break
        if terminated or truncated:
            break
    if not success:
        return {"seed": seed, "success": False, "frames": None}
    episode = [_frame_dict(o, a, env.cameras, seed) for o, a in frames]
    if cfg["scene_flow"]:
        poses.append(env.body_poses())  # pose after the last action, so the last frame has a next step
        _add_scene_flow(
            episode,
            np.stack(poses),
            body_ids,
            cfg["flow_num_queries"],
            cfg["flow_horizon"],
            cfg["flow_query_points"],
        )
    return {"seed": seed, "success": True, "frames": episode}


def _frame_dict(obs: dict, action: np.ndarray, cameras, seed: int) -> dict:
    frame = {
        keys.OBS_STATE: np.asarray(obs["agent_pos"], dtype=np.float32),
        keys.ACTION: action,
        keys.OBS_POINT_CLOUD: obs["point_cloud"].astype(np.float32),
        keys.OBS_EE_POSE: obs["ee_pose"].astype(np.float32),
        "episode_seed": np.array([seed], dtype=np.int64),
    }
    for cam in cameras:
        frame[keys.rgb_key(cam)] = obs["pixels"][cam]
        frame[keys.depth_key(cam)] = obs[keys.env_depth_key(cam)].astype(np.float32)
        frame[keys.intrinsics_key(cam)] = obs[f"intrinsics.{cam}"].astype(np.float32)
        frame[keys.extrinsics_key(cam)] = obs[f"extrinsics.{cam}"].astype(np.float32)
    return frame


def _add_scene_flow(
    episode: list[dict],
    poses: np.ndarray,
    body_ids: list[np.ndarray],
    m: int,
    horizon: int,
    query_points: str = "per_frame",
):
    """Flow labels of every frame; ``query_points="tracked"`` follows the first frame's FPS points."""
    from lerobot_flowpolicies.data.scene_flow import scene_flow_labels, select_query_points, tracked_points

    if query_points == "tracked":
        first = episode[0][keys.OBS_POINT_CLOUD]
        idx0 = select_query_points(first, m)
        ids0 = body_ids[0][idx0]
        track = tracked_points(first[idx0, :3].astype(np.float64), ids0, poses)  # (frames + 1, M, 3)
    for t, frame in enumerate(episode):
        if query_points == "tracked":
            queries, ids = track[t], ids0
        else:
            cloud = frame[keys.OBS_POINT_CLOUD]
            idx = select_query_points(cloud, m)
            queries, ids = cloud[idx, :3], body_ids[t][idx]
        disp, valid = scene_flow_labels(queries, ids, poses, t, horizon)
        frame[keys.FLOW_QUERY_POINTS] = queries.astype(np.float32)
        frame[keys.FLOW_DISPLACEMENTS] = disp
        frame[keys.FLOW_VALID] = valid


def check_frame(frame: dict, cameras, where: str) -> None:
    """Raise (naming the key) on a frame a policy's preprocessor would reject, before it is written."""
    import torch

    from lerobot_flowpolicies.integration.processor_steps import check_depth_metres

    for key in (keys.OBS_STATE, keys.ACTION, keys.OBS_POINT_CLOUD, keys.OBS_EE_POSE):
        bad = ~np.isfinite(frame[key])
        if bad.any():
            raise ValueError(f"{where}: {key} must be finite, found {int(bad.sum())} NaN/inf values")
    for cam in cameras:
        depth = torch.from_numpy(np.asarray(frame[keys.depth_key(cam)]))
        check_depth_metres(depth, f"{where}: {keys.depth_key(cam)}", "m")
        validate_intrinsics(frame[keys.intrinsics_key(cam)], f"{where}: {keys.intrinsics_key(cam)}")
        validate_extrinsics(frame[keys.extrinsics_key(cam)], f"{where}: {keys.extrinsics_key(cam)}")


# -- the CLI -----------------------------------------------------------------------------------


def _check_disk(root: Path, cfg: RecordConfig):
    h, w = cfg.env.image_height, cfg.env.image_width
    per_frame = len(cfg.env.cameras) * h * w * (3 + 4) + cfg.env.num_points * 24
    if cfg.scene_flow:
        per_frame += cfg.flow_num_queries * cfg.flow_horizon * 16
    need = per_frame * cfg.env.episode_length * cfg.num_episodes
    probe = root
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < need:
        raise OSError(
            f"not enough disk space under {probe}: recording needs up to {need / 1e9:.2f} GB, {free / 1e9:.2f} GB free"
        )


def record(cfg: RecordConfig) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME
    from tqdm import tqdm

    env_cfg = cfg.env
    expert = make_expert(
        env_cfg, cfg.expert_variant
    )  # fail fast on an unknown task or env type, before any file is written
    root = Path(cfg.dataset.root) if cfg.dataset.root else HF_LEROBOT_HOME / cfg.dataset.repo_id
    if root.exists():
        if not cfg.overwrite:
            raise FileExistsError(
                f"dataset root {str(root)!r} already exists; pass --overwrite=true to replace it"
            )
        shutil.rmtree(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    _check_disk(root.parent, cfg)

    probe_env = env_cfg.make_single_env()
    probe_env.reset(seed=cfg.seed_start)  # cameras and crop box are checked on a real frame, before any write
    state_dim = probe_env.observation_space["agent_pos"].shape[0]
    ee_dim = probe_env.observation_space["ee_pose"].shape[0]
    action_dim = probe_env.action_space.shape[0]
    task_description = probe_env.task_description
    noise_dims = expert.position_action_dims(probe_env)
    probe_env.close()
    if cfg.action_noise_std > 0 and noise_dims is None:
        control = getattr(env_cfg, "control", None)
        raise ValueError(
            f"action_noise_std={cfg.action_noise_std} needs actions with absolute end-effector positions; "
            f"{env_cfg.type}" + (f" control={control!r}" if control else "") + " has none "
            "(use aloha_3d --env.control=ee, or action_noise_std=0)"
        )

    features = dataset_features(cfg, state_dim, action_dim, ee_dim)
    dataset = LeRobotDataset.create(
        cfg.dataset.repo_id,
        fps=env_cfg.fps,
        features=features,
        root=root,
        robot_type=env_cfg.type,
        use_videos=cfg.dataset.video,
    )
    # The labels' recipe: what each worker needs and what the recording file documents.
    recipe = {
        "scene_flow": cfg.scene_flow,
        "flow_num_queries": cfg.flow_num_queries,
        "flow_horizon": cfg.flow_horizon,
        "flow_query_points": cfg.flow_query_points,
        "action_noise_std": cfg.action_noise_std,
        "action_noise_correlation": cfg.action_noise_correlation,
    }
    cfg_dict = {"env": _env_fields(env_cfg), **recipe, "expert_variant": cfg.expert_variant}
    max_attempts = cfg.max_attempts or 5 * cfg.num_episodes
    seeds = range(cfg.seed_start, cfg.seed_start + max_attempts)
    kept, rejected, frames_written = [], [], 0
    start = time.perf_counter()
    ctx = mp.get_context("forkserver")
    pool = None
    try:
        if cfg.num_workers > 1:
            pool = ctx.Pool(cfg.num_workers, initializer=_worker_init, initargs=(cfg_dict, env_cfg.type))
            results = pool.imap(run_episode, seeds)
        else:
            _worker_init(cfg_dict, env_cfg.type)
            results = (run_episode(s) for s in seeds)
        with tqdm(total=cfg.num_episodes, desc=f"recording {env_cfg.task}", unit="episode") as bar:
            for result in results:
                if not result["success"]:
                    rejected.append(result["seed"])
                    bar.set_postfix(accepted=len(kept), rejected=len(rejected))
                    continue
                for t, frame in enumerate(result["frames"]):  # the whole episode, before its first write
                    check_frame(frame, env_cfg.cameras, f"episode seed {result['seed']}, frame {t}")
                for frame in result["frames"]:
                    dataset.add_frame({**frame, "task": task_description})
                dataset.save_episode()
                kept.append(result["seed"])
                frames_written += len(result["frames"])
                bar.update(1)
                bar.set_postfix(accepted=len(kept), rejected=len(rejected))
                if len(kept) == cfg.num_episodes:
                    break
    except KeyboardInterrupt:
        logging.warning("interrupted: keeping the %d complete episodes recorded so far", len(kept))
    finally:
        if pool is not None:
            pool.terminate()
        dataset.finalize()
        # also on an error: the episodes saved so far stay documented and regenerable from their seeds
        wall = time.perf_counter() - start
        tried = len(kept) + len(rejected)
        summary = {
            "env": env_cfg.type,
            "task": env_cfg.task,
            "env_config": _env_fields(env_cfg),
            "episode_seeds": kept,
            "rejected_seeds": rejected,
            "acceptance_rate": len(kept) / tried if tried else 0.0,
            "frames": frames_written,
            "wall_s": wall,
            "frames_per_s": frames_written / wall if wall else 0.0,
            "num_workers": cfg.num_workers,
            **recipe,
            "expert_variant": expert.variant,
        }
        (root / RECORDING_META).write_text(json.dumps(summary, indent=2))
    if len(kept) < cfg.num_episodes:
        logging.warning(
            "only %d of %d requested episodes succeeded within %d seeds (acceptance %.0f%%)",
            len(kept),
            cfg.num_episodes,
            tried,
            100 * summary["acceptance_rate"],
        )
    print(
        f"recorded {len(kept)} episodes ({frames_written} frames, {summary['frames_per_s']:.1f} frames/s, "
        f"expert acceptance {len(kept)}/{tried}) to {root}"
    )
    if cfg.push_to_hub:
        dataset.push_to_hub(private=cfg.dataset.private)
    return root


def _env_fields(env_cfg) -> dict:
    """Constructor fields of an env config (what a worker needs to rebuild it)."""
    data = asdict(env_cfg)
    for derived in ("features", "features_map"):
        data.pop(derived, None)
    return data


def load_recording_meta(root: str | Path) -> dict:
    path = Path(root) / RECORDING_META
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: was this dataset written by flowpolicies-record?")
    return json.loads(path.read_text())


def env_from_recording(meta: dict):
    """A fresh single env configured exactly as the one that recorded ``meta`` (to regenerate episodes)."""
    return env_config_from_recording(meta).make_single_env()


def executed_actions(meta: dict, env, seed: int, actions: np.ndarray) -> np.ndarray:
    """What the env executed in the episode of ``seed``: the stored labels plus the recording's seeded
    execution noise (none unless it was recorded with ``action_noise_std``), for replaying it."""
    std = meta.get("action_noise_std", 0.0)
    if not std:
        return np.asarray(actions)
    expert = make_expert(env_config_from_recording(meta), meta.get("expert_variant"))
    noise = ExecutionNoise.for_episode(expert, env, seed, std, meta["action_noise_correlation"])
    return np.stack([noise(a) for a in np.asarray(actions, dtype=np.float32)])


def main():
    os.environ.setdefault("MUJOCO_GL", "egl")
    from lerobot.configs import parser

    # our env types are registered: importing this module ran the package's registration (__init__.py)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    parser.wrap()(record)()


if __name__ == "__main__":
    main()
