"""Geometry against hand-computed values."""

import numpy as np
import pytest
import torch

from lerobot_flowpolicies.spatial import geometry as g

K = torch.tensor([[100.0, 0.0, 49.5], [0.0, 100.0, 39.5], [0.0, 0.0, 1.0]])


def test_unproject_centre_pixel_known_pose():
    # Camera at (1, 2, 3) looking down the world -z axis: OpenCV z = world -z, x = world x, y = world -y.
    ext = torch.eye(4)
    ext[:3, :3] = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    ext[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    depth = torch.full((80, 100), 2.0)
    pts, valid = g.depth_to_world_points(depth, K, ext)
    assert valid.all()
    pts = pts.reshape(80, 100, 3)
    # pixel (u, v) = (49.5, 39.5) is the optical axis; (59, 39) and (60, 40) bracket it
    # hand computed: pixel u=69, v=39 -> x_c = (69-49.5)/100*2 = 0.39, y_c = (39-39.5)/100*2 = -0.01
    np.testing.assert_allclose(pts[39, 69].numpy(), [1.39, 2.01, 1.0], atol=1e-6)
    np.testing.assert_allclose(pts[0, 0].numpy(), [1 - 0.99, 2 + 0.79, 1.0], atol=1e-6)


def test_project_then_unproject_round_trip():
    torch.manual_seed(0)
    angle = 0.3
    ext = torch.eye(4)
    ext[:3, :3] = torch.tensor(
        [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]],
        dtype=torch.float32,
    )
    ext[:3, 3] = torch.tensor([0.2, -0.1, 0.5])
    cam_pts = torch.rand(50, 3) * torch.tensor([0.4, 0.4, 1.0]) + torch.tensor([-0.2, -0.2, 0.5])
    world = g.transform_points(cam_pts, ext)
    uv, z = g.project_points(world, K, ext)
    np.testing.assert_allclose(z.numpy(), cam_pts[:, 2].numpy(), atol=1e-5)
    # unproject each point from its (fractional) pixel and depth
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    back = g.transform_points(torch.stack([x, y, z], -1), ext)
    np.testing.assert_allclose(back.numpy(), world.numpy(), atol=1e-5)


def test_background_and_bad_depth_masked():
    depth = torch.tensor([[1.0, 82.9], [float("nan"), 0.0]])
    k = torch.tensor([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])
    _, valid = g.depth_to_world_points(depth, k, torch.eye(4), zfar=83.0)
    assert valid.tolist() == [True, False, False, False]


def test_batched_matches_unbatched_and_channel_dim():
    depth = torch.rand(3, 8, 10) + 0.5
    ks = K[None].repeat(3, 1, 1)
    exts = torch.eye(4)[None].repeat(3, 1, 1)
    exts[1, :3, 3] = torch.tensor([1.0, 0, 0])
    pts, _ = g.depth_to_world_points(depth[..., None], ks, exts)
    for b in range(3):
        single, _ = g.depth_to_world_points(depth[b], ks[b], exts[b])
        torch.testing.assert_close(pts[b], single)


def test_fps_hand_example_and_determinism():
    pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0.1, 0, 0], [10, 0, 0], [5, 0, 0]]])
    idx, mask = g.farthest_point_sampling(pts, 3)
    # start at 0, farthest is 10 (idx 3), then the point maximising min distance is 5 (idx 4)
    assert idx.tolist() == [[0, 3, 4]]
    assert mask.all()
    idx2, _ = g.farthest_point_sampling(pts, 3)
    assert torch.equal(idx, idx2)


def test_fps_padding_rule_and_invalid_points_skipped():
    pts = torch.tensor([[[0.0, 0, 0], [100, 0, 0], [1, 0, 0], [2, 0, 0]]])
    valid = torch.tensor([[True, False, True, True]])
    idx, mask = g.farthest_point_sampling(pts, 5, valid)
    assert set(idx[0, :3].tolist()) == {0, 2, 3}
    assert idx[0, 3:].tolist() == [0, 0]  # padding repeats the first selected point
    assert mask.tolist() == [[True, True, True, False, False]]
    empty_idx, empty_mask = g.farthest_point_sampling(pts, 2, torch.zeros(1, 4, dtype=torch.bool))
    assert not empty_mask.any() and empty_idx.tolist() == [[0, 0]]


