"""The recorder writes a LeRobotDataset v3 that LeRobot itself loads, with every 3D key."""

import json

import numpy as np
import pytest
import torch

from lerobot_flowpolicies.integration import keys
from tests.conftest import run_cli


@pytest.mark.slow
def test_lerobot_loads_recorded_dataset(metaworld_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/mw_test", root=metaworld_dataset)
    assert ds.num_episodes == 2
    feats = ds.meta.features
    assert feats[keys.depth_key("corner2")]["info"]["is_depth_map"] is True
    item = ds[5]
    assert item[keys.rgb_key("corner2")].shape == (3, 64, 64)
    depth_mm = item[keys.depth_key("corner2")]
    assert depth_mm.shape == (1, 64, 64)
    valid = depth_mm[depth_mm > 0]
    assert 100 < float(valid.median()) < 3000, "LeRobot returns depth in millimetres by default"
    assert item[keys.OBS_POINT_CLOUD].shape == (512, 6)
    assert item[keys.intrinsics_key("corner2")].shape == (3, 3)
    assert item[keys.extrinsics_key("corner2")].shape == (4, 4)
    assert item[keys.FLOW_DISPLACEMENTS].shape == (16, 100, 3)
    assert item[keys.FLOW_VALID].shape == (16, 100)
    rgb = item[keys.OBS_POINT_CLOUD][:, 3:]
    assert float(rgb.min()) >= 0.0 and float(rgb.max()) <= 1.0
    meta = json.loads((metaworld_dataset / "meta/flowpolicies_recording.json").read_text())
    assert len(meta["episode_seeds"]) == 2 and 0 < meta["acceptance_rate"] <= 1


@pytest.mark.slow
def test_recorded_episode_regenerates_from_its_seed(metaworld_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.data.record import env_from_recording, load_recording_meta

    env = env_from_recording(load_recording_meta(metaworld_dataset))
    ds = LeRobotDataset("local/mw_test", root=metaworld_dataset, episodes=[1])
    cols = ds.hf_dataset.with_format("numpy")
    obs, _ = env.reset(seed=int(np.asarray(cols["episode_seed"]).ravel()[0]))
    for t in range(10):
        np.testing.assert_allclose(obs["point_cloud"], np.asarray(cols[keys.OBS_POINT_CLOUD][t]), atol=1e-6)
        np.testing.assert_allclose(obs["agent_pos"], np.asarray(cols[keys.OBS_STATE][t]), atol=1e-6)
        obs, *_ = env.step(np.asarray(cols[keys.ACTION][t]))


# LeRobot's built-in policies on these recordings through lerobot-train and lerobot-eval: diffusion in
# tests/bench/test_harness.py (the cpu-smoke protocol: flowpolicies-record -> lerobot-train -> lerobot-eval
# in metaworld_3d), ACT on a full aloha_3d recording with every 3D column in tests/envs/test_aloha_3d_lerobot.py.


def test_unknown_task_fails_before_writing(tmp_path):
    root = tmp_path / "ds"
    proc = run_cli(
        [
            "flowpolicies-record",
            "--env.type=metaworld_3d",
            "--env.task=drawer-opne-v3",
            "--num_episodes=1",
            "--dataset.repo_id=local/bad",
            f"--dataset.root={root}",
        ],
        check=False,
        timeout=300,
    )
    assert proc.returncode != 0
    assert "unknown Meta-World task or group 'drawer-opne-v3'" in proc.stderr
    assert "drawer-open-v3" in proc.stderr  # the valid names are listed
    assert not root.exists()


def test_existing_root_is_not_overwritten(tmp_path):
    root = tmp_path / "ds"
    root.mkdir()
    (root / "keep.txt").write_text("precious")
    from lerobot_flowpolicies.data.record import RecordConfig, record
    from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig

    cfg = RecordConfig(env=MetaWorld3DEnvConfig(task="reach-v3"), num_episodes=1)
    cfg.dataset.root = str(root)
    with pytest.raises(FileExistsError, match="already exists; pass --overwrite=true"):
        record(cfg)
    assert (root / "keep.txt").read_text() == "precious"


def test_env_processor_converts_depth_to_dataset_unit():
    from lerobot_flowpolicies.envs.processor_env3d import Env3DObservationStep

    step = Env3DObservationStep(cameras=["corner2"], depth_unit="mm")
    obs = step.observation({"observation.depth.corner2": torch.full((2, 4, 5, 1), 0.5)})
    assert obs[keys.depth_key("corner2")].shape == (2, 1, 4, 5)
    assert torch.allclose(obs[keys.depth_key("corner2")], torch.tensor(500.0))
    with pytest.raises(KeyError, match="observation.depth.front"):
        Env3DObservationStep(cameras=["front"]).observation({})


def test_execution_noise_drifts_with_its_std_and_correlation_and_leaves_the_label_alone():
    from lerobot_flowpolicies.data.experts import ExecutionNoise

    label = np.arange(4, dtype=np.float32)
    noise = ExecutionNoise(std=0.01, correlation=0.9, dims=[0, 2], seed=7)
    executed = np.stack([noise(label) for _ in range(20000)])
    assert np.array_equal(label, np.arange(4))  # the label is not modified in place
    assert np.all(executed[:, [1, 3]] == label[[1, 3]])
    offsets = executed[:, [0, 2]].astype(np.float64) - label[[0, 2]]
    # AR(1): stationary std 0.01 m, lag-1 autocorrelation 0.9 (~1,000 independent samples per component)
    np.testing.assert_allclose(offsets.std(axis=0), 0.01, rtol=0.1)
    lag1 = [np.corrcoef(offsets[:-1, i], offsets[1:, i])[0, 1] for i in range(2)]
    np.testing.assert_allclose(lag1, 0.9, atol=0.02)
    again = ExecutionNoise(std=0.01, correlation=0.9, dims=[0, 2], seed=7)
    assert np.array_equal(again(label), executed[0])  # seeded by the episode seed: episodes regenerate
    with pytest.raises(ValueError, match=r"action_noise_correlation must be in \[0, 1\), got 1.0"):
        ExecutionNoise(std=0.01, correlation=1.0, dims=[0], seed=0)


def test_action_noise_needs_absolute_ee_positions_and_fails_before_writing(tmp_path):
    from lerobot_flowpolicies.data.record import RecordConfig, record
    from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig

    with pytest.raises(ValueError, match="action_noise_std must be >= 0 metres, got -0.01"):
        RecordConfig(action_noise_std=-0.01)
    with pytest.raises(
        ValueError, match="env.observe_rgb: a recording stores every camera's RGB.*expected true, got false"
    ):
        RecordConfig(env=MetaWorld3DEnvConfig(task="reach-v3", observe_rgb=False))
    cfg = RecordConfig(env=MetaWorld3DEnvConfig(task="reach-v3"), num_episodes=1, action_noise_std=0.01)
    cfg.dataset.root = str(tmp_path / "ds")
    with pytest.raises(
        ValueError,
        match=r"action_noise_std=0.01 needs actions with absolute end-effector "
        r"positions; metaworld_3d has none \(use aloha_3d --env.control=ee",
    ):
        record(cfg)
    assert not (tmp_path / "ds").exists()


@pytest.mark.slow
def test_aloha_ee_recording_with_execution_noise_stores_clean_labels_and_replays(tmp_path):
    """DART-style demos: the env executes label + seeded offset, the dataset keeps the expert's label
    (here with the continuous hand-over script, which the recorder's workers must follow too)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.data.experts import make_expert
    from lerobot_flowpolicies.data.record import (
        RecordConfig,
        env_from_recording,
        executed_actions,
        load_recording_meta,
        record,
    )
    from lerobot_flowpolicies.envs.configs import Aloha3DEnvConfig

    env_cfg = Aloha3DEnvConfig(
        task="AlohaTransferCube-v0", control="ee", image_height=16, image_width=16, num_points=32
    )
    root = tmp_path / "noisy"
    cfg = RecordConfig(
        env=env_cfg,
        num_episodes=1,
        max_attempts=10,
        scene_flow=False,
        action_noise_std=0.01,
        expert_variant="continuous",
    )
    cfg.dataset.repo_id, cfg.dataset.root = "local/noisy", str(root)
    record(cfg)
    meta = load_recording_meta(root)
    assert meta["action_noise_std"] == 0.01 and meta["action_noise_correlation"] == 0.95
    assert meta["expert_variant"] == "continuous"
    seed = meta["episode_seeds"][0]
    cols = LeRobotDataset("local/noisy", root=root).hf_dataset.with_format("numpy")
    labels, ee = np.asarray(cols[keys.ACTION]), np.asarray(cols[keys.OBS_EE_POSE])

    env, expert = env_from_recording(meta), make_expert(env_cfg, "continuous")
    env.reset(seed=seed)
    expert.reset(env, seed)
    open_loop = [t for t in range(len(labels)) if not 220 <= t < 300]  # the expert's correct() is idle there
    np.testing.assert_allclose(
        labels[open_loop], np.stack([expert.ee_action(env, t) for t in open_loop]), atol=1e-6
    )

    executed = executed_actions(meta, env, seed, labels)
    dims = [0, 1, 2, 8, 9, 10]
    assert 0.005 < np.abs(executed - labels)[:, dims].std() < 0.02
    assert np.array_equal(np.delete(executed, dims, axis=1), np.delete(labels, dims, axis=1))

    def replay(actions):
        obs, _ = env.reset(seed=seed)
        poses = []
        for action in actions:
            poses.append(obs["ee_pose"])
            obs, *_ = env.step(action)
        return np.stack(poses)

    np.testing.assert_allclose(replay(executed), ee, atol=1e-5)  # the recorded episode regenerates exactly
    assert np.abs(replay(labels) - ee).max() > 5e-3  # and the noise did move the arms
