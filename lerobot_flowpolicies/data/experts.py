"""Scripted experts behind one interface, looked up by env type; the recorder only sees this file."""

from __future__ import annotations

import abc
from collections.abc import Callable

import numpy as np

_EXPERT_FACTORIES: dict[str, Callable] = {}


class ScriptedExpert(abc.ABC):
    """Produces actions in the env's own control mode; ``reset`` is called with the episode seed."""

    @abc.abstractmethod
    def reset(self, env, seed: int) -> None: ...

    @abc.abstractmethod
    def act(self, env, observation: dict) -> np.ndarray: ...


def register_expert(env_type: str):
    def decorator(factory: Callable):
        _EXPERT_FACTORIES[env_type] = factory
        return factory

    return decorator


def make_expert(env_config) -> ScriptedExpert:
    """Expert for ``env_config`` (imports the expert module of its env type on demand)."""
    env_type = env_config.type
    if env_type not in _EXPERT_FACTORIES:
        module = {"metaworld_3d": "experts_metaworld", "aloha_3d": "experts_aloha"}.get(env_type)
        if module is not None:
            __import__(f"lerobot_flowpolicies.data.{module}")
    if env_type not in _EXPERT_FACTORIES:
        raise ValueError(f"no scripted expert for env type {env_type!r}; available: {sorted(_EXPERT_FACTORIES)}")
    return _EXPERT_FACTORIES[env_type](env_config)
