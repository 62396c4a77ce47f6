"""Registered processor steps shared by all three policies (saved by name into policy_preprocessor.json).

Every step checks its inputs and fails with a message that names the key, what was expected and
what was found, before anything reaches a model.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry

from lerobot_flowpolicies.integration.keys import (
    DEPTH_UNIT_SCALE,
    OBS_POINT_CLOUD,
    depth_key,
    extrinsics_key,
    intrinsics_key,
    rgb_key,
)
from lerobot_flowpolicies.spatial import geometry
from lerobot_flowpolicies.spatial.calibration import (
    CalibrationError,
    parse_calibration,
    resolve_fixed_calibration,
    validate_extrinsics,
    validate_intrinsics,
)

# No workspace of a table-top robot is farther than this from its camera.
MAX_PLAUSIBLE_DEPTH_M = 20.0
# Below this, a depth map "in millimetres" is really in metres (nothing sits within 2 cm of a camera).
MIN_PLAUSIBLE_MEDIAN_DEPTH_M = 0.02
# No depth camera measures closer than this (RealSense D4xx: ~0.1 m and more), so anything nearer is
# "no measurement": LeRobot's depth video decodes a missing pixel (0) as its quantizer's depth_min
# (0.01 m by default), which would otherwise become points 1 cm in front of the lens.
MIN_MEASURABLE_DEPTH_M = 0.02


class DepthInputError(ValueError):
    pass


def _leading_flatten(x: torch.Tensor, trailing: int) -> tuple[torch.Tensor, tuple[int, ...]]:
    lead = tuple(x.shape[: x.dim() - trailing])
    return x.reshape((-1,) + tuple(x.shape[x.dim() - trailing :])), lead


@dataclass
@ProcessorStepRegistry.register(name="flowpolicies_depth_to_metres")
class DepthToMetresStep(ObservationProcessorStep):
    """Converts `observation.images.<cam>_depth` from ``depth_unit`` to metres and validates it.

    Zero means "no measurement" (holes, background) and stays zero, and so does anything closer than
    ``min_depth_m`` (a decoded depth video's floor); NaN/inf, an all-zero map and values that cannot
    be metres are errors, because a policy fed them silently learns garbage.
    """

    cameras: list[str] = field(default_factory=list)
    depth_unit: str = "mm"
    min_depth_m: float = MIN_MEASURABLE_DEPTH_M

    def __post_init__(self):
        if self.depth_unit not in DEPTH_UNIT_SCALE:
            raise DepthInputError(
                f"depth_unit must be one of {sorted(DEPTH_UNIT_SCALE)}, got {self.depth_unit!r}"
            )

    def observation(self, observation):
        out = dict(observation)
        for cam in self.cameras:
            key = depth_key(cam)
            if key not in out:
                raise DepthInputError(
                    f"missing depth {key!r} for camera {cam!r}: the policy expects metric depth of shape (1, H, W); "
                    f"observation keys are {sorted(k for k in out if k.startswith('observation.'))}"
                )
            depth = torch.as_tensor(out[key]).float()
            out[key] = check_depth_metres(
                depth * DEPTH_UNIT_SCALE[self.depth_unit], key, self.depth_unit, min_depth_m=self.min_depth_m
            )
        return out

    def transform_features(self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]):
        return features

    def get_config(self) -> dict[str, Any]:
        return {"cameras": list(self.cameras), "depth_unit": self.depth_unit, "min_depth_m": self.min_depth_m}


def _check_some_depth_per_map(depth: torch.Tensor, key: str) -> None:
    flat, _ = _leading_flatten(depth, 3)
    per_image_valid = (flat > 0).flatten(1).any(dim=1)
    if not per_image_valid.all():
        raise DepthInputError(
            f"{key}: expected at least one pixel > 0 per depth map (0 marks a missing measurement), found "
            f"{int((~per_image_valid).sum())} of {flat.shape[0]} maps all zero; check the depth stream"
        )


def check_depth_metres(
    depth: torch.Tensor, key: str, unit: str, min_depth_m: float = MIN_MEASURABLE_DEPTH_M
) -> torch.Tensor:
    """Validated metric depth, with values below ``min_depth_m`` set to 0 (no measurement)."""
    bad = ~torch.isfinite(depth)
    if bad.any():
        raise DepthInputError(
            f"{key}: depth must be finite (0 marks a missing measurement), found {int(bad.sum())} NaN/inf values "
            f"of {depth.numel()}"
        )
    if (depth < 0).any():
        scale = DEPTH_UNIT_SCALE[unit]
        raise DepthInputError(
            f"{key}: depth must be >= 0, found minimum {float(depth.min()) / scale:.4g} {unit}"
        )
    _check_some_depth_per_map(depth, key)
    valid = depth[depth > 0]
    measurable = valid[valid >= min_depth_m]
    # the unit check looks at real measurements, not at a depth video's floor of decoded holes
    peak, median = float(valid.max()), float((measurable if measurable.numel() else valid).median())
    scale = DEPTH_UNIT_SCALE[unit]

    def shown(metres: float) -> str:
        return f"{metres:.4g} m" if unit == "m" else f"{metres / scale:.4g} {unit} = {metres:.4g} m"

    if peak > MAX_PLAUSIBLE_DEPTH_M:
        if unit == "m" and peak * DEPTH_UNIT_SCALE["mm"] <= MAX_PLAUSIBLE_DEPTH_M:
            hint = "the values look like millimetres read as metres: set depth_unit='mm'"
        else:
            hint = "is the depth unit wrong? set the policy's depth_unit to the dataset's --dataset.depth_output_unit"
        raise DepthInputError(
            f"{key}: expected depth <= {MAX_PLAUSIBLE_DEPTH_M} m (a table-top scene), found up to {shown(peak)}; {hint}"
        )
    if median < MIN_PLAUSIBLE_MEDIAN_DEPTH_M:
        raise DepthInputError(
            f"{key}: expected a median depth >= {MIN_PLAUSIBLE_MEDIAN_DEPTH_M} m, found {shown(median)}; "
            f"the values look like metres read as {unit}: set depth_unit='m'"
        )
    depth = torch.where(depth < min_depth_m, torch.zeros_like(depth), depth)
    _check_some_depth_per_map(depth, key)
    return depth


def observation_calibration(observation, cam: str) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Validated per-frame (K (N, 3, 3), world-from-camera (N, 4, 4)) of ``cam``, or None if absent."""
    k_key, e_key = intrinsics_key(cam), extrinsics_key(cam)
    if k_key not in observation or e_key not in observation:
        return None
    k = torch.as_tensor(observation[k_key]).float()
    e = torch.as_tensor(observation[e_key]).float()
    validate_intrinsics(k.detach().cpu().numpy(), k_key)
    validate_extrinsics(e.detach().cpu().numpy(), e_key)
    return k.reshape(-1, 3, 3), e.reshape(-1, 4, 4)


@dataclass
@ProcessorStepRegistry.register(name="flowpolicies_check_calibration")
class CalibrationCheckStep(ObservationProcessorStep):
    """Validates per-frame `observation.intrinsics.<cam>` / `observation.extrinsics.<cam>` (shape, finite,
    positive focal lengths, rigid transform) for policies that read them in the model (3dfa); a
    malformed matrix would otherwise silently scatter the scene's 3D points. Absent keys pass (a
    fixed calibration_file may stand in; the model names what is missing)."""

    cameras: list[str] = field(default_factory=list)

    def observation(self, observation):
        for cam in self.cameras:
            observation_calibration(observation, cam)
        return observation

    def transform_features(self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]):
        return features

    def get_config(self) -> dict[str, Any]:
        return {"cameras": list(self.cameras)}


