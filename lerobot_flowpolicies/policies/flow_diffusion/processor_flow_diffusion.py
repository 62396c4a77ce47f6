"""Pre/post processors of 3dfdp: LeRobot's four named steps plus the shared 3D steps.

Normalization: only `observation.state` and `action` go through LeRobot's normalizer (MIN_MAX);
the point cloud stays metric (PointNet and the kNN query grouping need true distances) and the flow
labels are normalized inside the model by its saved flow scale.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
    UnnormalizerProcessorStep,
)
from lerobot.processor.factory import make_policy_processor_pipelines

from lerobot_flowpolicies.integration.keys import (
    FLOW_DISPLACEMENTS,
    FLOW_QUERY_POINTS,
    FLOW_VALID,
    OBS_POINT_CLOUD,
    OBS_STATE,
    depth_key,
    extrinsics_key,
    intrinsics_key,
)
from lerobot_flowpolicies.integration.processor_steps import (
    AddBatchDimToCustomKeysStep,
    DepthToMetresStep,
    PointCloudFromDepthStep,
)
from lerobot_flowpolicies.policies.flow_diffusion.configuration_flow_diffusion import FlowDiffusion3DConfig


def make_3dfdp_pre_post_processors(
    config: FlowDiffusion3DConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """rename -> batch -> batch 3D keys -> device -> [depth -> metres -> point cloud] -> normalize (state, action)."""
    ndims = {OBS_POINT_CLOUD: 2, FLOW_QUERY_POINTS: 2, FLOW_DISPLACEMENTS: 3, FLOW_VALID: 2}
    for cam in config.point_cloud_cameras:
        ndims.update({depth_key(cam): 3, intrinsics_key(cam): 2, extrinsics_key(cam): 2})
    steps = [
        RenameObservationsProcessorStep(rename_map={}),
        AddBatchDimensionProcessorStep(),
        AddBatchDimToCustomKeysStep(ndims=ndims),
        DeviceProcessorStep(device=config.device),
    ]
    if config.point_cloud_cameras:
        steps += [
            DepthToMetresStep(cameras=list(config.point_cloud_cameras), depth_unit=config.depth_unit),
            PointCloudFromDepthStep(
                cameras=list(config.point_cloud_cameras),
                num_points=config.num_points,
                bounds_min=list(config.point_cloud_bounds_min),
                bounds_max=list(config.point_cloud_bounds_max),
                use_rgb=config.use_point_cloud_rgb,
                calibration=config.calibration,
                calibration_file=config.calibration_file,
            ),
        ]
    normalized = {k: v for k, v in config.input_features.items() if k == OBS_STATE}
    steps.append(
        NormalizerProcessorStep(
            features={**normalized, **config.output_features},
            norm_map=config.normalization_mapping,
            stats=dataset_stats,
        )
    )
    post = [
        UnnormalizerProcessorStep(
            features=config.output_features, norm_map=config.normalization_mapping, stats=dataset_stats
        ),
        DeviceProcessorStep(device="cpu"),
    ]
    return make_policy_processor_pipelines(input_steps=steps, output_steps=post)
