"""The Arrow column format must hand back exactly what the formatter it stands in for returns."""

import pickle
import subprocess
import sys

import datasets
import numpy as np
import pyarrow as pa
import pytest
import torch

from lerobot_flowpolicies.integration.arrow_format import (
    FORMAT_TYPE,
    has_array_columns,
    plain_column_tensor,
    plain_shape,
    use_arrow_columns,
)


def _table_dataset(n: int = 5) -> datasets.Dataset:
    rng = np.random.default_rng(0)
    features = datasets.Features(
        {
            "cloud": datasets.Array2D(shape=(40, 3), dtype="float32"),
            "flow": datasets.Array3D(shape=(4, 20, 3), dtype="float32"),
            "state": datasets.List(datasets.Value("float32"), length=4),
            "wide": datasets.List(datasets.Value("float64"), length=70),
            "counts": datasets.List(datasets.Value("int32"), length=80),
            "flags": datasets.List(datasets.Value("bool"), length=64),
            "index": datasets.Value("int64"),
            "timestamp": datasets.Value("float32"),
            "name": datasets.Value("string"),
        }
    )
    data = {
        "cloud": rng.normal(size=(n, 40, 3)).astype(np.float32),
        "flow": rng.normal(size=(n, 4, 20, 3)).astype(np.float32),
        "state": rng.normal(size=(n, 4)).astype(np.float32),
        "wide": rng.normal(size=(n, 70)),
        "counts": rng.integers(-5, 5, size=(n, 80)).astype(np.int32),
        "flags": rng.random(size=(n, 64)) > 0.5,
        "index": np.arange(n),
        "timestamp": np.arange(n, dtype=np.float32) / 10,
        "name": [f"row{i}" for i in range(n)],
    }
    return datasets.Dataset.from_dict(data, features=features)


def _assert_same(a, b):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape
        assert torch.equal(a, b)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    else:
        assert a == b


def _lerobot_transform():
    from lerobot.datasets.io_utils import hf_transform_to_torch

    return hf_transform_to_torch


@pytest.mark.parametrize("rest", ["torch", "lerobot"])
def test_rows_batches_and_columns_match_the_formatter_they_replace(rest):
    reference = _table_dataset()
    if rest == "torch":
        reference.set_format("torch")
    else:
        reference.set_transform(_lerobot_transform())
    fast = _table_dataset()
    use_arrow_columns(fast, transform=None if rest == "torch" else _lerobot_transform())
    assert fast.format["type"] == FORMAT_TYPE
    for key in (0, 3, -1, slice(1, 4), [4, 0, 2]):
        _assert_same(fast[key], reference[key])
    for column in ("cloud", "wide", "counts", "flags", "index", "name"):  # `datasets`' lazy columns
        for rows in (slice(None), [3, 1], 2):
            _assert_same(fast[column][rows], reference[column][rows])
    single = fast.select_columns(["flow"])
    _assert_same(single[[1, 2]]["flow"], reference.select_columns(["flow"])[[1, 2]]["flow"])


def test_plain_column_tensor_by_hand():
    two_rows = pa.array([[1.0, 2.0], [3.0, 4.0]], pa.list_(pa.float64(), 2))
    out = plain_column_tensor(two_rows, torch.float32)
    assert out.dtype == torch.float32 and out.tolist() == [[1.0, 2.0], [3.0, 4.0]]
    ints = pa.chunked_array([pa.array([7], pa.int16()), pa.array([-2, 5], pa.int16())])
    assert plain_column_tensor(ints, torch.float32).tolist() == [7, -2, 5]
    assert plain_column_tensor(ints, torch.float32).dtype == torch.int64
    # nulls, ragged rows, strings and uint64 are left to the other formatter
    assert plain_column_tensor(pa.array([[1.0, None]], pa.list_(pa.float32(), 2)), torch.float32) is None
    assert plain_column_tensor(pa.array([1.0, None], pa.float32()), torch.float32) is None
    assert plain_shape(pa.string()) is None and plain_shape(pa.uint64()) is None
    assert plain_shape(pa.list_(pa.float32())) is None  # a variable-length list has no fixed shape
    assert plain_shape(datasets.features.features.Array2DExtensionType((5, 3), "float32")) == (5, 3)
    assert not has_array_columns(pa.schema([("state", pa.list_(pa.float32(), 4)), ("i", pa.int64())]))
    assert has_array_columns(
        pa.schema([("cloud", datasets.features.features.Array2DExtensionType((64, 3), "float32"))])
    )


def test_a_spawned_process_can_read_a_pickled_dataset(tmp_path):
    """DataLoader workers started with `spawn` unpickle the dataset before any plugin import."""
    fast = _table_dataset()
    use_arrow_columns(fast, transform=_lerobot_transform())
    path = tmp_path / "ds.pkl"
    path.write_bytes(pickle.dumps(fast))
    expected = fast[2]["cloud"]
    code = (
        "import pickle, sys, torch; ds = pickle.load(open(sys.argv[1], 'rb')); "
        "assert 'lerobot_flowpolicies.integration.arrow_format' in sys.modules; "
        "torch.save(ds[2]['cloud'], sys.argv[2])"
    )
    out = tmp_path / "row.pt"
    subprocess.run([sys.executable, "-c", code, str(path), str(out)], check=True, timeout=300)
    assert torch.equal(torch.load(out), expected)
