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
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.integration.arrow_format import FORMAT_TYPE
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
    images_only = tmp_path / "images_only"  # what LeRobot's diffusion trains on: nothing for the Arrow format
    arrays = [
        k
        for k in LeRobotDataset("local/mw_test", root=metaworld_dataset).meta.features
        if k.startswith(
            (
                "observation.point_cloud",
                "observation.scene_flow",
                "observation.intrinsics",
                "observation.extrinsics",
            )
        )
    ]
    run_cli(
        [
            "lerobot-edit-dataset",
            "--repo_id=local/mw_test",
            f"--root={metaworld_dataset}",
            "--new_repo_id=local/mw_images",
            f"--new_root={images_only}",
            "--operation.type=remove_feature",
            f"--operation.feature_names={json.dumps(arrays)}",
        ]
    )
    for root in (metaworld_dataset, view, images_only):
        ds = _same_samples_as_stock_reader(root)
        # point clouds and flow are read from their Arrow buffers; a dataset without array columns keeps
        # LeRobot's transform as it is
        assert (ds.hf_dataset.format["type"] == FORMAT_TYPE) == (root != images_only), root


@pytest.mark.slow
def test_video_datasets_read_the_same_samples(metaworld_dataset, tmp_path):
    """RGB and depth as mp4 (lerobot-record's default): LeRobot's frame-timestamp query reads the parquet's
    timestamps through the same format."""
    from tests.production.real_robot_data import build_real_robot_dataset

    root, _, _ = build_real_robot_dataset(
        metaworld_dataset, tmp_path / "video", repo_id="local/video", depth_as_video=True
    )
    ds = _same_samples_as_stock_reader(root, "local/video")
    assert ds.meta.video_keys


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


def test_3dfdp_reads_the_flow_labels_of_the_current_frame_only(metaworld_dataset):
    """State and cloud keep their n_obs_steps history; the labels, of which the loss reads the current frame's,
    are loaded once, and equal the last step of LeRobot's window."""
    from lerobot.datasets import factory
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.integration import lerobot_patches
    from lerobot_flowpolicies.integration.keys import OBS_POINT_CLOUD, SCENE_FLOW_KEYS
    from lerobot_flowpolicies.policies.flow_diffusion.configuration_flow_diffusion import (
        FlowDiffusion3DConfig,
    )

    assert lerobot_patches.install_history_keys_patch()
    meta = LeRobotDataset("local/mw_test", root=metaworld_dataset).meta
    cfg = FlowDiffusion3DConfig(n_obs_steps=2)
    deltas = factory.resolve_delta_timestamps(cfg, meta)
    stock_deltas = lerobot_patches._ORIGINAL_RESOLVE_DELTA_TIMESTAMPS(cfg, meta)
    assert not set(SCENE_FLOW_KEYS) & set(deltas)
    assert set(SCENE_FLOW_KEYS) <= set(stock_deltas)
    assert deltas[OBS_POINT_CLOUD] == stock_deltas[OBS_POINT_CLOUD] and len(deltas[OBS_POINT_CLOUD]) == 2
    ours = LeRobotDataset("local/mw_test", root=metaworld_dataset, delta_timestamps=deltas)
    stock = LeRobotDataset("local/mw_test", root=metaworld_dataset, delta_timestamps=stock_deltas)
    for i in (0, 9):
        a, b = ours[i], stock[i]
        for key in SCENE_FLOW_KEYS:
            assert torch.equal(a[key], b[key][-1]), key
        assert torch.equal(a[OBS_POINT_CLOUD], b[OBS_POINT_CLOUD])


DDP_TEARDOWN = """
import os, sys, torch, torch.distributed as dist
import lerobot_flowpolicies  # installs the patches
from lerobot_flowpolicies.integration import lerobot_patches as patches
dist.init_process_group("gloo", init_method="tcp://127.0.0.1:" + sys.argv[1], rank=0, world_size=1)
model = torch.nn.parallel.DistributedDataParallel(torch.nn.Linear(4, 2))
model(torch.ones(3, 4)).sum().backward()  # one all-reduce through the Reducer
group = dist.group.WORLD
dist.destroy_process_group()  # what accelerate's end_training calls
assert not dist.is_initialized()
assert len(patches._KEPT_PROCESS_GROUPS) == 1 and patches._KEPT_PROCESS_GROUPS[0] is group
del model, group  # the Reducer goes first; the group lives on in the kept list until exit
print("ok", flush=True)
"""


def test_a_destroyed_default_group_outlives_the_ddp_reducer_until_exit():
    """The gloo teardown fix (lerobot_patches): destroying the default group keeps it until the exit
    handlers, so freeing a DDP model never runs the group's destructor under the GIL; the process exits."""
    import subprocess
    import sys

    from tests.conftest import free_port

    proc = subprocess.run(
        [sys.executable, "-c", DDP_TEARDOWN, str(free_port())], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-4000:]
