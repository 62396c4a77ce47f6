"""The one list of modules whose import registers something with LeRobot, and what the plugin wires up.

This is the package's composition root (the top floor, docs/design.md#layers): besides registering,
it installs the LeRobot patches and hands 3dfdp its flow renderer, a viewer the policy may not import.
"""

import importlib

REGISTERING_MODULES = (
    "lerobot_flowpolicies.envs.configs",
    "lerobot_flowpolicies.envs.processor_env3d",
    "lerobot_flowpolicies.integration.processor_steps",
    "lerobot_flowpolicies.policies.flowmatch_actor.configuration_flowmatch_actor",
    "lerobot_flowpolicies.policies.flowmatch_actor.processor_flowmatch_actor",
    "lerobot_flowpolicies.policies.flow_diffusion.configuration_flow_diffusion",
    "lerobot_flowpolicies.policies.flow_diffusion.processor_flow_diffusion",
    "lerobot_flowpolicies.policies.h3dp.configuration_h3dp",
    "lerobot_flowpolicies.policies.h3dp.processor_h3dp",
)


def register_all() -> None:
    for name in REGISTERING_MODULES:
        importlib.import_module(name)
    from lerobot_flowpolicies.integration import lerobot_patches
    from lerobot_flowpolicies.policies.flow_diffusion.flow_viz_hook import install_flow_renderer

    lerobot_patches.install_dataset_query_patch()
    lerobot_patches.install_resume_rng_patch()
    lerobot_patches.install_history_keys_patch()
    lerobot_patches.install_pandas_array_patch()
    lerobot_patches.install_ddp_teardown_patch()
    install_flow_renderer(render_policy_flow)


def render_policy_flow(flow: dict, path, title: str):
    """`tools.flow_viz.render_policy_flow`, imported at the first drawing (the plugin import stays light)."""
    from lerobot_flowpolicies.tools.flow_viz import render_policy_flow as render

    return render(flow, path, title)