@dataclass
@ProcessorStepRegistry.register(name="flowpolicies_point_cloud_from_depth")
class PointCloudFromDepthStep(ObservationProcessorStep):
    """Builds `observation.point_cloud` from metric depth + calibration (after DepthToMetresStep).

    Uses the same geometry function as the envs and the recorder, so a cloud built here equals the
    one recorded. Calibration comes from the observation (`observation.intrinsics.<cam>`,
    `observation.extrinsics.<cam>`), else from ``calibration`` / ``calibration_file`` (see
    spatial/calibration.py for the format). Skipped when the observation already has a cloud.
    """

    cameras: list[str] = field(default_factory=list)
    num_points: int = 1024
    bounds_min: list[float] | None = None
    bounds_max: list[float] | None = None
    use_rgb: bool = True
    sampling: str = "fps"
    calibration: dict | None = None
    calibration_file: str | None = None
    min_points: int = 1

    def __post_init__(self):
        self._fixed = None
        self._warned_few_points = False
        # Saved inline into policy_preprocessor.json: a reloaded pipeline needs no calibration file.
        self.calibration = resolve_fixed_calibration(self.calibration, self.calibration_file)
        if self.calibration is not None:
            self._fixed = parse_calibration(self.calibration)

    def _calibration(self, observation, cam: str, batch_shape) -> tuple[torch.Tensor, torch.Tensor]:
        k_key, e_key = intrinsics_key(cam), extrinsics_key(cam)
        per_frame = observation_calibration(observation, cam)
        if per_frame is not None:
            return per_frame
        if self._fixed is None:
            raise CalibrationError(
                f"camera {cam!r} has no calibration: expected {k_key!r} (3x3) and {e_key!r} (4x4 world-from-camera) "
                "in the observation, or a policy calibration / calibration_file entry for it"
            )
        if cam not in self._fixed:
            raise CalibrationError(
                f"{self.calibration_file or 'calibration'}: expected an entry for camera {cam!r} (the observation has "
                f"no {k_key!r} / {e_key!r}), found cameras {sorted(self._fixed)}"
            )
        n = int(torch.tensor(batch_shape).prod()) if batch_shape else 1
        k = torch.as_tensor(self._fixed[cam]["intrinsics"]).float().expand(n, 3, 3)
        e = torch.as_tensor(self._fixed[cam]["extrinsics"]).float().expand(n, 4, 4)
        return k, e

    def observation(self, observation):
        if OBS_POINT_CLOUD in observation:
            return observation
        out = dict(observation)
        depths, ks, exts, colors, lead = [], [], [], [], None
        for cam in self.cameras:
            key = depth_key(cam)
            if key not in out:
                raise DepthInputError(f"cannot build a point cloud: missing {key!r} for camera {cam!r}")
            depth, lead = _leading_flatten(torch.as_tensor(out[key]).float(), 3)  # (N, 1, H, W)
            k, e = self._calibration(out, cam, lead)
            depths.append(depth[:, 0])
            ks.append(k.to(depth.device))
            exts.append(e.to(depth.device))
            if self.use_rgb:
                rgb_name = rgb_key(cam)
                if rgb_name not in out:
                    raise DepthInputError(f"use_rgb=True but {rgb_name!r} is missing for camera {cam!r}")
                rgb, _ = _leading_flatten(torch.as_tensor(out[rgb_name]).float(), 3)
                if rgb.shape[-2:] != depth.shape[-2:]:
                    raise DepthInputError(
                        f"{rgb_name} is {tuple(rgb.shape[-2:])} but {key} is {tuple(depth.shape[-2:])}: "
                        "RGB and depth must be registered at the same resolution"
                    )
                colors.append(rgb.permute(0, 2, 3, 1))
        cloud, mask = geometry.build_point_cloud(
            depths,
            ks,
            exts,
            self.num_points,
            colors=colors if self.use_rgb else None,
            bounds_min=self.bounds_min,
            bounds_max=self.bounds_max,
            sampling=self.sampling,
        )
        counts = mask.sum(dim=1)
        if int(counts.min()) < self.min_points:
            raise DepthInputError(
                f"{OBS_POINT_CLOUD}: expected >= {self.min_points} point(s) inside the crop box {self.bounds_min} .. "
                f"{self.bounds_max}, found {int(counts.min())} from cameras {self.cameras}: check the crop bounds "
                "(point_cloud_bounds_min/max), the calibration and the depth unit"
            )
        if int(counts.min()) < self.num_points and not self._warned_few_points:
            self._warned_few_points = True  # once: a low-resolution camera would repeat it every frame
            logging.getLogger(__name__).warning(
                "%s: expected %d points (num_points), found only %d inside the crop box from cameras %s; padding "
                "repeats the first point (harmless for max-pooling; lower num_points or widen the bounds)",
                OBS_POINT_CLOUD,
                self.num_points,
                int(counts.min()),
                self.cameras,
            )
        if not self.use_rgb:  # keep the (N, 6) layout of docs/usage.md; rgb channels are zero
            cloud = torch.cat([cloud, torch.zeros_like(cloud)], dim=-1)
        out[OBS_POINT_CLOUD] = cloud.reshape(lead + cloud.shape[1:])
        return out

    def transform_features(self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]):
        from lerobot.configs import FeatureType

        obs = features.get(PipelineFeatureType.OBSERVATION, {})
        if OBS_POINT_CLOUD not in obs:
            obs[OBS_POINT_CLOUD] = PolicyFeature(type=FeatureType.STATE, shape=(self.num_points, 6))
        return features

    def get_config(self) -> dict[str, Any]:
        return {
            "cameras": list(self.cameras),
            "num_points": self.num_points,
            "bounds_min": self.bounds_min,
            "bounds_max": self.bounds_max,
            "use_rgb": self.use_rgb,
            "sampling": self.sampling,
            "calibration": self.calibration,
            "calibration_file": self.calibration_file,
            "min_points": self.min_points,
        }


@dataclass
@ProcessorStepRegistry.register(name="flowpolicies_add_batch_dim")
class AddBatchDimToCustomKeysStep(ObservationProcessorStep):
    """LeRobot's AddBatchDimension only knows the standard keys; this one handles our 3D keys.

    ``ndims`` maps a key to its unbatched number of dims (e.g. point cloud 2, intrinsics 2, depth 3);
    a value with exactly that many dims gets a leading batch dim (single-observation inference).
    """

    ndims: dict[str, int] = field(default_factory=dict)

    def observation(self, observation):
        out = dict(observation)
        for key, nd in self.ndims.items():
            value = out.get(key)
            if isinstance(value, torch.Tensor) and value.dim() == nd:
                out[key] = value.unsqueeze(0)
        return out

    def transform_features(self, features):
        return features

    def get_config(self) -> dict[str, Any]:
        return {"ndims": dict(self.ndims)}
