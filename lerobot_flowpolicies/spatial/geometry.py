"""Shared 3D geometry: depth -> world points, fusion, cropping and point sampling.

One implementation serves the envs, the recorder and the policies' processors, so a point cloud
built while recording is bit-for-bit the one a processor step would build from the same depth.

Conventions (OpenCV): camera x right, y down, z forward; intrinsics K (3x3); extrinsics are
world-from-camera 4x4 matrices; depth is metric (metres) along the camera z axis.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence

import numpy as np
import torch

Tensor = torch.Tensor

# A depth is "background" when it reaches this fraction of the far plane (MuJoCo writes zfar there).
BACKGROUND_FRACTION = 0.99


def _as_tensor(x, dtype=torch.float32, device=None) -> Tensor:
    if isinstance(x, Tensor):
        return x.to(dtype=dtype, device=device) if device is not None else x.to(dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> tuple[Tensor, Tensor]:
    """Pixel-centre coordinates (u along width, v along height), each (H, W)."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return u, v


def depth_to_camera_points(depth: Tensor, intrinsics: Tensor) -> Tensor:
    """Unproject metric depth (..., H, W) with K (..., 3, 3) to camera-frame points (..., H, W, 3)."""
    height, width = depth.shape[-2:]
    u, v = pixel_grid(height, width, device=depth.device, dtype=depth.dtype)
    fx = intrinsics[..., 0, 0, None, None]
    fy = intrinsics[..., 1, 1, None, None]
    cx = intrinsics[..., 0, 2, None, None]
    cy = intrinsics[..., 1, 2, None, None]
    x = (u - cx) / fx * depth
    y = (v - cy) / fy * depth
    return torch.stack([x, y, depth], dim=-1)


def transform_points(points: Tensor, transform: Tensor) -> Tensor:
    """Apply 4x4 transforms (..., 4, 4) to points (..., P, 3) (any middle dims flattened by caller)."""
    rotation = transform[..., :3, :3]
    translation = transform[..., :3, 3]
    return torch.einsum("...ij,...pj->...pi", rotation, points) + translation[..., None, :]


def depth_to_world_points(
    depth: Tensor,
    intrinsics: Tensor,
    extrinsics: Tensor,
    zfar: float | Tensor | None = None,
    min_depth: float = 1e-6,
) -> tuple[Tensor, Tensor]:
    """World-frame points (..., H*W, 3) and a validity mask (..., H*W) for a batch of depth images.

    Invalid = non-finite, below ``min_depth`` or background (>= 0.99 * zfar when zfar is given).
    """
    depth = _as_tensor(depth, device=None)
    intrinsics = _as_tensor(intrinsics, device=depth.device)
    extrinsics = _as_tensor(extrinsics, device=depth.device)
    if depth.shape[-1] == 1 and depth.dim() >= 3 and depth.shape[-2] != 1:
        depth = depth[..., 0]  # (..., H, W, 1) -> (..., H, W)
    cam = depth_to_camera_points(torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0), intrinsics)
    flat = cam.flatten(-3, -2)
    world = transform_points(flat, extrinsics)
    d = depth.flatten(-2)
    valid = torch.isfinite(d) & (d > min_depth)
    if zfar is not None:
        zfar_t = _as_tensor(zfar, device=depth.device)
        valid &= d < BACKGROUND_FRACTION * zfar_t.reshape(zfar_t.shape + (1,) * (d.dim() - zfar_t.dim()))
    return world, valid


