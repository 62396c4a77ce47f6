"""Our policy classes pass the checks LeRobot's own test suite applies to its built-in policies."""

import inspect

import pytest
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_policy_config

from tests import test_discovery

# The set test_discovery asserts LeRobot registers, so a new policy type is checked here too.
OUR_POLICY_TYPES = tuple(sorted(test_discovery.OUR_POLICY_TYPES))


@pytest.mark.parametrize("policy_type", OUR_POLICY_TYPES)
def test_policy_and_config_classes_are_real_classes(policy_type):
    """LeRobot's ``test_get_policy_and_config_classes``: ``__init__``'s ``config`` annotation is the class.

    A ``from __future__ import annotations`` in a modeling file turns that annotation into a string, and
    ``issubclass(config_cls, "H3DPConfig")`` raises.
    """
    policy_cls = get_policy_class(policy_type)
    config = make_policy_config(policy_type)
    assert policy_cls.name == policy_type
    assert isinstance(policy_cls.config_class, type) and issubclass(policy_cls.config_class, PreTrainedConfig)
    assert type(config) is policy_cls.config_class
    annotation = inspect.signature(policy_cls.__init__).parameters["config"].annotation
    assert isinstance(annotation, type), f"{policy_cls.__name__}.__init__ config annotation is {annotation!r}"
    assert issubclass(type(config), annotation)
    assert config.type == policy_type


@pytest.mark.parametrize("policy_type", OUR_POLICY_TYPES)
def test_processors_build_from_a_bare_config(policy_type):
    """LeRobot builds (and its tests build) processors before ``make_policy`` fills the input features."""
    from lerobot.policies.factory import make_pre_post_processors

    config = make_policy_config(policy_type, device="cpu")
    assert not config.input_features
    pre, post = make_pre_post_processors(config)
    assert pre.steps and post.steps


def test_h3dp_bare_config_processor_converts_the_named_camera():
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_flowpolicies.integration.processor_steps import DepthToMetresStep

    def depth_cameras(config):
        pre, _ = make_pre_post_processors(config)
        return [s.cameras for s in pre.steps if isinstance(s, DepthToMetresStep)]

    assert depth_cameras(make_policy_config("h3dp", device="cpu")) == [[]]
    assert depth_cameras(make_policy_config("h3dp", device="cpu", camera="top")) == [["top"]]
