"""Meta-World's own scripted policies (all 50 v3 tasks) as ScriptedExperts."""

from __future__ import annotations

import numpy as np

from lerobot_flowpolicies.data.experts import ScriptedExpert, register_expert
from lerobot_flowpolicies.envs.tasks import metaworld_task_tables


class MetaWorldExpert(ScriptedExpert):
    def __init__(self, task: str, variant: str | None = None):
        self.variant = self.resolve_variant(variant, "Meta-World")
        import metaworld.policies as mw_policies

        policy_name = metaworld_task_tables().expert_policy_names[task]
        self.policy = getattr(mw_policies, policy_name)()

    def reset(self, env, seed: int) -> None:
        pass  # Meta-World's scripted policies are stateless functions of the 39-D state

    def act(self, env, observation: dict) -> np.ndarray:
        return np.clip(self.policy.get_action(env.last_raw_obs), -1.0, 1.0).astype(np.float32)


@register_expert("metaworld_3d")
def _make(env_config, variant: str | None = None):
    from lerobot_flowpolicies.envs.tasks import expand_metaworld_tasks

    tasks = expand_metaworld_tasks(env_config.task)
    if len(tasks) != 1:
        raise ValueError(f"recording needs one Meta-World task, got {env_config.task!r} ({len(tasks)} tasks)")
    return MetaWorldExpert(tasks[0], variant)
