"""h3dp pre/post processors: LeRobot's default steps plus the shared depth-to-metres conversion.

pre:  rename -> to_batch -> DepthToMetresStep (validates NaN/inf/all-zero/unit, mm -> m) -> device -> normalize
post: unnormalize -> cpu
RGB and depth are not normalized (VISUAL is IDENTITY): layering needs metric depth.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from lerobot_flowpolicies.common.processor_steps import DepthToMetresStep
from lerobot_flowpolicies.policies.h3dp.configuration_h3dp import H3DPConfig


def make_h3dp_pre_post_processors(
    config: H3DPConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    s = make_default_policy_processor_steps(config, dataset_stats)
    depth = DepthToMetresStep(cameras=[config.resolve_camera()], depth_unit=config.depth_unit)
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, depth, s.to_device, s.normalize],
        output_steps=[s.unnormalize, s.to_cpu],
    )
