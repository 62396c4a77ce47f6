"""LeRobot config hooks that all three policies share (mixed in before PreTrainedConfig)."""

from __future__ import annotations

from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import DiffuserSchedulerConfig


class SharedPolicyPresets:
    """Optimizer/scheduler presets from ``optimizer_*`` / ``scheduler_*`` fields and the observation
    history window; a config without ``scheduler_name`` (or with it None) trains at a constant rate."""

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=tuple(self.optimizer_betas),
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig | None:
        name = getattr(self, "scheduler_name", None)
        if name is None:
            return None
        return DiffuserSchedulerConfig(name=name, num_warmup_steps=self.scheduler_warmup_steps)

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def reward_delta_indices(self) -> None:
        return None
