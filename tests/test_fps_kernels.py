"""Farthest point sampling: the compiled CPU loop selects exactly what the numpy reference and the torch
(GPU) path select, on fixed inputs, including ties, invalid points, padding and non-finite coordinates."""

import numpy as np
import pytest
import torch

from lerobot_flowpolicies.spatial import geometry as g


def _kernel():
    kernel = g._fps_kernel()
    if kernel is None:
        pytest.fail("numba is a dependency of this package: the compiled FPS kernel must be available")
    return kernel


@pytest.mark.parametrize("seed", range(6))
def test_compiled_loop_matches_numpy_reference_on_random_clouds(seed):
    rng = np.random.default_rng(seed)
    batch, points = int(rng.integers(1, 4)), int(rng.integers(2, 2500))
    coords = (rng.normal(size=(batch, 3, points)) * rng.uniform(0.01, 3.0)).astype(np.float32)
    valid = rng.random((batch, points)) > rng.uniform(0.0, 0.6)
    valid[:, 0] = True
    samples = int(rng.integers(1, points + 50))  # sometimes more samples than points
    reference = g._fps_loop_numpy(coords, valid, samples)
    np.testing.assert_array_equal(_kernel()(coords, valid, samples), reference)
    if points * samples < 50_000:  # the uncompiled Python source of the kernel, the same algorithm
        np.testing.assert_array_equal(g._fps_loop_fused(coords, valid, samples), reference)


def test_ties_pick_the_first_index_in_every_path():
    # a grid of quarter-metre steps: every squared distance is exact in float32 (FMA or not), and
    # many points share the same distance, so the first-index rule decides most picks
    rng = np.random.default_rng(0)
    coords = (rng.integers(-4, 5, size=(2, 3, 300)) / 4).astype(np.float32)
    coords[:, :, 150:] = coords[:, :, :150]  # exact duplicates too
    valid = np.ones((2, 300), dtype=bool)
    valid[1, ::3] = False
    samples = 200
    reference = g._fps_loop_numpy(coords, valid, samples)
    np.testing.assert_array_equal(_kernel()(coords, valid, samples), reference)
    torch_path = g._fps_loop_torch(torch.from_numpy(coords), torch.from_numpy(valid), samples)
    np.testing.assert_array_equal(torch_path.numpy(), reference)
    # hand example: from (0,0,0) the farthest of x in {1, 1, 2, 2} is the first 2 (index 3), then the first 1
    hand = np.array([[[0, 1, 1, 2, 2], [0] * 5, [0] * 5]], dtype=np.float32)
    assert _kernel()(hand, np.ones((1, 5), bool), 3).tolist() == [[0, 3, 1]]
    assert g._fps_loop_numpy(hand, np.ones((1, 5), bool), 3).tolist() == [[0, 3, 1]]


def test_public_fps_is_unchanged_against_the_reference_loop():
    rng = np.random.default_rng(1)
    pts = torch.from_numpy(rng.normal(size=(3, 700, 6)).astype(np.float32))
    valid = torch.from_numpy(rng.random((3, 700)) > 0.3)
    valid[2] = False
    valid[2, :5] = True  # fewer valid points than samples: padding rule
    new_idx, new_mask = g.farthest_point_sampling(pts, 64, valid)
    with g.numpy_fps_loop():  # as before the compiled kernel
        old_idx, old_mask = g.farthest_point_sampling(pts, 64, valid)
    assert g._fps_kernel() is not None  # restored after the block
    assert torch.equal(new_idx, old_idx) and torch.equal(new_mask, old_mask)
    assert new_mask[2].sum() == 5 and set(new_idx[2, :5].tolist()) == set(range(5))


def test_non_finite_coordinates_keep_numpy_semantics():
    pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [float("nan"), 0, 0], [3, 0, 0], [float("inf"), 0, 0]]])
    coords = pts.transpose(1, 2).contiguous().numpy()
    valid = np.ones((1, 5), dtype=bool)
    idx, _ = g.farthest_point_sampling(pts, 4)
    assert idx.tolist() == g._fps_loop_numpy(coords, valid, 4).tolist()
    assert idx[0, 1].item() == 2  # numpy's argmax takes the NaN distance as the maximum
