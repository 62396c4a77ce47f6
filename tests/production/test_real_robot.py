"""Real-robot data and deployment for 3dfdp, 3dfa and h3dp.

The dataset is laid out like a LeRobot recording of an arm with an RGB-D camera (real_robot_data.py):
RGB and depth as video (`lerobot-record`'s default), depth in millimetres, no point cloud, no
calibration columns, no flow labels; the calibration comes from a file. The policies train on it
with the real `lerobot-train`, and a saved policy runs on single robot observations loaded and fed
the way `lerobot-rollout` does it, on a "robot computer" that does not have the calibration file.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import lerobot_flowpolicies  # noqa: F401  (registers the policy types and processor steps)
from lerobot_flowpolicies.integration import keys
from lerobot_flowpolicies.integration.processor_steps import DepthToMetresStep
from lerobot_flowpolicies.spatial.calibration import load_calibration_file
from tests.conftest import TWO_STEP_TRAIN_ARGS, run_cli
from tests.production.real_robot_data import (
    REAL_REPO_ID,
    build_real_robot_dataset,
    ideal_tracks,
    metres_to_sensor_mm,
    read_fixture,
)

FLOW_REPO_ID = "local/real_robot_like_flow"
# 3dfdp's default workspace box (Meta-World): flow queries are chosen inside it, like the cloud's points.
BOUNDS_MIN, BOUNDS_MAX = [-0.55, 0.3, 0.005], [0.38, 0.97, 0.8]
COMMON_TRAIN_ARGS = [*TWO_STEP_TRAIN_ARGS, "--log_freq=1"]
# Tiny models, as in tests/policies/*'s end-to-end tests.
POLICY_ARGS = {
    "3dfdp": [
        "--policy.down_dims=[32,64]",
        "--policy.flow_transformer_dim=32",
        "--policy.flow_transformer_layers=1",
        "--policy.flow_transformer_heads=4",
        "--policy.num_inference_steps=2",
        "--policy.n_groups=4",
        "--policy.action_flow_source=predicted",
        "--policy.num_points=256",
    ],
    "3dfa": [
        "--policy.backbone=resnet18",
        "--policy.backbone_num_stages=2",
        "--policy.use_group_norm=true",
        "--policy.num_self_attn_layers=1",
        "--policy.horizon=8",
        "--policy.n_action_steps=4",
    ],
    "h3dp": [
        "--policy.encoder_channels=[4,8]",
        "--policy.codebook_size=32",
        "--policy.codebook_dim=16",
        "--policy.scales=[[1,1],[2,2],[3,3],[4,4]]",
        "--policy.down_dims=[16,32]",
        "--policy.n_groups=4",
        "--policy.num_inference_steps=4",
    ],
}
NEEDS_CALIBRATION = {"3dfdp", "3dfa"}


@pytest.fixture(scope="module")
def real_robot(metaworld_dataset, tmp_path_factory) -> SimpleNamespace:
    base = tmp_path_factory.mktemp("real_robot")
    root, calibration, cam = build_real_robot_dataset(metaworld_dataset, base / "real", depth_as_video=True)
    return SimpleNamespace(base=base, root=root, calibration=calibration, camera=cam)


@pytest.fixture(scope="module")
def real_robot_with_flow(real_robot, metaworld_dataset) -> SimpleNamespace:
    """The same dataset plus 3dfdp flow labels lifted from (ideal) 2D point tracks."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.data.flow_from_tracks import add_flow_labels_from_tracks

    tracks = ideal_tracks(metaworld_dataset)
    root = real_robot.base / "real_flow"
    add_flow_labels_from_tracks(
        LeRobotDataset(REAL_REPO_ID, root=real_robot.root),
        {ep: (t["tracks"], t["visible"]) for ep, t in tracks.items()},
        real_robot.camera,
        real_robot.calibration,
        root,
        repo_id=FLOW_REPO_ID,
        bounds_min=BOUNDS_MIN,
        bounds_max=BOUNDS_MAX,
    )
    return SimpleNamespace(root=root, tracks=tracks)


