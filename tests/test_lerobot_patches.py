"""The dataset-reader speed patch must return exactly what LeRobot's own reader returns."""

import pytest
import torch


@pytest.mark.slow
def test_patched_reader_returns_identical_samples(metaworld_dataset):
    from lerobot.datasets import dataset_reader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.common import lerobot_patches

    assert lerobot_patches.install_dataset_query_patch()
    meta = LeRobotDataset("local/mw_test", root=metaworld_dataset).meta
    deltas = {k: [-1 / meta.fps, 0.0] for k in meta.features if k.startswith("observation.")}
    deltas["action"] = [i / meta.fps for i in range(-1, 15)]
    ds = LeRobotDataset("local/mw_test", root=metaworld_dataset, delta_timestamps=deltas)
    indices = [0, 17, len(ds) - 1]
    patched = [ds[i] for i in indices]
    original = lerobot_patches._ORIGINAL
    reader = dataset_reader.DatasetReader
    current = reader._query_hf_dataset
    reader._query_hf_dataset = original
    try:
        fresh = LeRobotDataset("local/mw_test", root=metaworld_dataset, delta_timestamps=deltas)
        stock = [fresh[i] for i in indices]
    finally:
        reader._query_hf_dataset = current
    for a, b in zip(patched, stock, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], torch.Tensor):
                assert torch.equal(a[key], b[key]), key