def test_crop_and_build_point_cloud_fusion():
    k = torch.tensor([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])
    depth = torch.ones(1, 2, 2)
    ext_a = torch.eye(4)[None]
    ext_b = torch.eye(4)[None].clone()
    ext_b[0, :3, 3] = torch.tensor([10.0, 0, 0])  # second camera shifted 10 m
    rgb = torch.full((1, 2, 2, 3), 0.5)
    pc, mask = g.build_point_cloud([depth, depth], [k[None], k[None]], [ext_a, ext_b], 8, colors=[rgb, rgb])
    assert pc.shape == (1, 8, 6) and mask.all()
    assert (pc[0, :, 0] > 5).sum() == 4  # four points from each camera
    pc, mask = g.build_point_cloud(
        [depth, depth], [k[None], k[None]], [ext_a, ext_b], 8, bounds_min=[-1, -1, -1], bounds_max=[1, 1, 2]
    )
    assert mask.sum() == 4 and (pc[0, mask[0], 0] < 5).all()


def test_voxel_downsample_one_point_per_voxel():
    pts = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.5, 0.5, 0.5]], dtype=np.float32)
    out = g.voxel_downsample(pts, 0.1)
    np.testing.assert_array_equal(out, pts[[0, 2]])
    with pytest.raises(ValueError, match="voxel_size"):
        g.voxel_downsample(pts, 0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    depth = torch.rand(2, 16, 16) + 0.5
    pts_cpu, _ = g.depth_to_world_points(depth, K, torch.eye(4))
    pts_gpu, _ = g.depth_to_world_points(depth.cuda(), K.cuda(), torch.eye(4).cuda())
    torch.testing.assert_close(pts_gpu.cpu(), pts_cpu)


def test_zoom_rgbd_intrinsics_hand_computed():
    # 6 x 8 image: centre c = ((8 - 1) / 2, (6 - 1) / 2) = (3.5, 2.5); zoom 2
    k = torch.tensor([[[100.0, 0.0, 4.0], [0.0, 90.0, 2.0], [0.0, 0.0, 1.0]]])
    _, _, k2 = g.zoom_rgbd(torch.rand(1, 3, 6, 8), torch.ones(1, 1, 6, 8), k, torch.tensor([2.0]))
    # fx' = 2 * 100, cx' = 2 * (4 - 3.5) + 3.5 = 4.5; fy' = 2 * 90, cy' = 2 * (2 - 2.5) + 2.5 = 1.5
    expected = torch.tensor([[[200.0, 0.0, 4.5], [0.0, 180.0, 1.5], [0.0, 0.0, 1.0]]])
    torch.testing.assert_close(k2, expected)


def test_zoomed_out_rgbd_keeps_each_pixels_world_point_and_has_no_depth_past_the_original_view():
    # 5 x 9 image, centre (4, 2); zoom 0.5: output pixel (v, u) reads input (2v - 2, 2u - 4), exactly on a pixel
    torch.manual_seed(0)
    depth = 1.0 + torch.rand(1, 1, 5, 9)
    rgb = torch.rand(1, 3, 5, 9)
    k = torch.tensor([[[7.0, 0.0, 4.3], [0.0, 6.0, 1.8], [0.0, 0.0, 1.0]]])
    rgb2, depth2, k2 = g.zoom_rgbd(rgb, depth, k, torch.tensor([0.5]))
    inside = torch.zeros(5, 9, dtype=torch.bool)
    inside[1:4, 2:7] = True  # 2v - 2 in [0, 4] and 2u - 4 in [0, 8]
    assert (depth2[0, 0] > 0).equal(inside)
    torch.testing.assert_close(depth2[0, 0, 1:4, 2:7], depth[0, 0, 0:5:2, 0:9:2])
    torch.testing.assert_close(rgb2[0, :, 1:4, 2:7], rgb[0, :, 0:5:2, 0:9:2])
    before = g.depth_to_camera_points(depth[:, 0], k)[0, 0:5:2, 0:9:2]
    after = g.depth_to_camera_points(depth2[:, 0], k2)[0, 1:4, 2:7]
    torch.testing.assert_close(after, before)


def test_zoom_by_one_changes_nothing():
    rgb, depth = torch.rand(2, 3, 6, 8), 1.0 + torch.rand(2, 1, 6, 8)
    k = K.expand(2, 3, 3)
    rgb2, depth2, k2 = g.zoom_rgbd(rgb, depth, k, torch.ones(2))
    torch.testing.assert_close((rgb2, depth2, k2), (rgb, depth, k))


# -- random and voxel sampling, the torch (GPU) FPS path through the public function ------------------
def test_random_sampling_takes_distinct_valid_points_and_pads_like_fps():
    pts = torch.arange(2 * 50 * 3, dtype=torch.float32).reshape(2, 50, 3)
    valid = torch.zeros(2, 50, dtype=torch.bool)
    valid[0, ::2] = True  # 25 valid
    valid[1, [3, 7, 11, 40, 41]] = True  # 5 valid, fewer than the 20 asked for
    idx, mask = g.random_sampling(pts, 20, valid, generator=torch.Generator().manual_seed(0))
    assert idx.shape == mask.shape == (2, 20)
    assert mask[0].all() and valid[0, idx[0]].all() and len(set(idx[0].tolist())) == 20
    assert mask[1].tolist() == [True] * 5 + [False] * 15
    assert sorted(idx[1, :5].tolist()) == [3, 7, 11, 40, 41]
    assert (idx[1, 5:] == idx[1, 0]).all()  # padding repeats the first selected point, as FPS does
    again, _ = g.random_sampling(pts, 20, valid, generator=torch.Generator().manual_seed(0))
    other, _ = g.random_sampling(pts, 20, valid, generator=torch.Generator().manual_seed(1))
    assert torch.equal(idx, again) and not torch.equal(idx[0], other[0])


def test_random_sampling_more_samples_than_points_and_no_valid_point():
    pts = torch.rand(1, 4, 3)
    idx, mask = g.random_sampling(pts, 6, generator=torch.Generator().manual_seed(0))
    assert sorted(idx[0, :4].tolist()) == [0, 1, 2, 3] and (idx[0, 4:] == idx[0, 0]).all()
    assert mask.tolist() == [[True] * 4 + [False] * 2]
    idx, mask = g.random_sampling(
        pts, 3, torch.zeros(1, 4, dtype=torch.bool), generator=torch.Generator().manual_seed(0)
    )
    assert not mask.any() and (idx == idx[0, 0]).all()


def test_random_sampling_is_uniform_over_the_valid_points():
    # 3 of 6 valid points per draw: each is taken with probability 1/2 (std 0.011 over 2000 draws)
    pts = torch.rand(1, 9, 3)
    valid = torch.tensor([[True, False, True, True, False, True, True, False, True]])
    gen = torch.Generator().manual_seed(0)
    counts = torch.zeros(9)
    for _ in range(2000):
        idx, mask = g.random_sampling(pts, 3, valid, generator=gen)
        assert mask.all()
        counts[idx[0]] += 1
    assert counts[~valid[0]].sum() == 0
    torch.testing.assert_close(counts[valid[0]] / 2000, torch.full((6,), 0.5), atol=0.05, rtol=0)


def test_voxel_select_keeps_the_first_valid_point_per_voxel():
    # voxel 0.1: A = [0, 0.1)^3, B = [0.5, 0.6)^3, C = [-0.1, 0)^3 (floor(-0.05 / 0.1) = -1)
    pts = torch.tensor(
        [
            [
                [0.01, 0.01, 0.01],  # A, invalid: does not claim the voxel
                [0.02, 0.02, 0.02],  # A, kept
                [0.03, 0.09, 0.05],  # A, dropped
                [0.55, 0.55, 0.55],  # B, kept
                [-0.05, 0.05, 0.05],  # C in x: its own voxel, kept
                [0.51, 0.59, 0.52],
            ]
        ]
    )  # B, dropped
    pts = torch.cat([pts, pts])
    valid = torch.tensor([[False, True, True, True, True, True], [False] * 6])
    out, keep = g._voxel_select(pts, valid, 0.1)
    assert out is pts  # static shapes: only the mask changes
    assert keep.tolist() == [[False, True, False, True, True, False], [False] * 6]
    # the same choice as the numpy downsampler on the valid points
    np.testing.assert_array_equal(pts[0, keep[0]].numpy(), g.voxel_downsample(pts[0, valid[0]].numpy(), 0.1))


def test_build_point_cloud_voxel_size_then_sampling():
    # a 2 x 2 depth image at 1 m: camera points x, y in {-0.5, 0.5}; the camera at (5, 5, 5) puts the four
    # world points in [4.5, 6]^3, inside the one 10 m voxel [0, 10)^3
    k = torch.tensor([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])
    ext = torch.eye(4)
    ext[:3, 3] = 5.0
    pc, mask = g.build_point_cloud(torch.ones(1, 2, 2), k[None], ext[None], 4, voxel_size=10.0)
    assert mask.tolist() == [[True, False, False, False]]
    torch.testing.assert_close(pc[0, 0], torch.tensor([4.5, 4.5, 6.0]))  # pixel (0, 0), the first one
    _, mask = g.build_point_cloud(torch.ones(1, 2, 2), k[None], ext[None], 4, voxel_size=0.5)
    assert mask.all()  # 0.5 m voxels: one point each
    pc, mask = g.build_point_cloud(
        torch.ones(1, 2, 2),
        k[None],
        torch.eye(4)[None],
        4,
        sampling="random",
        generator=torch.Generator().manual_seed(0),
    )
    assert mask.all() and sorted(pc[0, :, :2].tolist()) == [
        [-0.5, -0.5],
        [-0.5, 0.5],
        [0.5, -0.5],
        [0.5, 0.5],
    ]
    with pytest.raises(ValueError, match="sampling must be 'fps' or 'random', got 'grid'"):
        g.build_point_cloud(torch.ones(1, 2, 2), k[None], torch.eye(4)[None], 4, sampling="grid")


def _quarter_grid_cloud():
    """Exactly representable coordinates (every squared distance exact: no FMA difference between
    paths), duplicates, invalid points and one cloud with fewer valid points than samples."""
    rng = np.random.default_rng(3)
    pts = torch.from_numpy((rng.integers(-8, 9, size=(3, 400, 3)) / 4).astype(np.float32))
    pts[:, 200:] = pts[:, :200]
    valid = torch.from_numpy(rng.random((3, 400)) > 0.3)
    valid[2] = False
    valid[2, [5, 17, 300]] = True
    return pts, valid


def test_torch_fps_loop_through_the_public_function_matches_the_compiled_one(monkeypatch):
    """The device path (compaction, gather, padding around _fps_loop_torch) on CPU, against the CPU kernel."""
    pts, valid = _quarter_grid_cloud()
    cpu_idx, cpu_mask = g.farthest_point_sampling(pts, 64, valid)
    monkeypatch.setattr(g, "_fps_loop", g._fps_loop_torch)
    idx, mask = g.farthest_point_sampling(pts, 64, valid)
    assert torch.equal(idx, cpu_idx) and torch.equal(mask, cpu_mask)
    assert mask[2].sum() == 3 and set(idx[2, :3].tolist()) == {5, 17, 300} and (idx[2, 3:] == idx[2, 0]).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_fps_matches_cpu():
    pts, valid = _quarter_grid_cloud()
    cpu_idx, cpu_mask = g.farthest_point_sampling(pts, 64, valid)
    idx, mask = g.farthest_point_sampling(pts.cuda(), 64, valid.cuda())
    assert idx.device.type == "cuda"
    assert torch.equal(idx.cpu(), cpu_idx) and torch.equal(mask.cpu(), cpu_mask)
    pc, pc_mask = g.build_point_cloud(
        torch.rand(2, 16, 16).cuda() + 0.5, K.cuda().expand(2, 3, 3), torch.eye(4).cuda().expand(2, 4, 4), 32
    )
    assert pc.device.type == "cuda" and pc.shape == (2, 32, 3) and pc_mask.all()