@pytest.fixture(scope="module")
def trained(real_robot, request):
    """train(policy) -> (checkpoint, the calibration file it was trained with, stdout); each policy once."""
    cache: dict[str, tuple[Path, Path | None, str]] = {}

    def train(policy: str):
        if policy not in cache:
            if policy == "3dfdp":
                repo_id, root = FLOW_REPO_ID, request.getfixturevalue("real_robot_with_flow").root
            else:
                repo_id, root = REAL_REPO_ID, real_robot.root
            calib = None
            extra = []
            if policy in NEEDS_CALIBRATION:  # a copy per policy: the inference test deletes it
                calib = real_robot.base / f"{policy}_calibration.json"
                shutil.copy(real_robot.calibration, calib)
                extra = [f"--policy.calibration_file={calib}"]
            out = real_robot.base / f"train_{policy}"
            proc = run_cli(
                [
                    "lerobot-train",
                    f"--policy.type={policy}",
                    f"--dataset.repo_id={repo_id}",
                    f"--dataset.root={root}",
                    f"--output_dir={out}",
                    *COMMON_TRAIN_ARGS,
                    *POLICY_ARGS[policy],
                    *extra,
                ],
                timeout=600,
            )
            cache[policy] = (
                out / "checkpoints" / "last" / "pretrained_model",
                calib,
                proc.stdout + proc.stderr,
            )
        return cache[policy]

    return train


# ---------------------------------------------------------------------------------------------
# the dataset
# ---------------------------------------------------------------------------------------------
def test_real_robot_dataset_has_only_what_a_robot_records(real_robot, metaworld_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cam = real_robot.camera
    ds = LeRobotDataset(REAL_REPO_ID, root=real_robot.root)
    user_keys = {
        k
        for k in ds.meta.features
        if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")
    }
    assert user_keys == {
        keys.OBS_STATE,
        keys.OBS_EE_POSE,
        keys.ACTION,
        keys.rgb_key(cam),
        keys.depth_key(cam),
    }
    depth_ft = ds.meta.features[keys.depth_key(cam)]
    assert ds.meta.features[keys.rgb_key(cam)]["dtype"] == "video" and depth_ft["dtype"] == "video"
    assert depth_ft["info"]["is_depth_map"] is True and depth_ft["info"]["depth_unit"] == "mm"

    # the calibration file holds the camera the fixture recorded per frame
    data, _, _ = read_fixture(metaworld_dataset)
    cal = load_calibration_file(real_robot.calibration)[cam]
    np.testing.assert_allclose(cal["intrinsics"], data[keys.intrinsics_key(cam)][0], atol=1e-6)
    np.testing.assert_allclose(cal["extrinsics"], data[keys.extrinsics_key(cam)][0], atol=1e-6)

    # depth video: measurements come back within the 12-bit quantizer's step, holes as its 10 mm floor,
    # which the policies' depth step turns back into "no measurement"
    sensor = metres_to_sensor_mm(data[keys.depth_key(cam)][10]).astype(np.float32)
    decoded = ds[10][keys.depth_key(cam)]
    holes = sensor == 0
    assert holes.any() and (~holes).any()
    assert np.abs(decoded[0].numpy()[~holes] - sensor[~holes]).max() <= 2.0
    assert np.unique(decoded[0].numpy()[holes]).tolist() == [10.0]
    step = DepthToMetresStep(cameras=[cam], depth_unit="mm")
    metres = step.observation({keys.depth_key(cam): decoded[None]})[keys.depth_key(cam)]
    assert float(metres[0, 0][torch.as_tensor(holes)].abs().max()) == 0.0
    assert float(metres[0, 0][torch.as_tensor(~holes)].min()) > 0.1


def test_uint16_png_depth_round_trips_exactly(metaworld_dataset, tmp_path):
    """Depth stored as images (lossless 16-bit PNG) instead: the millimetres come back exactly."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, _, cam = build_real_robot_dataset(metaworld_dataset, tmp_path / "png", depth_as_video=False)
    ds = LeRobotDataset(REAL_REPO_ID, root=root)
    assert ds.meta.features[keys.depth_key(cam)]["dtype"] == "image"
    data, _, _ = read_fixture(metaworld_dataset)
    for i in (0, 50, 150):
        assert np.array_equal(
            ds[i][keys.depth_key(cam)][0].numpy(),
            metres_to_sensor_mm(data[keys.depth_key(cam)][i]).astype(np.float32),
        )


def test_flow_labels_from_tracks_follow_the_true_motion(real_robot, real_robot_with_flow):
    """Lifted ideal tracks land on the simulator's true positions; the columns are stored per (episode, frame)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.data.flow_from_tracks import (
        episode_depth_metres,
        flow_labels_from_points,
        lift_tracks,
    )

    cam = real_robot.camera
    ds = LeRobotDataset(FLOW_REPO_ID, root=real_robot_with_flow.root)
    cal = load_calibration_file(real_robot.calibration)[cam]
    ep = 1
    t = real_robot_with_flow.tracks[ep]
    depth = episode_depth_metres(ds, ep, keys.depth_key(cam))
    points, known = lift_tracks(t["tracks"], t["visible"], depth, cal["intrinsics"], cal["extrinsics"])
    err = np.linalg.norm(points - t["world"], axis=-1)[known]
    assert known.mean() > 0.6
    assert np.median(err) < 0.003 and np.percentile(err, 90) < 0.01  # metres; measured 1.0 mm / 6.0 mm

    labels = flow_labels_from_points(points, known, 100, 16, BOUNDS_MIN, BOUNDS_MAX)
    first = int(ds.meta.episodes[ep]["dataset_from_index"])
    for frame in (0, 7):
        item = ds[first + frame]
        for key in keys.SCENE_FLOW_KEYS:
            np.testing.assert_allclose(item[key].numpy(), labels[key][frame], atol=1e-6)
    assert labels[keys.FLOW_VALID][7].mean() > 0.3 and np.abs(labels[keys.FLOW_DISPLACEMENTS][7]).max() > 1e-3
    for key in keys.SCENE_FLOW_KEYS:
        assert key in ds.meta.stats  # 3dfdp's flow scale comes from the displacement stats
    assert np.asarray(ds.meta.stats[keys.FLOW_DISPLACEMENTS]["q99"]).shape == (3,)


