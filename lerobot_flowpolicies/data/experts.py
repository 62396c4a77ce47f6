"""Scripted experts behind one interface, looked up by env type; the recorder only sees this file."""

from __future__ import annotations

import abc
from collections.abc import Callable

import numpy as np

_EXPERT_FACTORIES: dict[str, Callable] = {}


class ScriptedExpert(abc.ABC):
    """Produces actions in the env's own control mode; ``reset`` is called with the episode seed."""

    variants: tuple[str, ...] = ("default",)  # scripts a subclass can follow, the first is the default
    variant = "default"  # which of them this instance follows (``make_expert(..., variant)``)

    @classmethod
    def resolve_variant(cls, variant: str | None, scripts_of: str) -> str:
        """``variant`` checked against ``variants`` (None: the default); ``scripts_of`` names the task
        or benchmark in the error, so a typo in ``--expert_variant`` fails before anything is recorded."""
        variant = variant or cls.variants[0]
        if variant not in cls.variants:
            raise ValueError(
                f"expert_variant={variant!r} is not a {scripts_of} script; available: {list(cls.variants)}"
            )
        return variant

    @abc.abstractmethod
    def reset(self, env, seed: int) -> None: ...

    @abc.abstractmethod
    def act(self, env, observation: dict) -> np.ndarray: ...

    def position_action_dims(self, env) -> list[int] | None:
        """Action components that are absolute end-effector positions in metres (None: the control
        mode has none), where the recorder may add execution noise without changing their meaning."""
        return None


class ExecutionNoise:
    """DART-style noise: a slowly drifting offset added to the positions the env executes, while the
    dataset keeps the expert's clean action as the label.

    Why: a scripted expert only visits its own path, so a policy that drifts a centimetre off it has
    never seen the way back; with the executed path perturbed, the demos contain off-path states
    labelled with the expert's target. The offset is AR(1) per component (``correlation`` per step,
    stationary std ``std`` metres) so the arm really leaves the path instead of jittering around it,
    and it is seeded by the episode seed so an episode regenerates exactly.
    """

    @staticmethod
    def check(std: float, correlation: float) -> None:
        """Named after the recorder's flags, which are where these numbers come from."""
        if std < 0:
            raise ValueError(f"action_noise_std must be >= 0 metres, got {std}")
        if not 0 <= correlation < 1:
            raise ValueError(f"action_noise_correlation must be in [0, 1), got {correlation}")

    @classmethod
    def for_episode(cls, expert: "ScriptedExpert", env, seed: int, std: float, correlation: float):
        """The noise of the episode of ``seed`` (None when ``std`` is 0), as recorder and replay build it."""
        return cls(std, correlation, expert.position_action_dims(env), seed) if std > 0 else None

    def __init__(self, std: float, correlation: float, dims: list[int], seed: int):
        self.check(std, correlation)
        self.std, self.correlation, self.dims = std, correlation, list(dims)
        self.rng = np.random.default_rng([seed, 0xDA27])
        self.offset = self.rng.normal(0.0, std, len(self.dims))

    def __call__(self, action: np.ndarray) -> np.ndarray:
        """The action to execute this step (a copy); advances the offset."""
        executed = np.array(action, dtype=np.float32, copy=True)
        executed[self.dims] += self.offset.astype(np.float32)
        innovation = self.rng.normal(0.0, self.std * np.sqrt(1.0 - self.correlation**2), len(self.dims))
        self.offset = self.correlation * self.offset + innovation
        return executed


def register_expert(env_type: str):
    def decorator(factory: Callable):
        _EXPERT_FACTORIES[env_type] = factory
        return factory

    return decorator


def make_expert(env_config, variant: str | None = None) -> ScriptedExpert:
    """Expert for ``env_config`` (imports the expert module of its env type on demand); ``variant``
    picks one of a task's alternative scripts (None: its default)."""
    env_type = env_config.type
    if env_type not in _EXPERT_FACTORIES:
        module = {"metaworld_3d": "experts_metaworld", "aloha_3d": "experts_aloha"}.get(env_type)
        if module is not None:
            __import__(f"lerobot_flowpolicies.data.{module}")
    if env_type not in _EXPERT_FACTORIES:
        raise ValueError(
            f"no scripted expert for env type {env_type!r}; available: {sorted(_EXPERT_FACTORIES)}"
        )
    return _EXPERT_FACTORIES[env_type](env_config, variant)
