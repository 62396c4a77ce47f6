"""MuJoCo camera rig: RGB, metric depth, segmentation and OpenCV calibration for named cameras.

Renderers are created once and kept for the life of the rig (closing a ``mujoco.Renderer``
corrupts other EGL contexts in the process, see docs/design.md), and only the requested cameras are
rendered, at the requested size, with shadows and reflections off.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from lerobot_flowpolicies.spatial.geometry import BACKGROUND_FRACTION  # noqa: E402

# MuJoCo cameras look along -z with y up; OpenCV looks along +z with y down.
MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])

_LIVE_RENDERERS: list = []  # never garbage-collected: see module docstring


@dataclass
class CameraFrame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres; 0 where nothing was hit (background)
    intrinsics: np.ndarray  # (3, 3) float32
    extrinsics: np.ndarray  # (4, 4) float32 world-from-camera, OpenCV axes
    segmentation: np.ndarray | None = None  # (H, W) int32 geom id, -1 for background / non-geom


def camera_intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    f = (height / 2.0) / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array(
        [[f, 0.0, width / 2.0 - 0.5], [0.0, f, height / 2.0 - 0.5], [0.0, 0.0, 1.0]], dtype=np.float32
    )


def camera_extrinsics(data: mujoco.MjData, camera_id: int) -> np.ndarray:
    """World-from-camera (OpenCV axes) from the current ``data`` (call after mj_forward)."""
    ext = np.eye(4)
    ext[:3, :3] = data.cam_xmat[camera_id].reshape(3, 3) @ MUJOCO_TO_OPENCV
    ext[:3, 3] = data.cam_xpos[camera_id]
    return ext.astype(np.float32)


@dataclass
class CameraRig:
    model: mujoco.MjModel
    camera_names: list[str]
    height: int = 128
    width: int = 128
    flip_vertical: dict[str, bool] = field(default_factory=dict)  # kept for cameras mounted upside down
    # Depth and segmentation from a second context without multisampling: the same bytes as from the
    # multisampled RGB context (tests/envs/test_env_speed_equivalence.py) without clearing and resolving
    # its 4x buffer, which is part of each pass's cost (docs/speed.md). False: one context for all passes.
    plain_depth_context: bool = True
    _renderer: object | None = None

    def __post_init__(self):
        missing = [
            c for c in self.camera_names if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, c) < 0
        ]
        if missing:
            available = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise ValueError(f"cameras {missing} are not in this scene; available cameras: {available}")
        self.camera_ids = [
            mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in self.camera_names
        ]
        gl = self.model.vis.global_
        gl.offwidth = max(gl.offwidth, self.width)
        gl.offheight = max(gl.offheight, self.height)
        self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
        _LIVE_RENDERERS.append(self._renderer)
        self._depth_renderer = None  # made on the first depth or segmentation pass (RGB-only rigs need none)
        self._scene_option = mujoco.MjvOption()
        self.intrinsics = {
            name: camera_intrinsics(float(self.model.cam_fovy[cid]), self.height, self.width)
            for name, cid in zip(self.camera_names, self.camera_ids, strict=True)
        }

    @property
    def zfar(self) -> float:
        return float(self.model.vis.map.zfar * self.model.stat.extent)

    def _plain_renderer(self):
        """The renderer of the depth and segmentation passes (see ``plain_depth_context``)."""
        if self._depth_renderer is None:
            self._depth_renderer = self._renderer
            quality = self.model.vis.quality
            if self.plain_depth_context and quality.offsamples > 0:
                samples, quality.offsamples = quality.offsamples, 0  # read once, when a context is made
                try:
                    self._depth_renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
                finally:
                    quality.offsamples = samples
                _LIVE_RENDERERS.append(self._depth_renderer)
        return self._depth_renderer

    def _update(self, data, camera_id, renderer=None):
        r = self._renderer if renderer is None else renderer
        r.update_scene(data, camera=camera_id, scene_option=self._scene_option)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def render(
        self, data: mujoco.MjData, rgb: bool = True, depth: bool = True, segmentation: bool = False
    ) -> dict[str, CameraFrame]:
        frames = {}
        r = self._renderer
        rd = self._plain_renderer() if depth or segmentation else None
        for name, cid in zip(self.camera_names, self.camera_ids, strict=True):
            out_rgb = out_depth = out_seg = None
            if rgb:
                self._update(data, cid)
                out_rgb = r.render()  # a fresh array each call
            if depth:
                rd.enable_depth_rendering()
                self._update(data, cid, rd)
                out_depth = rd.render()  # float32, fresh
                # Background (far plane) becomes 0 = "no measurement", as real depth cameras report it.
                out_depth[out_depth >= BACKGROUND_FRACTION * self.zfar] = 0.0
                rd.disable_depth_rendering()
            if segmentation:
                rd.enable_segmentation_rendering()
                self._update(data, cid, rd)
                seg = rd.render()
                rd.disable_segmentation_rendering()
                out_seg = np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1).astype(np.int32)
            intr = self.intrinsics[name].copy()
            ext = camera_extrinsics(data, cid)
            if self.flip_vertical.get(name):
                # An image flipped upside down is the same camera rotated 180 deg about its z axis.
                out_rgb = None if out_rgb is None else out_rgb[::-1, ::-1].copy()
                out_depth = None if out_depth is None else out_depth[::-1, ::-1].copy()
                out_seg = None if out_seg is None else out_seg[::-1, ::-1].copy()
                ext = ext @ np.diag([-1.0, -1.0, 1.0, 1.0]).astype(np.float32)
            frames[name] = CameraFrame(
                rgb=out_rgb if out_rgb is not None else np.zeros((self.height, self.width, 3), np.uint8),
                depth=out_depth if out_depth is not None else np.zeros((self.height, self.width), np.float32),
                intrinsics=intr,
                extrinsics=ext,
                segmentation=out_seg,
            )
        return frames


def depth_preview(depth: np.ndarray) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 grey, near = bright, background (0) black: a video frame of what a
    policy observed when the env renders no RGB. Linear in inverse depth between the nearest and farthest
    hit of the frame (40..255, so the farthest surface still stands out from the background): the far floor
    of a scene takes little of the scale and the workspace keeps its contrast."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise ValueError(f"depth_preview: expected an (H, W) or (H, W, 1) depth map, got shape {depth.shape}")
    grey = np.zeros(depth.shape, np.uint8)
    hit = np.isfinite(depth) & (depth > 0)
    if hit.any():
        inverse = 1.0 / depth[hit].astype(np.float64)
        lo, hi = inverse.min(), inverse.max()
        closeness = (inverse - lo) / (hi - lo) if hi > lo else np.ones_like(inverse)
        grey[hit] = np.round(40.0 + 215.0 * closeness).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)