# ---------------------------------------------------------------------------------------------
# training with the real lerobot-train
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("policy", ["3dfdp", "3dfa", "h3dp"])
def test_lerobot_train_on_real_robot_data(policy, trained, real_robot):
    ckpt, calib, log = trained(policy)
    assert (ckpt / "model.safetensors").is_file()
    cfg = json.loads((ckpt / "config.json").read_text())
    cam = real_robot.camera
    assert not any(
        k.startswith(
            (
                "observation.intrinsics",
                "observation.extrinsics",
                keys.OBS_POINT_CLOUD,
                "observation.scene_flow",
            )
        )
        for k in cfg["input_features"]
    )
    assert keys.depth_key(cam) in cfg["input_features"]
    if policy in NEEDS_CALIBRATION:
        # the checkpoint carries the calibration itself, not only the training machine's path to it
        saved = load_calibration_file(calib)[cam]
        assert np.allclose(cfg["calibration"]["cameras"][cam]["intrinsics"], saved["intrinsics"])
        assert np.allclose(cfg["calibration"]["cameras"][cam]["world_from_camera"], saved["extrinsics"])
    if policy == "3dfdp":
        assert cfg["point_cloud_cameras"] == [cam] and cfg["use_flow"] is True
        assert "flow_loss:" in log
        pre = json.loads((ckpt / "policy_preprocessor.json").read_text())
        step = next(s for s in pre["steps"] if s["registry_name"] == "flowpolicies_point_cloud_from_depth")
        assert step["config"]["calibration"] == cfg["calibration"]
    if policy == "h3dp":
        # the layering range comes from the depth stats, converted from the dataset's mm: the 3 m sensor range
        assert cfg["depth_min"] == 0.0 and 2.9 < cfg["depth_max"] <= 3.0


@pytest.mark.slow
def test_3dfdp_without_flow_labels_says_what_is_needed_and_trains_flow_free(real_robot):
    args = [
        "lerobot-train",
        "--policy.type=3dfdp",
        f"--dataset.repo_id={REAL_REPO_ID}",
        f"--dataset.root={real_robot.root}",
        f"--policy.calibration_file={real_robot.calibration}",
        *COMMON_TRAIN_ARGS,
        *POLICY_ARGS["3dfdp"],
    ]
    proc = run_cli([*args, f"--output_dir={real_robot.base / 'noflow_fail'}"], check=False, timeout=600)
    assert proc.returncode != 0
    err = proc.stdout + proc.stderr
    assert f"the dataset '{REAL_REPO_ID}' has no scene-flow labels" in err
    assert "flow_from_tracks.add_flow_labels_from_tracks" in err and "--policy.use_flow=false" in err
    out = real_robot.base / "noflow"
    run_cli([*args, "--policy.use_flow=false", f"--output_dir={out}"], timeout=600)
    assert (
        json.loads((out / "checkpoints/last/pretrained_model/config.json").read_text())["use_flow"] is False
    )


