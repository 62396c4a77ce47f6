"""Pre/post processors for `--policy.type=3dfa`.

pre:  rename_observations_processor -> to_batch_processor -> flowpolicies_add_batch_dim (our 3D keys)
      -> flowpolicies_check_calibration (validates per-frame K / extrinsics, on the CPU)
      -> device_processor -> flowpolicies_depth_to_metres (validates depth, converts to metres)
      -> normalizer_processor (identity for every feature: see FlowMatchActor3DConfig)
post: unnormalizer_processor -> device_processor (cpu)
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from lerobot_flowpolicies.integration import keys
from lerobot_flowpolicies.integration.processor_steps import (
    AddBatchDimToCustomKeysStep,
    CalibrationCheckStep,
    DepthToMetresStep,
)
from lerobot_flowpolicies.policies.flowmatch_actor.configuration_flowmatch_actor import FlowMatchActor3DConfig


def make_3dfa_pre_post_processors(
    config: FlowMatchActor3DConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    cameras = config.camera_names()
    ndims = {keys.OBS_EE_POSE: 1}
    for cam in cameras:
        ndims[keys.depth_key(cam)] = 3
        ndims[keys.intrinsics_key(cam)] = 2
        ndims[keys.extrinsics_key(cam)] = 2
    s = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[
            s.rename_observations,
            s.add_batch_dim,
            AddBatchDimToCustomKeysStep(ndims=ndims),
            CalibrationCheckStep(cameras=cameras),
            s.to_device,
            DepthToMetresStep(cameras=cameras, depth_unit=config.depth_unit),
            s.normalize,
        ],
        output_steps=[s.unnormalize, s.to_cpu],
    )
