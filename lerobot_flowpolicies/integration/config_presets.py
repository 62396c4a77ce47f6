"""Config fields and LeRobot hooks that all three policies share (mixed in before PreTrainedConfig).

The optimizer, LR-schedule and EMA fields are declared once, in :class:`SharedPolicyPresets`, with Diffusion
Policy / DP3's values, which 3dfdp and h3dp keep. A policy whose paper trains differently names its own
defaults with :func:`policy_defaults` under ``@dataclass`` instead of declaring the fields again, so every
policy has the same field names, types, help text and ``--policy.<field>`` flags.
"""

from __future__ import annotations

import json
import typing
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path

from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import DiffuserSchedulerConfig

# diffusers' schedules that need no extra arguments (lerobot's DiffuserSchedulerConfig builds them).
LR_SCHEDULES = ("constant", "constant_with_warmup", "linear", "cosine", "cosine_with_restarts", "polynomial")


@dataclass
class SharedPolicyPresets:
    """Optimizer/scheduler presets from the ``optimizer_*`` / ``scheduler_*`` fields, the EMA fields and the
    observation history window; ``scheduler_name`` None trains at a constant rate."""

    # -- optimizer: AdamW (lerobot-train builds it from get_optimizer_preset) ---------------------
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0
    # LR schedule: a diffusers schedule name (LR_SCHEDULES), decayed over ``--steps`` after a linear warm-up
    # of ``scheduler_warmup_steps``, or None for a constant rate.
    scheduler_name: str | None = "cosine"
    scheduler_warmup_steps: int = 500

    # -- EMA of the weights, used for inference (nn/ema.py; moved by ``policy.update()``) ----------
    # Diffusion Policy's warm-up: decay 1 - (1 + step) ** -ema_power, capped at ema_max_decay. Checkpoints
    # then hold both copies; inference reads the average, resuming training the online weights.
    use_ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999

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
                f"'action': the checkpoint {str(path)!r} predicts actions of shape {saved_shape}, but the "
                f"env or dataset in use has actions of shape {current_shape}; evaluate/fine-tune it on the "
                "env and control mode it was trained on (e.g. a 4-D Meta-World policy cannot drive "
                "aloha_3d's 14-D joints)"
            )

    def __post_init__(self):
        super().__post_init__()
        self._check_lr_schedule()
        self._check_ema()

    def _check_lr_schedule(self) -> None:
        """Reject an unknown LR schedule at config time: diffusers would fail only after the data loaded."""
        name = self.scheduler_name
        if name is not None and name not in LR_SCHEDULES:
            raise ValueError(f"scheduler_name must be null or one of {LR_SCHEDULES}, got {name!r}")
        if self.scheduler_warmup_steps < 0:
            raise ValueError(f"scheduler_warmup_steps must be >= 0, got {self.scheduler_warmup_steps}")

    def _check_ema(self) -> None:
        if not self.ema_power > 0 or not 0 <= self.ema_max_decay < 1:
            raise ValueError(
                f"ema_power must be > 0 and ema_max_decay in [0, 1); got ema_power={self.ema_power}, "
                f"ema_max_decay={self.ema_max_decay}"
            )

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=tuple(self.optimizer_betas),
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig | None:
        if self.scheduler_name is None:
            return None
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def reward_delta_indices(self) -> None:
        return None


SHARED_FIELDS = tuple(f.name for f in fields(SharedPolicyPresets))


def policy_defaults(**defaults):
    """Class decorator, written under ``@dataclass``: this policy's defaults for some of the shared fields.

    Why: a field keeps its one declaration in SharedPolicyPresets (type, help text, place in config.json);
    only its default changes, so no policy config writes the field out a second time. The decorator gives
    the class the field's annotation and the new default before ``@dataclass`` reads them.
    """
    unknown = sorted(set(defaults) - set(SHARED_FIELDS))
    if unknown:
        raise TypeError(
            f"policy_defaults: {unknown} are not shared fields; the shared fields are {list(SHARED_FIELDS)}"
        )
    hints = typing.get_type_hints(SharedPolicyPresets)

    def apply(cls: type) -> type:
        if is_dataclass(cls) and "__dataclass_fields__" in cls.__dict__:
            raise TypeError(
                f"{cls.__name__}: @policy_defaults(...) must come below @dataclass (it runs first), "
                "so that the dataclass sees the new defaults"
            )
        if not issubclass(cls, SharedPolicyPresets):
            raise TypeError(f"{cls.__name__}: @policy_defaults(...) needs a subclass of SharedPolicyPresets")
        annotations = cls.__dict__.get("__annotations__")
        if annotations is None:
            cls.__annotations__ = annotations = {}
        redeclared = sorted(set(defaults) & set(annotations))
        if redeclared:
            raise TypeError(
                f"{cls.__name__} declares the shared field(s) {redeclared} itself and sets them in "
                "@policy_defaults(...): keep only the policy_defaults entry"
            )
        for name, value in defaults.items():
            annotations[name] = hints[name]
            setattr(cls, name, value)
        return cls

    return apply