# ---------------------------------------------------------------------------------------------
# single-observation inference, as lerobot-rollout does it
# ---------------------------------------------------------------------------------------------
def _robot_observation(policy: str, metaworld_dataset: Path, cam: str, frame: int = 10):
    """(robot hardware features, one raw robot observation, rename_map), as a Robot would report them.

    3dfa reads `observation.ee_pose`; LeRobot packs every robot float into `observation.state`, so a
    robot whose observation is its end-effector pose maps it with rollout's `--rename_map`.
    """
    data, _, _ = read_fixture(metaworld_dataset)
    if policy == "3dfa":
        names, values = [f"ee_{i}" for i in range(8)], data[keys.OBS_EE_POSE][frame]
        rename = {keys.OBS_STATE: keys.OBS_EE_POSE}
    else:
        names, values = ["hand_x", "hand_y", "hand_z", "gripper"], data[keys.OBS_STATE][frame]
        rename = {}
    rgb = data[keys.rgb_key(cam)][frame]
    depth = metres_to_sensor_mm(data[keys.depth_key(cam)][frame])[
        ..., None
    ]  # (H, W, 1) uint16 mm, as RealSense
    hw = {**dict.fromkeys(names, float), cam: rgb.shape, f"{cam}_depth": depth.shape}
    raw = {**{n: float(v) for n, v in zip(names, values)}, cam: rgb, f"{cam}_depth": depth}
    return hw, raw, rename


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["3dfdp", "3dfa", "h3dp"])
def test_single_observation_inference_like_lerobot_rollout(policy, trained, real_robot, metaworld_dataset):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies import get_policy_class, make_pre_post_processors
    from lerobot.policies.utils import prepare_observation_for_inference
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    ckpt, calib, _ = trained(policy)
    if calib is not None:
        calib.unlink()  # the robot computer does not have the training machine's calibration file

    # lerobot.rollout: RolloutConfig.__post_init__ + context._load_pretrained_policy + make_pre_post_processors
    cfg = PreTrainedConfig.from_pretrained(str(ckpt))
    cfg.pretrained_path = str(ckpt)
    pol = get_policy_class(cfg.type).from_pretrained(cfg.pretrained_path, config=cfg).to("cpu")
    pol.eval()
    hw, raw, rename = _robot_observation(policy, metaworld_dataset, real_robot.camera)
    pre, post = make_pre_post_processors(
        policy_cfg=cfg,
        pretrained_path=cfg.pretrained_path,
        dataset_stats=None,
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": rename},
        },
    )
    # lerobot.rollout.inference.sync: build_dataset_frame -> prepare_observation_for_inference -> pre -> policy -> post
    features = hw_to_dataset_features(hw, "observation", use_video=True)
    frame = build_dataset_frame(features, raw, prefix="observation")
    assert frame[keys.depth_key(real_robot.camera)].dtype == np.uint16

    def act(observation):
        pol.reset()
        torch.manual_seed(0)
        with torch.inference_mode():
            return post(pol.select_action(pre(observation)))

    def batched():  # fresh tensors for every call: the pipeline may replace values in the dict it gets
        return prepare_observation_for_inference(
            dict(frame), torch.device("cpu"), "open the drawer", "real_arm"
        )

    action = act(batched())
    assert action.shape == (1, 4) and torch.isfinite(action).all()
    # the same observation without a batch dim (what the policy's own batching steps exist for)
    single = {k: v[0] if isinstance(v, torch.Tensor) else v for k, v in batched().items()}
    assert single[keys.rgb_key(real_robot.camera)].shape == (3, 64, 64)
    assert single[keys.depth_key(real_robot.camera)].shape == (1, 64, 64)
    assert torch.equal(act(single), action)
    # and once more batched: the seed, not state left from the calls before, decides the sample
    assert torch.equal(act(batched()), action)
