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

from lerobot_flowpolicies.integration.processor_steps import DepthToMetresStep
from lerobot_flowpolicies.policies.h3dp.configuration_h3dp import H3DPConfig


def make_h3dp_pre_post_processors(
    config: H3DPConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    s = make_default_policy_processor_steps(config, dataset_stats)
    depth = DepthToMetresStep(cameras=_depth_cameras(config), depth_unit=config.depth_unit)
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, depth, s.to_device, s.normalize],
        output_steps=[s.unnormalize, s.to_cpu],
    )


def _depth_cameras(config: H3DPConfig) -> list[str]:
    """The camera whose depth the pipeline converts; none yet for a bare config.

    LeRobot may build processors from a config whose ``input_features`` are still empty (its own tests
    do, before ``make_policy`` fills them from the dataset), as LeRobot's built-ins and our other two
    policies allow. ``lerobot-train`` builds them after ``make_policy``, so a saved pipeline names the
    camera; an explicit ``--policy.camera`` is used either way.
    """
    if config.camera is None and not config.input_features:
        return []
    return [config.resolve_camera()]