def zoom_rgbd(rgb: Tensor, depth: Tensor, intrinsics: Tensor, scale: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Zoom RGB (B, C, H, W) and depth (B, 1, h, w) about the image centre by ``scale`` (B,) (> 1 magnifies).

    The result is what a camera with s times the focal length would see, so the intrinsics change
    with it: fx' = s fx, cx' = s (cx - c) + c with c = (w - 1) / 2 (the same for y), and the
    zoomed depth still unprojects to the world points it came from. Depth is resampled
    nearest, so no point is invented between two surfaces; where a zoomed-out view reaches past
    the original image its depth is 0 (invalid) and its RGB is the reflection (as kornia's).
    """
    inv = 1.0 / scale.to(rgb.dtype)
    theta = torch.zeros(scale.shape[0], 2, 3, dtype=rgb.dtype, device=rgb.device)
    theta[:, 0, 0] = inv
    theta[:, 1, 1] = inv

    def warp(x: Tensor, mode: str, padding: str) -> Tensor:
        grid = torch.nn.functional.affine_grid(theta.to(x.dtype), list(x.shape), align_corners=False)
        return torch.nn.functional.grid_sample(x, grid, mode=mode, padding_mode=padding, align_corners=False)

    zoomed_rgb = warp(rgb, "bilinear", "reflection")
    zoomed_depth = warp(depth, "nearest", "zeros")
    height, width = depth.shape[-2:]
    # K' = Z K: scale about the pixel centre c, Z = [[s, 0, (1 - s) cx_c], [0, s, (1 - s) cy_c], [0, 0, 1]].
    s = scale.to(intrinsics.dtype)
    zoom = torch.zeros(*s.shape, 3, 3, dtype=intrinsics.dtype, device=intrinsics.device)
    zoom[:, 0, 0] = zoom[:, 1, 1] = s
    zoom[:, 0, 2] = (1 - s) * (width - 1) / 2
    zoom[:, 1, 2] = (1 - s) * (height - 1) / 2
    zoom[:, 2, 2] = 1
    zoom = zoom.view(s.shape[0], *([1] * (intrinsics.dim() - 3)), 3, 3)
    return zoomed_rgb, zoomed_depth, zoom @ intrinsics


def project_points(points: Tensor, intrinsics: Tensor, extrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """Project world points (..., P, 3) to pixels (..., P, 2) (u, v) and camera depth (..., P)."""
    camera_from_world = torch.linalg.inv(extrinsics)
    cam = transform_points(points, camera_from_world)
    z = cam[..., 2]
    safe_z = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
    uv_h = torch.einsum("...ij,...pj->...pi", intrinsics, cam / safe_z[..., None])
    return uv_h[..., :2], z


def crop_mask(
    points: Tensor, bounds_min: Sequence[float] | Tensor, bounds_max: Sequence[float] | Tensor
) -> Tensor:
    """True where a point lies inside the axis-aligned workspace box (inclusive)."""
    lo = _as_tensor(bounds_min, dtype=points.dtype, device=points.device)
    hi = _as_tensor(bounds_max, dtype=points.dtype, device=points.device)
    return ((points >= lo) & (points <= hi)).all(dim=-1)


def farthest_point_sampling(
    points: Tensor, num_samples: int, valid: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Deterministic batched FPS over (B, P, D) points (distance on the first 3 dims).

    Starts from the first valid point, so the same input always gives the same output.
    Returns indices (B, num_samples) into ``points`` and a mask (B, num_samples) of real samples.
    Padding rule: when a cloud has fewer than ``num_samples`` valid points, every valid point is
    taken once and the remaining slots repeat the first selected point with mask False; a cloud with
    no valid point yields index 0 everywhere and an all-False mask.
    """
    if points.dim() != 3:
        raise ValueError(f"farthest_point_sampling expects (B, P, D) points, got shape {tuple(points.shape)}")
    batch, num_points, _ = points.shape
    device = points.device
    if valid is None:
        valid = torch.ones(batch, num_points, dtype=torch.bool, device=device)
    n_valid = valid.sum(dim=1)
    sample_mask = torch.arange(num_samples, device=device)[None, :] < n_valid[:, None]
    if num_points == 0 or int(n_valid.max()) == 0:
        return torch.zeros(batch, num_samples, dtype=torch.long, device=device), sample_mask
    # Compact valid points to the front (stable order) so the loop only touches real points.
    order = torch.sort((~valid).to(torch.int8), dim=1, stable=True).indices[:, : int(n_valid.max())]
    compact_valid = torch.gather(valid, 1, order)
    coords = (
        torch.gather(points[..., :3].float(), 1, order[..., None].expand(-1, -1, 3))
        .transpose(1, 2)
        .contiguous()
    )
    local = _fps_loop(coords, compact_valid, num_samples)
    indices = torch.gather(order, 1, local)
    indices = torch.where(sample_mask, indices, indices[:, :1].expand_as(indices))
    return indices, sample_mask


def _fps_loop(coords: Tensor, valid: Tensor, num_samples: int) -> Tensor:
    """FPS on (B, 3, P) coordinates: a compiled loop on CPU, per-axis in-place torch ops elsewhere.

    The CPU loops compute the same float32 distances, ((dx^2 + dy^2) + dz^2) rounded after each
    operation, keep the running minimum and take the first index of its maximum, so they select the
    same indices (the torch path too wherever its FMA rounds the same, e.g. on exactly representable
    inputs). Invalid points start at distance -1 and stay there (distances are >= 0), so they are
    never chosen while a valid one remains.
    """
    if coords.device.type == "cpu":
        coords_np = np.ascontiguousarray(coords.detach().numpy(), dtype=np.float32)
        kernel = _fps_kernel()
        # non-finite coordinates follow numpy's NaN rules, which only the numpy loop spells out
        loop = _fps_loop_numpy if kernel is None or not np.isfinite(coords_np).all() else kernel
        return torch.from_numpy(loop(coords_np, np.ascontiguousarray(valid.numpy()), num_samples))
    return _fps_loop_torch(coords, valid, num_samples)


def _fps_loop_torch(coords: Tensor, valid: Tensor, num_samples: int) -> Tensor:
    """The GPU path (runs on any device): one batched step per sample, 9 kernels each.

    ``addcmul_`` may fuse into an FMA, so on inputs whose squares round this path can differ from the
    CPU loops in the last bit of a distance, and so pick another point of a near-tie.
    """
    batch, _, num_points = coords.shape
    device = coords.device
    batch_idx = torch.arange(batch, device=device)
    indices = torch.zeros(batch, num_samples, dtype=torch.long, device=device)
    min_dist = torch.where(
        valid, torch.tensor(float("inf"), device=device), torch.tensor(-1.0, device=device)
    )
    diff = torch.empty(batch, num_points, device=device)
    dist = torch.empty(batch, num_points, device=device)
    current = torch.zeros(batch, dtype=torch.long, device=device)
    for i in range(num_samples):
        indices[:, i] = current
        chosen = coords[batch_idx, :, current]  # (B, 3)
        torch.sub(coords[:, 0], chosen[:, 0:1], out=diff)
        torch.mul(diff, diff, out=dist)
        torch.sub(coords[:, 1], chosen[:, 1:2], out=diff)
        dist.addcmul_(diff, diff)
        torch.sub(coords[:, 2], chosen[:, 2:3], out=diff)
        dist.addcmul_(diff, diff)
        torch.minimum(min_dist, dist, out=min_dist)
        current = min_dist.argmax(dim=1)
    return indices


def _fps_loop_numpy(coords: np.ndarray, valid: np.ndarray, num_samples: int) -> np.ndarray:
    """Reference loop (and the fallback without numba): ~11 numpy calls per sample, so per-call
    overhead, not arithmetic, sets its cost (docs/speed.md)."""
    batch, _, num_points = coords.shape
    indices = np.zeros((batch, num_samples), dtype=np.int64)
    diff = np.empty(num_points, dtype=np.float32)
    dist = np.empty(num_points, dtype=np.float32)
    for b in range(batch):
        x, y, z = coords[b]
        min_dist = np.where(valid[b], np.float32(np.inf), np.float32(-1.0)).astype(np.float32)
        current = 0
        for i in range(num_samples):
            indices[b, i] = current
            np.subtract(x, x[current], out=diff)
            np.multiply(diff, diff, out=dist)
            np.subtract(y, y[current], out=diff)
            diff *= diff
            dist += diff
            np.subtract(z, z[current], out=diff)
            diff *= diff
            dist += diff
            np.minimum(min_dist, dist, out=min_dist)
            current = int(min_dist.argmax())
    return indices


def _fps_loop_fused(coords: np.ndarray, valid: np.ndarray, num_samples: int) -> np.ndarray:
    """The numpy loop as two plain loops per sample (distance + running minimum, then argmax), written
    for numba: the same float32 operations in the same order (no fastmath, so no FMA contraction) and
    numpy's tie rule (first index of the maximum). Finite coordinates only (no NaN rules here)."""
    batch, _, num_points = coords.shape
    indices = np.zeros((batch, num_samples), dtype=np.int64)
    min_dist = np.empty(num_points, dtype=np.float32)
    for b in range(batch):
        x, y, z = coords[b, 0], coords[b, 1], coords[b, 2]
        for j in range(num_points):
            min_dist[j] = np.float32(np.inf) if valid[b, j] else np.float32(-1.0)
        current = 0
        for i in range(num_samples):
            indices[b, i] = current
            cx, cy, cz = x[current], y[current], z[current]
            for j in range(num_points):
                dx = x[j] - cx
                dy = y[j] - cy
                dz = z[j] - cz
                d = dx * dx + dy * dy
                d = d + dz * dz
                m = min_dist[j]
                min_dist[j] = d if d < m else m
            best = min_dist[0]
            current = 0
            for j in range(1, num_points):
                if min_dist[j] > best:
                    best = min_dist[j]
                    current = j
    return indices


_FPS_KERNEL: list = []  # [compiled _fps_loop_fused, or None without numba], filled on first use


def _fps_kernel():
    """numba-compiled :func:`_fps_loop_fused`, or None where numba is missing (the numpy loop runs).

    Compiled on first use (a one-off cost: importing numba, compiling) and cached on disk, so later
    processes only load it; much faster than the numpy loop on the envs' clouds (docs/speed.md).
    """
    if not _FPS_KERNEL:
        try:
            import numba
        except ImportError:
            _FPS_KERNEL.append(None)
        else:
            _FPS_KERNEL.append(numba.njit(cache=True, nogil=True)(_fps_loop_fused))
    return _FPS_KERNEL[0]


@contextlib.contextmanager
def numpy_fps_loop():
    """FPS through the numpy reference loop inside the block (before/after benchmarks, equivalence tests)."""
    saved = _FPS_KERNEL[:]
    _FPS_KERNEL[:] = [None]
    try:
        yield
    finally:
        _FPS_KERNEL[:] = saved


def random_sampling(
    points: Tensor, num_samples: int, valid: Tensor | None = None, generator: torch.Generator | None = None
) -> tuple[Tensor, Tensor]:
    """Uniform random subset of valid points, same padding rule as :func:`farthest_point_sampling`."""
    batch, num_points, _ = points.shape
    if valid is None:
        valid = torch.ones(batch, num_points, dtype=torch.bool, device=points.device)
    scores = torch.rand(
        batch,
        num_points,
        generator=generator,
        device=points.device if generator is None else generator.device,
    )
    scores = torch.where(valid, scores.to(points.device), torch.full_like(scores.to(points.device), -1.0))
    order = torch.argsort(scores, dim=1, descending=True)
    if num_points < num_samples:
        order = torch.cat([order, order[:, :1].expand(batch, num_samples - num_points)], dim=1)
    indices = order[:, :num_samples]
    n_valid = valid.sum(dim=1)
    sample_mask = torch.arange(num_samples, device=points.device)[None, :] < n_valid[:, None]
    indices = torch.where(sample_mask, indices, indices[:, :1].expand_as(indices))
    return indices, sample_mask


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Keep one point (the first seen) per occupied voxel of an (P, D) array; order preserved."""
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    if len(points) == 0:
        return points
    keys = np.floor(points[:, :3] / voxel_size).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def gather_points(points: Tensor, indices: Tensor) -> Tensor:
    """points (B, P, D), indices (B, S) -> (B, S, D)."""
    return torch.gather(points, 1, indices[..., None].expand(-1, -1, points.shape[-1]))


def build_point_cloud(
    depths: Sequence[Tensor] | Tensor,
    intrinsics: Sequence[Tensor] | Tensor,
    extrinsics: Sequence[Tensor] | Tensor,
    num_points: int,
    colors: Sequence[Tensor] | Tensor | None = None,
    bounds_min: Sequence[float] | None = None,
    bounds_max: Sequence[float] | None = None,
    zfar: float | None = None,
    sampling: str = "fps",
    voxel_size: float | None = None,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Fuse cameras into one cropped, sampled world point cloud.

    Each camera c gives depth (B, H, W), K (B, 3, 3), world-from-camera (B, 4, 4) and optionally
    RGB (B, H, W, 3) in [0, 1]. Returns (B, num_points, 3 or 6) and a (B, num_points) mask of real
    points (padding rule of :func:`farthest_point_sampling`).
    """
    if isinstance(depths, (Tensor, np.ndarray)):
        depths, intrinsics, extrinsics = [depths], [intrinsics], [extrinsics]
        colors = None if colors is None else [colors]
    all_pts, all_valid = [], []
    for cam_index, (depth, k, ext) in enumerate(zip(depths, intrinsics, extrinsics, strict=True)):
        pts, valid = depth_to_world_points(depth, k, ext, zfar=zfar)
        if colors is not None:
            rgb = _as_tensor(colors[cam_index], device=pts.device)
            if rgb.shape[-1] != 3 and rgb.shape[-3] == 3:  # CHW -> HWC
                rgb = rgb.movedim(-3, -1)
            pts = torch.cat([pts, rgb.flatten(-3, -2)], dim=-1)
        all_pts.append(pts)
        all_valid.append(valid)
    pts = torch.cat(all_pts, dim=-2)
    valid = torch.cat(all_valid, dim=-1)
    if bounds_min is not None and bounds_max is not None:
        valid &= crop_mask(pts[..., :3], bounds_min, bounds_max)
    if voxel_size:
        pts, valid = _voxel_select(pts, valid, voxel_size)
    if sampling == "fps":
        idx, mask = farthest_point_sampling(pts, num_points, valid)
    elif sampling == "random":
        idx, mask = random_sampling(pts, num_points, valid, generator=generator)
    else:
        raise ValueError(f"sampling must be 'fps' or 'random', got {sampling!r}")
    return gather_points(pts, idx), mask


def _voxel_select(points: Tensor, valid: Tensor, voxel_size: float) -> tuple[Tensor, Tensor]:
    """Mark all but one valid point per voxel invalid (keeps shapes static for batching)."""
    keep = torch.zeros_like(valid)
    for b in range(points.shape[0]):
        vb = valid[b].nonzero(as_tuple=True)[0]
        if len(vb) == 0:
            continue
        keys = torch.floor(points[b, vb, :3] / voxel_size).long()
        _, inverse = torch.unique(keys, dim=0, return_inverse=True)
        first = torch.full((int(inverse.max()) + 1,), len(vb), dtype=torch.long, device=points.device)
        first.scatter_reduce_(0, inverse, torch.arange(len(vb), device=points.device), reduce="amin")
        keep[b, vb[first]] = True
    return points, keep


def point_cloud_numpy(
    depths: Sequence[np.ndarray],
    intrinsics: Sequence[np.ndarray],
    extrinsics: Sequence[np.ndarray],
    num_points: int,
    colors: Sequence[np.ndarray] | None = None,
    bounds_min: Sequence[float] | None = None,
    bounds_max: Sequence[float] | None = None,
    zfar: float | None = None,
    sampling: str = "fps",
) -> tuple[np.ndarray, np.ndarray]:
    """Numpy entry point for envs: unbatched cameras in, (num_points, 3|6) float32 + mask out."""

    def to_b(arrs):
        if arrs is None:
            return None
        return [torch.as_tensor(np.asarray(a, dtype=np.float32))[None] for a in arrs]

    pts, mask = build_point_cloud(
        to_b(depths),
        to_b(intrinsics),
        to_b(extrinsics),
        num_points,
        colors=to_b(colors),
        bounds_min=bounds_min,
        bounds_max=bounds_max,
        zfar=zfar,
        sampling=sampling,
    )
    return pts[0].numpy().astype(np.float32), mask[0].numpy()
