"""The dataset-reader speed patch must return exactly what LeRobot's own reader returns."""

import json

import pytest
import torch


@pytest.mark.slow
def test_patched_reader_returns_identical_samples(metaworld_dataset, tmp_path):
    from lerobot.datasets import dataset_reader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.common import lerobot_patches
    from tests.conftest import run_cli

    assert lerobot_patches.install_dataset_query_patch()
    reader = dataset_reader.DatasetReader
    # The recorded dataset (depth + RGB videos, calibration, point clouds, flow labels) and the copy
    # without videos that the harness trains 3dfdp on.
    view = tmp_path / "view"
    drop = ["observation.images.corner2", "observation.images.corner2_depth", "observation.ee_pose"]
    run_cli(["lerobot-edit-dataset", "--repo_id=local/mw_test", f"--root={metaworld_dataset}",
             "--new_repo_id=local/mw_view", f"--new_root={view}", "--operation.type=remove_feature",
             f"--operation.feature_names={json.dumps(drop)}"])
    for root in (metaworld_dataset, view):
        meta = LeRobotDataset("local/mw_test", root=root).meta
        deltas = {k: [-1 / meta.fps, 0.0] for k in meta.features if k.startswith("observation.")}
        deltas["action"] = [i / meta.fps for i in range(-1, 15)]
        ds = LeRobotDataset("local/mw_test", root=root, delta_timestamps=deltas)
        indices = [0, 17, len(ds) - 1]
        patched = [ds[i] for i in indices]
        current = reader._query_hf_dataset, reader._load_hf_dataset
        reader._query_hf_dataset, reader._load_hf_dataset = lerobot_patches._ORIGINAL, lerobot_patches._ORIGINAL_LOAD_HF_DATASET
        try:
            fresh = LeRobotDataset("local/mw_test", root=root, delta_timestamps=deltas)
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
        # the torch formatter serves the view; the recording's video columns keep LeRobot's transform
        assert (ds.hf_dataset.format["type"] == "torch") == (root == view), root
