"""The dataset-reader speed patch must return exactly what LeRobot's own reader returns."""

import json

import pytest
import torch


def _same_samples_as_stock_reader(root, repo_id: str = "local/mw_test"):
    """Samples (with 2-frame observation history) of the patched and the stock reader; -> the patched dataset."""
    from lerobot.datasets import dataset_reader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.integration import lerobot_patches

    assert lerobot_patches.install_dataset_query_patch()
    reader = dataset_reader.DatasetReader
    meta = LeRobotDataset(repo_id, root=root).meta
    deltas = {k: [-1 / meta.fps, 0.0] for k in meta.features if k.startswith("observation.")}
    deltas["action"] = [i / meta.fps for i in range(-1, 15)]
    ds = LeRobotDataset(repo_id, root=root, delta_timestamps=deltas)
    indices = [0, 17, len(ds) - 1]
    patched = [ds[i] for i in indices]
    current = reader._query_hf_dataset, reader._load_hf_dataset
    reader._query_hf_dataset, reader._load_hf_dataset = (
        lerobot_patches._ORIGINAL,
        lerobot_patches._ORIGINAL_LOAD_HF_DATASET,
    )
    try:
        fresh = LeRobotDataset(repo_id, root=root, delta_timestamps=deltas)
        stock = [fresh[i] for i in indices]
    finally:
        reader._query_hf_dataset, reader._load_hf_dataset = current
    for a, b in zip(patched, stock, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], torch.Tensor):
                assert a[key].dtype == b[key].dtype, key
                assert torch.equal(a[key], b[key]), key
            else:
                assert a[key] == b[key], key
    return ds


@pytest.mark.slow
def test_patched_reader_returns_identical_samples(metaworld_dataset, tmp_path):
    from tests.conftest import run_cli

    # The recording (RGB + depth frames as images, calibration, point clouds, flow labels) and the copy
    # without images that the harness trains 3dfdp on.
    view = tmp_path / "view"
    drop = ["observation.images.corner2", "observation.images.corner2_depth", "observation.ee_pose"]
    run_cli(
        [
            "lerobot-edit-dataset",
            "--repo_id=local/mw_test",
            f"--root={metaworld_dataset}",
            "--new_repo_id=local/mw_view",
            f"--new_root={view}",
            "--operation.type=remove_feature",
            f"--operation.feature_names={json.dumps(drop)}",
        ]
    )
    for root in (metaworld_dataset, view):
        ds = _same_samples_as_stock_reader(root)
        # the torch formatter serves the view; the recording's image columns keep LeRobot's transform
        assert (ds.hf_dataset.format["type"] == "torch") == (root == view), root


@pytest.mark.slow
def test_video_datasets_keep_lerobots_transform(metaworld_dataset, tmp_path):
    """RGB and depth as mp4 (lerobot-record's default): plain parquet columns, but LeRobot's frame-timestamp query
    needs its own format."""
    from tests.production.real_robot_data import build_real_robot_dataset

    root, _, _ = build_real_robot_dataset(
        metaworld_dataset, tmp_path / "video", repo_id="local/video", depth_as_video=True
    )
    ds = _same_samples_as_stock_reader(root, "local/video")
    assert ds.meta.video_keys and ds.hf_dataset.format["type"] != "torch"


def test_history_keys_patch_loads_history_only_for_named_keys(metaworld_dataset):
    """3dfa reads 3 end-effector poses per sample but one RGB-D frame; other configs keep LeRobot's windows."""
    from lerobot.datasets import factory
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_flowpolicies.integration import lerobot_patches
    from lerobot_flowpolicies.policies.flowmatch_actor.configuration_flowmatch_actor import (
        FlowMatchActor3DConfig,
    )

    assert lerobot_patches.install_history_keys_patch()
    assert factory.resolve_delta_timestamps is lerobot_patches._resolve_delta_timestamps_for_history_keys
    meta = LeRobotDataset("local/mw_test", root=metaworld_dataset).meta
    dt = 1 / meta.fps

    deltas = factory.resolve_delta_timestamps(
        FlowMatchActor3DConfig(n_obs_steps=3, horizon=4, n_action_steps=2), meta
    )
    assert set(deltas) == {"observation.ee_pose", "action"}
    assert deltas["observation.ee_pose"] == pytest.approx([-2 * dt, -dt, 0.0])
    assert deltas["action"] == pytest.approx([0.0, dt, 2 * dt, 3 * dt])
    stock = lerobot_patches._ORIGINAL_RESOLVE_DELTA_TIMESTAMPS(FlowMatchActor3DConfig(n_obs_steps=3), meta)
    assert stock["observation.images.corner2_depth"] == pytest.approx([-2 * dt, -dt, 0.0])

    sample = LeRobotDataset("local/mw_test", root=metaworld_dataset, delta_timestamps=deltas)[5]
    assert sample["observation.ee_pose"].shape[0] == 3
    height, width = meta.features["observation.images.corner2"]["shape"][:2]
    assert tuple(sample["observation.images.corner2"].shape) == (3, height, width)
    assert tuple(sample["observation.images.corner2_depth"].shape) == (1, height, width)

    diffusion = DiffusionConfig(n_obs_steps=2)
    assert factory.resolve_delta_timestamps(
        diffusion, meta
    ) == lerobot_patches._ORIGINAL_RESOLVE_DELTA_TIMESTAMPS(diffusion, meta)
