"""`--env.observe_rgb=false`: the 3D envs skip the RGB pass; everything a point-cloud policy reads is unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.utils import env_to_policy_features, preprocess_observation

import lerobot_flowpolicies  # noqa: F401  (registers 3dfdp and the envs)
from lerobot_flowpolicies.envs.cameras import CameraRig, depth_preview
from lerobot_flowpolicies.envs.configs import Aloha3DEnvConfig, MetaWorld3DEnvConfig
from lerobot_flowpolicies.integration.keys import FLOW_QUERY_POINTS, OBS_STATE, rgb_key
from tests.policies.test_flow_diffusion import small_config

SMALL = dict(task="drawer-open-v3", image_height=64, image_width=64, num_points=256)
ACTIONS = [np.array([0.3, -0.2, 0.1, 0.5], np.float32), np.array([-0.4, 0.5, -0.2, -1.0], np.float32)]


def _assert_same_but_rgb(with_rgb: dict, without: dict, where: str) -> None:
    """Key by key: ``without`` lacks only "pixels"; its cloud has the same xyz bits and colour columns 0."""
    assert set(with_rgb) - set(without) == {"pixels"} and set(without) <= set(with_rgb), where
    for key, value in without.items():
        if key == "point_cloud":
            assert value.shape == with_rgb[key].shape and value.dtype == with_rgb[key].dtype, where
            assert value[:, :3].tobytes() == with_rgb[key][:, :3].tobytes(), f"{where}: cloud xyz"
            assert not value[:, 3:].any(), f"{where}: cloud colours"
            assert with_rgb[key][:, 3:].any(), f"{where}: the RGB run's cloud has colours"
        else:
            assert value.dtype == with_rgb[key].dtype and value.tobytes() == with_rgb[key].tobytes(), (
                f"{where}: {key}"
            )


def test_metaworld_observations_without_rgb_equal_those_with_it():
    with_rgb = MetaWorld3DEnvConfig(**SMALL).make_single_env()
    without = MetaWorld3DEnvConfig(**SMALL, observe_rgb=False).make_single_env()
    assert "pixels" in with_rgb.observation_space.spaces and "pixels" not in without.observation_space.spaces
    for seed in (3, 11):
        a, _ = with_rgb.reset(seed=seed)
        b, _ = without.reset(seed=seed)
        for step in range(4):
            _assert_same_but_rgb(a, b, f"seed {seed} step {step}")
            assert set(b) == set(without.observation_space.spaces)
            for key, space in without.observation_space.spaces.items():
                assert b[key].shape == space.shape, key
            a, ra, *_ = with_rgb.step(ACTIONS[step % 2])
            b, rb, *_ = without.step(ACTIONS[step % 2])
            assert ra == rb


def test_config_features_drop_the_images_only():
    on, off = MetaWorld3DEnvConfig(**SMALL), MetaWorld3DEnvConfig(**SMALL, observe_rgb=False)
    assert set(on.features) - set(off.features) == {"pixels/corner2"} and set(off.features) < set(on.features)
    assert set(on.features_map) - set(off.features_map) == {"pixels/corner2"}
    assert off.gym_kwargs["observe_rgb"] is False and on.gym_kwargs["observe_rgb"] is True
    assert set(env_to_policy_features(on)) - set(env_to_policy_features(off)) == {rgb_key("corner2")}
    aloha = Aloha3DEnvConfig(observe_rgb=False)
    assert "pixels/top" not in aloha.features and "depth/top" in aloha.features


def test_aloha_observations_without_rgb_equal_those_with_it():
    """ALOHA renders without multisampling, so depth shares the RGB pass's context: it must not care."""
    kw = dict(image_height=48, image_width=64, num_points=128)
    with_rgb = Aloha3DEnvConfig(**kw).make_single_env()
    without = Aloha3DEnvConfig(**kw, observe_rgb=False).make_single_env()
    a, _ = with_rgb.reset(seed=4)
    b, _ = without.reset(seed=4)
    action = a["agent_pos"].astype(np.float32) + 0.05
    for step in range(2):
        _assert_same_but_rgb(a, b, f"step {step}")
        a, *_ = with_rgb.step(action)
        b, *_ = without.step(action)
    assert "pixels" not in without.observation_space.spaces


def test_depth_preview_hand_computed():
    depth = np.array([[0.0, 1.0], [4.0, 2.0]], np.float32)
    out = depth_preview(depth[..., None])
    assert out.dtype == np.uint8 and out.shape == (2, 2, 3)
    # linear in 1 / depth: 2 m is (1/2 - 1/4) / (1 - 1/4) = 1/3 of the way from far to near: 40 + 71.7
    expected = np.array([[0, 255], [40, 112]], np.uint8)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], expected)
    np.testing.assert_array_equal(depth_preview(np.zeros((3, 4), np.float32)), np.zeros((3, 4, 3), np.uint8))
    np.testing.assert_array_equal(
        depth_preview(np.full((2, 2), 0.7, np.float32))[..., 0], np.full((2, 2), 255)
    )
    with pytest.raises(
        ValueError, match=r"expected an \(H, W\) or \(H, W, 1\) depth map, got shape \(2, 2, 3\)"
    ):
        depth_preview(np.zeros((2, 2, 3)))


