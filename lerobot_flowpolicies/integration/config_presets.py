"""LeRobot config hooks that all three policies share (mixed in before PreTrainedConfig)."""

from __future__ import annotations

import json
from pathlib import Path

from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import DiffuserSchedulerConfig

# diffusers' schedules that need no extra arguments (lerobot's DiffuserSchedulerConfig builds them).
LR_SCHEDULES = ("constant", "constant_with_warmup", "linear", "cosine", "cosine_with_restarts", "polynomial")


class SharedPolicyPresets:
    """Optimizer/scheduler presets from ``optimizer_*`` / ``scheduler_*`` fields and the observation
    history window; a config without ``scheduler_name`` (or with it None) trains at a constant rate."""

    def check_action_matches_checkpoint(self) -> None:
        """Fail clearly when the env/dataset's action size differs from the loaded checkpoint's.

        ``make_policy`` overwrites ``output_features`` with the env's (lerobot-eval) or dataset's
        (fine-tuning) action before loading the weights; a mismatch would otherwise surface as a
        torch "size mismatch for ...unet..." dump. Called from each policy's ``validate_features``.
        """
        path = getattr(self, "pretrained_path", None)
        config_file = Path(path) / "config.json" if path else None
        if config_file is None or not config_file.is_file():
            return  # training from scratch, or a Hub id (its config is the one in use)
        saved = json.loads(config_file.read_text()).get("output_features", {}).get("action")
        current = (self.output_features or {}).get("action")
        if saved is None or current is None:
            return
        saved_shape, current_shape = tuple(saved["shape"]), tuple(current.shape)
        if saved_shape != current_shape:
            raise ValueError(
                f"'action': the checkpoint {str(path)!r} predicts actions of shape {saved_shape}, but the env or "
                f"dataset in use has actions of shape {current_shape}; evaluate/fine-tune it on the env and "
                "control mode it was trained on (e.g. a 4-D Meta-World policy cannot drive aloha_3d's 14-D joints)"
            )

    def __post_init__(self):
        super().__post_init__()
        self._check_lr_schedule()

    def _check_lr_schedule(self) -> None:
        """Reject an unknown LR schedule at config time: diffusers would only fail once the dataset has loaded."""
        name = getattr(self, "scheduler_name", None)
        if name is not None and name not in LR_SCHEDULES:
            raise ValueError(f"scheduler_name must be null or one of {LR_SCHEDULES}, got {name!r}")
        if getattr(self, "scheduler_warmup_steps", 0) < 0:
            raise ValueError(f"scheduler_warmup_steps must be >= 0, got {self.scheduler_warmup_steps}")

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