def test_render_without_rgb_shows_the_observed_depth_without_a_render_pass(monkeypatch):
    env = MetaWorld3DEnvConfig(**SMALL, observe_rgb=False).make_single_env()
    obs, _ = env.reset(seed=5)
    obs, *_ = env.step(ACTIONS[0])
    passes = []
    original = CameraRig.render
    monkeypatch.setattr(
        CameraRig, "render", lambda self, *a, **kw: passes.append(kw) or original(self, *a, **kw)
    )
    frame = env.render()
    assert passes == [] and env._viz_rig is None
    assert frame.dtype == np.uint8 and frame.shape == (64, 64, 3)
    np.testing.assert_array_equal(frame, depth_preview(obs["depth.corner2"]))
    assert frame.max() == 255 and (frame[..., 0] == frame[..., 2]).all()

    drawn = MetaWorld3DEnvConfig(
        **SMALL, observe_rgb=False, video_frames="render", visualization_height=48, visualization_width=40
    ).make_single_env()
    drawn.reset(seed=5)
    passes.clear()
    frame = drawn.render()  # the old separate RGB pass at the visualization size
    assert len(passes) == 1 and passes[0] == {"depth": False}
    assert frame.dtype == np.uint8 and frame.shape == (48, 40, 3)
    assert not (frame[..., 0] == frame[..., 2]).all()  # colour, not the grey depth preview


def _tiny_3dfdp(env_cfg: MetaWorld3DEnvConfig):
    """A small 3dfdp (as tests/policies/test_flow_diffusion.py builds one) on the features an env gives."""
    from lerobot_flowpolicies.policies.flow_diffusion.modeling_flow_diffusion import FlowDiffusion3DPolicy
    from lerobot_flowpolicies.policies.flow_diffusion.processor_flow_diffusion import (
        make_3dfdp_pre_post_processors,
    )

    features = env_to_policy_features(env_cfg)
    cfg = small_config(  # tests/policies/test_flow_diffusion.py's tiny 3dfdp on this env's features
        input_features={
            **{k: v for k, v in features.items() if v.type is not FeatureType.ACTION},
            FLOW_QUERY_POINTS: PolicyFeature(FeatureType.STATE, (10, 3)),
        },
        output_features={"action": features["action"]},
        num_query_points=10,
        n_action_steps=4,
    )
    assert cfg.use_point_cloud_rgb is False  # the paper's default: xyz only
    torch.manual_seed(0)
    policy = FlowDiffusion3DPolicy(cfg)
    policy.eval()
    stats = {
        OBS_STATE: {"min": torch.full((4,), -1.0), "max": torch.full((4,), 1.0)},
        "action": {"min": torch.full((4,), -1.0), "max": torch.full((4,), 1.0)},
    }
    pre, post = make_3dfdp_pre_post_processors(cfg, stats)
    return policy, pre, post


def _rollout(env_cfg, policy, pre, post, seed: int, steps: int):
    """LeRobot's rollout path (lerobot_eval.rollout): vector env -> preprocess_observation -> env processor
    -> policy preprocessor -> select_action; returns the policy-side batches and the actions."""
    envs = env_cfg.create_envs(n_envs=1)
    vec = envs["drawer-open-v3"][0]
    env_pre, env_post = env_cfg.get_env_processors()
    policy.reset()
    torch.manual_seed(123)
    observation, _ = vec.reset(seed=[seed])
    batches, actions = [], []
    for _ in range(steps):
        batch = preprocess_observation(observation)
        batch["task"] = list(vec.call("task_description"))
        batch = pre(env_pre(batch))
        with torch.inference_mode():
            action = post(policy.select_action(batch))
        action = env_post({"action": action})["action"].numpy()
        batches.append(batch)
        actions.append(action)
        observation, *_ = vec.step(action)
    vec.close()
    return batches, actions


def test_tiny_3dfdp_acts_the_same_on_both_observation_streams():
    on, off = MetaWorld3DEnvConfig(**SMALL), MetaWorld3DEnvConfig(**SMALL, observe_rgb=False)
    policy, pre, post = _tiny_3dfdp(on)
    a_batches, a_actions = _rollout(on, policy, pre, post, seed=7, steps=6)
    b_batches, b_actions = _rollout(off, policy, pre, post, seed=7, steps=6)
    for t, (a, b) in enumerate(zip(a_batches, b_batches, strict=True)):
        assert set(a) - set(b) == {rgb_key("corner2")} and set(b) <= set(a), t
        for key, value in b.items():
            if key == "observation.point_cloud":
                assert torch.equal(value[..., :3], a[key][..., :3]) and not value[..., 3:].any(), t
            elif isinstance(value, torch.Tensor):
                assert torch.equal(value, a[key]), (t, key)
            else:
                assert value == a[key], (t, key)
    for t, (a, b) in enumerate(zip(a_actions, b_actions, strict=True)):
        assert a.tobytes() == b.tobytes(), f"step {t}: {a} vs {b}"
    assert len({a.tobytes() for a in a_actions}) > 1  # the policy really acted (not a constant)
