"""3D FlowMatch Actor (`--policy.type=3dfa`): hand-checked mechanisms, round trips, bad inputs, end to end."""

from __future__ import annotations

import json
import math

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

import lerobot_flowpolicies  # noqa: F401  (registers 3dfa)
from lerobot_flowpolicies.integration import keys
from lerobot_flowpolicies.nn.rotary3d import RotaryMultiheadAttention, RotaryPositionEncoding3D
from lerobot_flowpolicies.policies.flowmatch_actor.action_filters import ChunkEnsembler, smooth_positions
from lerobot_flowpolicies.policies.flowmatch_actor.configuration_flowmatch_actor import (
    FlowMatchActor3DConfig,
    FlowMatchActorInputError,
)
from lerobot_flowpolicies.policies.flowmatch_actor.modeling_flowmatch_actor import (
    FlowMatchActor3DPolicy,
    density_biased_sampling,
    depth_to_feature_grid,
    euler_step,
    integrate_delta_positions,
    positions_to_step_deltas,
    rectified_flow_interpolate,
)
from lerobot_flowpolicies.spatial import geometry
from tests.conftest import optimizer_step

torch.set_num_threads(1)
H = 32  # synthetic image size: a 4x4 token grid per camera at stride 8


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def make_features(cams, ee_dim, h=H, calibration=True):
    f = {}
    for c in cams:
        f[keys.rgb_key(c)] = PolicyFeature(FeatureType.VISUAL, (3, h, h))
        f[keys.depth_key(c)] = PolicyFeature(FeatureType.VISUAL, (1, h, h))
        if calibration:
            f[keys.intrinsics_key(c)] = PolicyFeature(FeatureType.STATE, (3, 3))
            f[keys.extrinsics_key(c)] = PolicyFeature(FeatureType.STATE, (4, 4))
    f[keys.OBS_EE_POSE] = PolicyFeature(FeatureType.STATE, (ee_dim,))
    f[keys.OBS_STATE] = PolicyFeature(FeatureType.STATE, (4,))
    f[keys.OBS_POINT_CLOUD] = PolicyFeature(FeatureType.STATE, (64, 6))
    return f


def small_config(cams=("front",), ee_dim=8, action_dim=4, calibration=True, **kw):
    defaults = dict(
        backbone="resnet18",
        backbone_num_stages=2,
        use_group_norm=True,
        embedding_dim=24,
        num_attn_heads=4,
        num_cross_attn_layers=1,
        num_self_attn_layers=1,
        num_head_attn_layers=1,
        num_proprio_attn_layers=1,
        horizon=4,
        n_action_steps=2,
        dropout=0.0,
        device="cpu",
    )
    defaults.update(kw)
    cfg = FlowMatchActor3DConfig(**defaults)
    cfg.input_features = make_features(cams, ee_dim, calibration=calibration)
    cfg.output_features = {keys.ACTION: PolicyFeature(FeatureType.ACTION, (action_dim,))}
    return cfg


def action_stats(action_dim):
    return {keys.ACTION: {"min": -torch.ones(action_dim), "max": torch.ones(action_dim)}}


def camera_k(h=H):
    return torch.tensor([[float(h), 0, h / 2], [0, float(h), h / 2], [0, 0, 1.0]])


def synthetic_batch(cams, b=2, nhist=3, horizon=4, ee_dim=8, action_dim=4, calibration=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    batch = {}
    for i, c in enumerate(cams):
        batch[keys.rgb_key(c)] = torch.rand(b, nhist, 3, H, H, generator=g)
        batch[keys.depth_key(c)] = 0.5 + torch.rand(b, nhist, 1, H, H, generator=g)
        if calibration:
            ext = torch.eye(4)
            ext[0, 3] = 0.1 * i
            batch[keys.intrinsics_key(c)] = camera_k().expand(b, nhist, 3, 3).clone()
            batch[keys.extrinsics_key(c)] = ext.expand(b, nhist, 4, 4).clone()
    ee = torch.rand(b, nhist, ee_dim, generator=g)
    for arm in range(ee_dim // 8):  # unit quaternions
        ee[..., arm * 8 + 3 : arm * 8 + 7] = torch.nn.functional.normalize(
            ee[..., arm * 8 + 3 : arm * 8 + 7], dim=-1
        )
    batch[keys.OBS_EE_POSE] = ee
    action = torch.rand(b, horizon, action_dim, generator=g) * 2 - 1
    if action_dim % 8 == 0 and action_dim != 4:
        for arm in range(action_dim // 8):
            q = action[..., arm * 8 + 3 : arm * 8 + 7]
            q = torch.nn.functional.normalize(q, dim=-1)
            action[..., arm * 8 + 3 : arm * 8 + 7] = torch.where(
                q[..., :1] < 0, -q, q
            )  # w >= 0 (the double cover)
            action[..., arm * 8 + 7] = action[..., arm * 8 + 7].abs()
    batch[keys.ACTION] = action
    batch["action_is_pad"] = torch.zeros(b, horizon, dtype=torch.bool)
    return batch


# ---------------------------------------------------------------------------------------------
# 3D rotary encoding
# ---------------------------------------------------------------------------------------------
def test_rotary_hand_check_single_pair_per_axis():
    """6 channels, 1 head: one pair per axis at frequency 1, so <R(a) e0, R(b) e0> = cos(a - b)."""
    rope = RotaryPositionEncoding3D(6, 1)
    q = torch.zeros(1, 1, 6)
    q[..., 0] = 1.0
    a, b = 0.3, 1.1
    rq = rope.rotate(q, rope(torch.tensor([[[a, 0.0, 0.0]]])))
    rk = rope.rotate(q, rope(torch.tensor([[[b, 0.0, 0.0]]])))
    assert torch.allclose(rq[0, 0, :2], torch.tensor([math.cos(a), math.sin(a)]), atol=1e-6)
    assert math.isclose(float((rq * rk).sum()), math.cos(a - b), abs_tol=1e-6)
    # y only moves the second pair, z the third
    ry = rope.rotate(torch.tensor([[[0, 0, 1.0, 0, 0, 0]]]), rope(torch.tensor([[[5.0, 0.5, -2.0]]])))
    assert torch.allclose(ry[0, 0], torch.tensor([0, 0, math.cos(0.5), math.sin(0.5), 0, 0]), atol=1e-6)


@pytest.mark.parametrize("d_model,heads", [(120, 8), (24, 4), (30, 3)])
def test_rotary_attention_scores_invariant_to_common_translation(d_model, heads):
    torch.manual_seed(0)
    attn = RotaryMultiheadAttention(d_model, heads)
    rope = RotaryPositionEncoding3D(d_model, heads)
    x, y = torch.randn(2, 5, d_model), torch.randn(2, 7, d_model)
    px, py = torch.rand(2, 5, 3), torch.rand(2, 7, 3)
    shift = torch.tensor([0.7, -1.3, 2.1])
    s0 = attn(x, y, y, rope, rope(px), rope(py), return_scores=True)
    s1 = attn(x, y, y, rope, rope(px + shift), rope(py + shift), return_scores=True)
    assert torch.allclose(s0, s1, atol=1e-4), float((s0 - s1).abs().max())
    # ... but not to moving one side only: the encoding is really used
    s2 = attn(x, y, y, rope, rope(px + shift), rope(py), return_scores=True)
    assert (s0 - s2).abs().max() > 1e-2


def test_rotary_code_hand_built_for_an_odd_head_dim():
    """Head dim 5 (2 pairs + 1 unrotated channel), 2 heads: 4 pairs over x, y, z as (1, 1, 2) with
    per-axis frequencies 1 (x, y) and 1, 1/sqrt(base) (z), each laid out inside its head."""
    rope = RotaryPositionEncoding3D(10, 2, base=100.0)
    cos, sin = rope(torch.tensor([[[0.5, 2.0, -1.0]]]))
    ang = [0.5, 0.5, 2.0, 2.0, 0.0, -1.0, -1.0, -0.1, -0.1, 0.0]  # z's second pair: -1 * 100^(-1/2)
    sign = [-1, 1, -1, 1, 0, -1, 1, -1, 1, 0]
    assert torch.allclose(cos[0, 0], torch.cos(torch.tensor(ang)), atol=1e-6)
    assert torch.allclose(sin[0, 0], torch.tensor(sign) * torch.sin(torch.tensor(ang)), atol=1e-6)


def test_rotary_max_frequency_scales_every_angle():
    """max_frequency 30: the same layout as above, every angle 30x (1 cm on x turns the top pair 0.3 rad)."""
    rope = RotaryPositionEncoding3D(10, 2, base=100.0, max_frequency=30.0)
    cos, sin = rope(torch.tensor([[[0.01, 2.0, -1.0]]]))
    ang = 30.0 * torch.tensor([0.01, 0.01, 2.0, 2.0, 0.0, -1.0, -1.0, -0.1, -0.1, 0.0])
    sign = torch.tensor([-1.0, 1, -1, 1, 0, -1, 1, -1, 1, 0])
    assert torch.allclose(cos[0, 0], torch.cos(ang), atol=1e-5)
    assert torch.allclose(sin[0, 0], sign * torch.sin(ang), atol=1e-5)
    # the code itself turns the top x pair by 0.3 rad for 1 cm
    assert math.isclose(math.atan2(float(sin[0, 0, 1]), float(cos[0, 0, 1])), 0.3, abs_tol=1e-5)
    with pytest.raises(ValueError, match="max_frequency must be > 0 radians per metre, got 0"):
        RotaryPositionEncoding3D(10, 2, max_frequency=0)


def test_self_attention_stack_with_num_outputs_equals_slicing_the_full_output():
    """The heads keep only the trajectory tokens: skipping the rest in the last layer changes nothing."""
    from lerobot_flowpolicies.nn.rotary3d import RotaryTransformer

    torch.manual_seed(0)
    stack = RotaryTransformer(2, 24, 4, 24, dropout=0.0, use_adaln=True, is_self=True).eval()
    for layer in stack.layers:  # AdaLN starts as the identity; make it matter
        for adaln in (layer.attn_adaln, layer.ffn_adaln):
            torch.nn.init.normal_(adaln.modulation[-1].weight, std=0.2)
    rope = RotaryPositionEncoding3D(24, 4)
    x, cond, code = torch.randn(2, 9, 24), torch.randn(2, 24), rope(torch.randn(2, 9, 3))
    pad = torch.zeros(2, 9, dtype=torch.bool)
    pad[1, 6:] = True
    full = stack(x, rope, code, padding_mask=pad, cond=cond)
    kept = stack(x, rope, code, padding_mask=pad, cond=cond, num_outputs=4)
    assert kept.shape == (2, 4, 24)
    assert torch.allclose(kept, full[:, :4], atol=1e-6)
    # the dropped tokens still act as keys: changing one changes the kept outputs
    x2 = x.clone()
    x2[:, 5] += 1.0
    assert (stack(x2, rope, code, padding_mask=pad, cond=cond, num_outputs=4) - kept).abs().max() > 1e-3
    cross = RotaryTransformer(1, 24, 4, 24, is_self=False)
    with pytest.raises(ValueError, match="num_outputs is for self-attention"):
        cross(x, rope, code, x, code, num_outputs=4)


# ---------------------------------------------------------------------------------------------
# scene tokens
# ---------------------------------------------------------------------------------------------
def test_density_sampling_picks_isolated_tokens():
    cluster = torch.tensor(
        [
            [0.0, 0.0],
            [0.1, 0.0],
            [0.0, 0.1],
            [0.1, 0.1],
            [0.05, 0.05],
            [0.05, 0.0],
            [0.0, 0.05],
            [0.1, 0.05],
            [0.05, 0.1],
            [0.02, 0.02],
        ]
    )
    isolated = torch.tensor([[5.0, 5.0], [-4.0, 3.0]])
    feats = torch.cat([cluster[:4], isolated[:1], cluster[4:], isolated[1:]])[None]  # isolated at 4 and 11
    idx, mask = density_biased_sampling(feats, 2, k=3)
    assert sorted(idx[0].tolist()) == [4, 11] and mask.all()
    # an invalid token is never picked, however isolated
    valid = torch.ones(1, 12, dtype=torch.bool)
    valid[0, 11] = False
    idx, mask = density_biased_sampling(feats, 2, valid, k=3)
    assert 11 not in idx[0].tolist() and 4 in idx[0].tolist() and mask.all()


def test_depth_pooled_to_feature_grid_lifts_to_the_patch_centre():
    """A fronto-parallel plane at 2 m: each token lands where its patch centre's ray meets the plane."""
    k = camera_k(16)[None]
    depth = torch.full((1, 1, 16, 16), 2.0)
    grid, kg = depth_to_feature_grid(depth, k, (2, 2))
    assert torch.allclose(grid, torch.full((1, 1, 2, 2), 2.0))
    pts, ok = geometry.depth_to_world_points(grid[:, 0], kg, torch.eye(4)[None])
    # top-left patch covers pixels 0..7, centre u = 3.5: x = (3.5 - 8) / 16 * 2
    assert ok.all()
    assert torch.allclose(pts[0, 0], torch.tensor([(3.5 - 8) / 16 * 2, (3.5 - 8) / 16 * 2, 2.0]), atol=1e-5)
    # holes (0) are ignored by the pooling; an all-hole cell is invalid
    depth[..., :8, :8] = 0.0
    depth[..., 8, 8] = 0.0
    grid, _ = depth_to_feature_grid(depth, k, (2, 2))
    assert grid[0, 0, 0, 0] == 0 and torch.isclose(grid[0, 0, 1, 1], torch.tensor(2.0))


def test_zoom_augmentation_moves_the_tokens_in_training_only_and_keeps_them_on_the_scene():
    """A fronto-parallel plane at 2 m seen zoomed 1.25x: the tokens are where a 1.25x longer lens puts them."""
    batch = synthetic_batch(("front",), b=1)
    batch[keys.depth_key("front")] = torch.full_like(batch[keys.depth_key("front")], 2.0)
    policy = FlowMatchActor3DPolicy(small_config(augment_zoom_range=[1.25, 1.25], augment_prob=1.0))
    plain = FlowMatchActor3DPolicy(small_config(augment_zoom_range=None))
    plain.load_state_dict(policy.state_dict())
    model = policy.model
    # 32 px, K fx 32, cx 16, centre 15.5: fx' = 40, cx' = 1.25 * 0.5 + 15.5 = 16.125; the 4x4 cells centre
    # on pixels 3.5, 11.5, 19.5, 27.5
    centres = torch.tensor([3.5, 11.5, 19.5, 27.5])
    model.train()
    tokens, points, valid = model.encode_scene(batch)
    assert valid.all()
    torch.testing.assert_close(points[0, :4, 0], (centres - 16.125) / 40 * 2)
    torch.testing.assert_close(points[0, ::4, 1], (centres - 16.125) / 40 * 2)
    model.eval()
    eval_tokens, eval_points, _ = model.encode_scene(batch)
    torch.testing.assert_close(eval_points[0, :4, 0], (centres - 16) / 32 * 2)
    plain.model.train()
    plain_tokens, plain_points, _ = plain.model.encode_scene(batch)
    torch.testing.assert_close((plain_tokens, plain_points), (eval_tokens, eval_points))
    assert not torch.allclose(tokens, eval_tokens)  # the RGB is zoomed too


# ---------------------------------------------------------------------------------------------
# actions
# ---------------------------------------------------------------------------------------------
def test_delta_integration_hand_computed():
    start = torch.tensor([[1.0, 2.0, 3.0]])
    deltas = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, -1.0]]])
    expected = torch.tensor([[[1.01, 2.0, 3.0], [1.01, 2.01, 3.0], [1.02, 2.02, 2.99]]])
    assert torch.allclose(integrate_delta_positions(start, deltas, 0.01), expected, atol=1e-6)


def test_delta_mode_tokens_sit_where_the_deltas_lead():
    policy = FlowMatchActor3DPolicy(small_config(), dataset_stats=action_stats(4))
    model = policy.model
    assert model.mode == "delta_xyz" and not model.use_rotation
    action = torch.tensor([[[1.0, 0.0, 0.0, -1.0], [0.0, 1.0, 0.0, 1.0]]])
    traj, grip = model.actions_to_trajectory(action)
    assert torch.allclose(grip[0, :, 0, 0], torch.tensor([0.0, 1.0]))  # effort -1/1 -> BCE targets 0/1
    ee_now = torch.tensor([[[0.1, 0.6, 0.2]]])
    pos = model.token_positions(traj, ee_now)
    assert torch.allclose(pos[0, :, 0], torch.tensor([[0.11, 0.6, 0.2], [0.11, 0.61, 0.2]]), atol=1e-6)


def test_ee_quat_actions_round_trip_through_the_internal_trajectory():
    cfg = small_config(cams=("front", "wrist"), ee_dim=16, action_dim=16)
    stats = {
        keys.ACTION: {
            "min": torch.tensor([-0.5, -0.5, 0.0, -1, -1, -1, -1, 0] * 2),
            "max": torch.tensor([0.5, 0.5, 0.6, 1, 1, 1, 1, 1.0] * 2),
        }
    }
    model = FlowMatchActor3DPolicy(cfg, dataset_stats=stats).model
    assert model.mode == "ee_quat" and model.num_arms == 2
    assert torch.allclose(model.pos_min, torch.tensor([-0.54, -0.54, -0.04]))  # 4 cm workspace margin
    action = synthetic_batch(("front",), ee_dim=16, action_dim=16)[keys.ACTION]
    action[..., 7] = action[..., 15] = 0.25
    for arm in range(2):  # inside the demonstrated box
        action[..., arm * 8 : arm * 8 + 2] *= 0.5
        action[..., arm * 8 + 2] = action[..., arm * 8 + 2].abs() * 0.6
    action[..., 0], action[..., 10] = -0.54, 0.64  # arm 0 x at the low bound, arm 1 z at the high bound
    traj, grip = model.actions_to_trajectory(action)
    assert traj.shape == (2, 4, 2, 9)
    assert torch.allclose(traj[..., 0, 0], torch.tensor(-1.0)) and torch.allclose(
        traj[..., 1, 2], torch.tensor(1.0)
    )
    back = model.trajectory_to_actions(traj, torch.logit(grip))
    assert torch.allclose(back, action, atol=1e-5)
    # sampled positions beyond the box (+ margin) are clamped to it
    traj[0, 0, 0, 0] = 3.0
    assert torch.isclose(model.trajectory_to_actions(traj, torch.logit(grip))[0, 0, 0], model.pos_max[0])


def test_relative_positions_are_offsets_from_the_end_effector_in_a_fixed_box():
    cfg = small_config(ee_dim=16, action_dim=16, relative_positions=True, relative_position_range=0.2)
    model = FlowMatchActor3DPolicy(cfg, dataset_stats=action_stats(16)).model
    assert torch.allclose(model.pos_min, torch.full((3,), -0.2)) and torch.allclose(
        model.pos_max, torch.full((3,), 0.2)
    )
    action = synthetic_batch(("front",), ee_dim=16, action_dim=16)[keys.ACTION]
    ee_now = torch.tensor([[[0.1, 0.5, 0.2], [-0.1, 0.5, 0.3]], [[0.0, 0.0, 0.0], [0.3, 0.2, 0.1]]])
    for arm in range(2):  # within 15 cm of the gripper
        action[..., arm * 8 : arm * 8 + 3] = ee_now[:, None, arm] + 0.15 * action[..., arm * 8 : arm * 8 + 3]
    action[0, 1, 0:3] = torch.tensor([0.2, 0.4, 0.25])  # arm 0 is 10 cm, -10 cm, 5 cm from its gripper
    action[..., 10] = ee_now[:, None, 1, 2] + 0.3  # arm 1 goes 30 cm up: beyond the 20 cm box
    traj, grip = model.actions_to_trajectory(action, ee_now)
    assert torch.allclose(traj[0, 1, 0, :3], torch.tensor([0.5, -0.5, 0.25]), atol=1e-5)
    # tokens sit at the world points; outputs go back to them, offsets clamped to the box
    assert torch.allclose(
        model.token_positions(traj, ee_now)[0, 1, 0], torch.tensor([0.2, 0.4, 0.25]), atol=1e-6
    )
    back = model.trajectory_to_actions(traj, torch.logit(grip), ee_now)
    assert torch.allclose(back[..., 10], ee_now[:, None, 1, 2] + 0.2, atol=1e-5)
    keep = [i for i in range(16) if i != 10]
    assert torch.allclose(back[..., keep], action[..., keep], atol=1e-5)
    with pytest.raises(ValueError, match="needs the current end-effector position"):
        model.actions_to_trajectory(action)


def test_step_deltas_and_their_cumulative_sum_hand_computed():
    start = torch.tensor([[0.1, 0.2, 0.3]])
    positions = torch.tensor([[[0.11, 0.2, 0.3], [0.13, 0.19, 0.3], [0.13, 0.19, 0.32]]])
    deltas = positions_to_step_deltas(positions, start)
    assert torch.allclose(
        deltas, torch.tensor([[[0.01, 0.0, 0.0], [0.02, -0.01, 0.0], [0.0, 0.0, 0.02]]]), atol=1e-6
    )
    assert torch.allclose(integrate_delta_positions(start, deltas, 1.0), positions, atol=1e-6)
    # per arm: (B, T, arms, 3) with a start per arm
    pos2 = torch.stack([positions, positions + 1.0], dim=2)
    start2 = torch.stack([start, start + 1.0], dim=1)
    assert torch.allclose(
        positions_to_step_deltas(pos2, start2), torch.stack([deltas, deltas], dim=2), atol=1e-6
    )


def test_relative_deltas_are_the_authors_per_step_deltas_integrated_from_the_end_effector():
    cfg = small_config(
        ee_dim=16,
        action_dim=16,
        relative_positions=True,
        relative_position_mode="deltas",
        relative_delta_range=0.02,
    )
    model = FlowMatchActor3DPolicy(cfg, dataset_stats=action_stats(16)).model
    assert torch.allclose(model.pos_min, torch.full((3,), -0.02)) and torch.allclose(
        model.pos_max, torch.full((3,), 0.02)
    )
    ee_now = torch.tensor([[[0.1, 0.5, 0.2], [-0.1, 0.5, 0.3]]])
    action = synthetic_batch(("front",), b=1, ee_dim=16, action_dim=16)[keys.ACTION]  # (1, 4, 16)
    steps = torch.tensor([[0.01, 0.0, -0.005], [0.01, 0.002, 0.0], [0.0, 0.0, 0.0], [-0.02, 0.01, 0.004]])
    for arm in range(2):  # arm 1 moves the same way, mirrored in x
        sign = torch.tensor([1.0 if arm == 0 else -1.0, 1.0, 1.0])
        action[0, :, arm * 8 : arm * 8 + 3] = ee_now[0, arm] + torch.cumsum(steps * sign, dim=0)
    traj, grip = model.actions_to_trajectory(action, ee_now)
    # what is denoised: each step's delta over the 2 cm box (0.01 m -> 0.5)
    expected = torch.tensor([[0.5, 0.0, -0.25], [0.5, 0.1, 0.0], [0.0, 0.0, 0.0], [-1.0, 0.5, 0.2]])
    assert torch.allclose(traj[0, :, 0, :3], expected, atol=1e-5)
    assert torch.allclose(traj[0, :, 1, :3], expected * torch.tensor([-1.0, 1.0, 1.0]), atol=1e-5)
    # tokens sit at the world points the cumulative sum reaches, and the actions come back exactly
    assert torch.allclose(model.token_positions(traj, ee_now)[0, :, 0], action[0, :, :3], atol=1e-6)
    back = model.trajectory_to_actions(traj, torch.logit(grip), ee_now)
    assert torch.allclose(back, action, atol=1e-5)
    # a sampled step beyond the box is clamped to it; the later steps keep their own deltas
    traj[0, 1, 0, 0] = 3.0  # +0.06 m asked, +0.02 m executed
    clamped = model.trajectory_to_actions(traj, torch.logit(grip), ee_now)
    shift = torch.tensor([0.0, 0.01, 0.01, 0.01])  # 0.02 m instead of 0.01 m from step 1 on
    assert torch.allclose(clamped[0, :, 0], action[0, :, 0] + shift, atol=1e-5)
    assert torch.allclose(clamped[0, :, 8:], back[0, :, 8:], atol=1e-6)  # the other arm is untouched
    with pytest.raises(ValueError, match="needs the current end-effector position"):
        model.actions_to_trajectory(action)


@pytest.mark.parametrize("relative", [None, "offsets", "deltas"])
def test_relative_positions_make_the_actions_move_with_the_scene(relative):
    """Shifting cameras, end-effectors and demonstrations by one vector: with relative positions (either
    mode) the sampled chunk shifts by exactly that vector (3D relative attention sees the same geometry);
    in world coordinates it does not."""
    cfg = small_config(
        ee_dim=16,
        action_dim=16,
        relative_positions=relative is not None,
        relative_position_mode=relative or "offsets",
    )
    policy = FlowMatchActor3DPolicy(cfg, dataset_stats=action_stats(16))
    batch = synthetic_batch(("front",), ee_dim=16, action_dim=16)
    policy.forward(batch)[0].backward()
    torch.optim.SGD(policy.parameters(), lr=0.1).step()  # AdaLN starts as identity: make the poses matter
    policy.eval()
    shift = torch.tensor([0.05, -0.03, 0.02])
    moved = dict(batch)
    moved[keys.extrinsics_key("front")] = batch[keys.extrinsics_key("front")].clone()
    moved[keys.extrinsics_key("front")][..., :3, 3] += shift
    moved[keys.OBS_EE_POSE] = batch[keys.OBS_EE_POSE].clone()
    for arm in range(2):
        moved[keys.OBS_EE_POSE][..., arm * 8 : arm * 8 + 3] += shift
    noise = torch.randn(2, cfg.horizon, 2, 9)
    before = policy.predict_action_chunk(batch, noise=noise)
    after = policy.predict_action_chunk(moved, noise=noise)
    expected = before.clone()
    for arm in range(2):
        expected[..., arm * 8 : arm * 8 + 3] += shift
    assert torch.allclose(after, expected, atol=1e-4) == (relative is not None)


# ---------------------------------------------------------------------------------------------
# language (use_language)
# ---------------------------------------------------------------------------------------------
def test_instruction_tokens_are_hashed_words_hand_computed():
    from lerobot_flowpolicies.policies.flowmatch_actor.language import (
        instruction_words,
        tokenize_instructions,
    )

    assert instruction_words("Open the drawer!") == ["open", "the", "drawer"]
    # vocab 10: ids 2 + crc32(word) % 8; crc32("open") = 2758837156, "the" = 1011183078, "drawer" = 3574611457
    ids, pad = tokenize_instructions(
        ["Open the drawer!", "", "press the button"], vocab_size=10, max_tokens=3
    )
    assert ids.tolist() == [
        [1, 6, 8],
        [1, 0, 0],
        [1, 7, 8],
    ]  # start token, words; cut at 3; "" is the start only
    assert pad.tolist() == [[False, False, False], [False, True, True], [False, False, False]]


def _language_policy(**kw):
    torch.manual_seed(0)
    cfg = small_config(use_language=True, num_text_layers=1, num_vis_instr_attn_layers=1, **kw)
    return FlowMatchActor3DPolicy(cfg, dataset_stats=action_stats(4))


def test_language_conditioning_separates_tasks_and_trains_its_encoder():
    policy = _language_policy()
    batch = synthetic_batch(("front",))
    batch["task"] = ["Open the drawer", "Press the button"]
    loss, _ = policy.forward(batch)
    loss.backward()
    for module in (
        policy.model.instruction_encoder,
        policy.model.scene_language_attn,
        policy.model.traj_language_attn,
    ):
        assert all(
            p.grad is not None and p.grad.abs().sum() > 0
            for n, p in module.named_parameters()
            if "position" not in n
        ), type(module).__name__
    policy.eval()
    noise = torch.randn(2, 4, 1, 3)
    same = dict(batch, task=["Open the drawer", "Open the drawer"])
    other = dict(batch, task=["Press the button", "Press the button"])
    a, b = policy.predict_action_chunk(same, noise=noise), policy.predict_action_chunk(other, noise=noise)
    assert not torch.allclose(a, b, atol=1e-4)  # the instruction changes the chunk
    torch.testing.assert_close(
        policy.predict_action_chunk(same, noise=noise), a
    )  # and the same one gives the same
    # one string for the whole batch (an unbatched frame) is the same as repeating it
    torch.testing.assert_close(
        policy.predict_action_chunk(dict(batch, task="Open the drawer"), noise=noise), a
    )
    no_task = {k: v for k, v in batch.items() if k != "task"}
    with pytest.raises(ValueError, match="use_language=true needs the instruction under 'task'"):
        policy.predict_action_chunk(no_task, noise=noise)
    with pytest.raises(ValueError, match=r"'task': expected 2 strings, got \['a', 'b', 'c'\]"):
        policy.predict_action_chunk(dict(batch, task=["a", "b", "c"]), noise=noise)


def test_language_policy_save_load_round_trip(tmp_path):
    policy = _language_policy()
    batch = dict(synthetic_batch(("front",)), task=["Open the drawer", "Press the button"])
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for _ in range(2):
        optimizer_step(policy, batch, opt)
    policy.eval()
    policy.save_pretrained(tmp_path)
    loaded = FlowMatchActor3DPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config.use_language and loaded.config.text_vocab_size == 4096
    noise = torch.randn(2, 4, 1, 3)
    assert torch.equal(
        policy.predict_action_chunk(batch, noise=noise), loaded.predict_action_chunk(batch, noise=noise)
    )
    # select_action reads the task each step too (lerobot-eval puts the env's description there)
    obs = {k: v[:, -1] for k, v in batch.items() if k.startswith("observation.")}
    torch.manual_seed(5)
    a = policy.select_action(dict(obs, task=batch["task"]))
    torch.manual_seed(5)
    assert torch.equal(a, loaded.select_action(dict(obs, task=batch["task"])))


def test_without_language_the_model_has_no_text_modules():
    policy = FlowMatchActor3DPolicy(small_config(), dataset_stats=action_stats(4))
    assert not any("language" in n or "instruction" in n for n, _ in policy.named_parameters())
    with pytest.raises(ValueError, match="text_vocab_size must be >= 3"):
        FlowMatchActor3DConfig(use_language=True, text_vocab_size=2)


# ---------------------------------------------------------------------------------------------
# rectified flow
# ---------------------------------------------------------------------------------------------
def test_rectified_flow_target_and_euler_step():
    x, eps = torch.tensor([[1.0, -2.0]]), torch.tensor([[3.0, 0.0]])
    z, target = rectified_flow_interpolate(x, eps, torch.tensor([0.25]))
    assert torch.allclose(z, torch.tensor([[1.5, -1.5]]))
    assert torch.allclose(target, torch.tensor([[2.0, 2.0]]))
    assert torch.allclose(euler_step(torch.tensor([1.0]), torch.tensor([2.0]), 1.0, 0.8), torch.tensor([0.6]))
    # the straight-line field v = eps - x: 5 Euler steps from z_1 = eps land exactly on x
    z = eps.clone()
    for i in range(5):
        z = euler_step(z, eps - x, 1 - i / 5, 1 - (i + 1) / 5)
    assert torch.allclose(z, x, atol=1e-6)


def test_generate_integrates_the_predicted_velocity_from_noise_to_data():
    policy = FlowMatchActor3DPolicy(small_config(), dataset_stats=action_stats(4)).eval()
    model = policy.model
    batch = synthetic_batch(("front",))
    target_traj, _ = model.actions_to_trajectory(batch[keys.ACTION])
    noise = torch.randn_like(target_traj)
    times = []

    def oracle(traj, time_value, obs):
        times.append(float(time_value[0]))
        return noise - target_traj, torch.full(traj.shape[:-1] + (1,), 20.0)

    model.denoise = oracle
    out = model.generate(batch, noise=noise)
    assert times == pytest.approx([1.0, 0.8, 0.6, 0.4, 0.2])
    expected = batch[keys.ACTION].clone()
    expected[..., 3] = 1.0  # gripper logit 20 -> the top of [-1, 1]
    assert torch.allclose(out, expected, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# whole policy
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cams,ee_dim,action_dim,noise_model",
    [
        (("front",), 8, 4, "rectified_flow"),
        (("front", "wrist"), 16, 16, "rectified_flow"),
        (("front",), 16, 20, "ddpm"),
        (("front",), 8, 4, "rectified_flow:fps"),
    ],
)
def test_forward_backward_and_inference(cams, ee_dim, action_dim, noise_model):
    sampling = "fps" if noise_model.endswith(":fps") else "density"
    noise_model = noise_model.split(":")[0]
    cfg = small_config(
        cams,
        ee_dim,
        action_dim,
        noise_model=noise_model,
        scene_sampling=sampling,
        num_inference_steps=3 if noise_model == "ddpm" else None,
    )
    policy = FlowMatchActor3DPolicy(cfg, dataset_stats=action_stats(action_dim))
    assert keys.OBS_STATE not in cfg.input_features and keys.OBS_POINT_CLOUD not in cfg.input_features
    batch = synthetic_batch(cams, ee_dim=ee_dim, action_dim=action_dim)
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss) and set(info) >= {"pos_l1", "gripper_bce"}
    assert ("rot_l1" in info) == (action_dim != 4)
    loss.backward()
    grads = {n: p.grad for n, p in policy.named_parameters() if p.requires_grad}
    for name in (
        "model.traj_encoder.weight",
        "model.position_head.2.weight",
        "model.gripper_head.2.weight",
        "model.backbone.fpn.layer_blocks.1.0.weight",
        "model.backbone.trunk.stem.0.weight",
        "model.cross_attn.layers.0.attn_adaln.modulation.1.weight",
        "model.cross_attn.layers.0.attn.k_proj.weight",
    ):
        assert grads[name] is not None and grads[name].abs().sum() > 0, name
    assert all(g is None or torch.isfinite(g).all() for g in grads.values())
    # AdaLN starts at zero (identity), so the time/proprio conditioning gets gradient from the 2nd step on
    torch.optim.SGD(policy.parameters(), lr=0.1).step()
    policy.zero_grad()
    policy.forward(batch)[0].backward()
    assert policy.model.proprio_mlp[0].weight.grad.abs().sum() > 0
    assert policy.model.proprio_queries.weight.grad.abs().sum() > 0
    policy.eval()
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (2, cfg.horizon, action_dim) and torch.isfinite(chunk).all()
    # online use: unbatched-in-time observations, one action per call, a new chunk every n_action_steps
    policy.reset()
    obs = {k: (v[:, -1] if k != keys.ACTION else v) for k, v in batch.items() if k.startswith("observation.")}
    actions = [policy.select_action(obs) for _ in range(3)]
    assert all(a.shape == (2, action_dim) for a in actions)


def test_without_history_only_the_current_pose_conditions_the_actions():
    """nhist 1 (preset 3dfa_cpu_nhist1): the dataset gives (B, 1, D) poses, select_action gets (B, D)."""
    cfg = small_config(n_obs_steps=1, n_action_steps=1)  # a new chunk at every call
    policy = FlowMatchActor3DPolicy(cfg, dataset_stats=action_stats(4))
    assert policy.model.proprio_queries.weight.shape[0] == 1  # one query per arm and history step
    batch = synthetic_batch(("front",), nhist=1)
    loss, _ = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss)
    torch.optim.SGD(policy.parameters(), lr=0.1).step()  # AdaLN starts as identity: make the pose matter
    policy.eval()
    obs = {k: v[:, -1] for k, v in batch.items() if k.startswith("observation.")}
    torch.manual_seed(0)
    first = policy.select_action(obs)
    policy.reset()
    older = dict(obs, **{keys.OBS_EE_POSE: obs[keys.OBS_EE_POSE] + 0.3})
    policy.select_action(older)  # an earlier, different pose must not leak into the next chunk
    torch.manual_seed(0)
    assert torch.equal(policy.select_action(obs), first)


@pytest.mark.parametrize("attention_dropout,expected", [(None, 0.1), (0.0, 0.0)])
def test_attention_dropout_defaults_to_dropout_and_leaves_the_residual_dropout_alone(
    attention_dropout, expected
):
    policy = FlowMatchActor3DPolicy(
        small_config(dropout=0.1, attention_dropout=attention_dropout), dataset_stats=action_stats(4)
    )
    attention = [m.dropout for m in policy.modules() if isinstance(m, RotaryMultiheadAttention)]
    residual = [m.p for m in policy.modules() if isinstance(m, torch.nn.Dropout)]
    assert len(attention) == 4 and set(attention) == {
        expected
    }  # one layer each: proprio, cross, self, position
    assert residual and set(residual) == {0.1}


def test_save_pretrained_then_from_pretrained_gives_identical_actions(tmp_path):
    cams = ("front", "wrist")
    policy = FlowMatchActor3DPolicy(
        small_config(cams, 16, 16),
        dataset_stats={
            keys.ACTION: {
                "min": torch.tensor([-0.3, 0.1, 0.0, -1, -1, -1, -1, 0] * 2),
                "max": torch.tensor([0.4, 0.9, 0.5, 1, 1, 1, 1, 1.0] * 2),
            }
        },
    )
    batch = synthetic_batch(cams, ee_dim=16, action_dim=16)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for _ in range(2):  # move the weights (and GroupNorm/AdaLN) away from their init
        optimizer_step(policy, batch, opt)
    policy.eval()
    policy.save_pretrained(tmp_path)
    loaded = FlowMatchActor3DPolicy.from_pretrained(tmp_path).eval()
    assert (
        torch.equal(loaded.model.pos_min, policy.model.pos_min) and float(loaded.model.normalizer_ready) == 1
    )
    noise = torch.randn(2, 4, 2, 9)
    a0 = policy.predict_action_chunk(batch, noise=noise)
    a1 = loaded.predict_action_chunk(batch, noise=noise)
    assert torch.equal(a0, a1)
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["type"] == "3dfa" and keys.OBS_STATE not in cfg["input_features"]


def test_ema_average_drives_inference_and_survives_save_load(tmp_path):
    policy = FlowMatchActor3DPolicy(small_config(use_ema=True), dataset_stats=action_stats(4))
    assert {id(p) for p in policy.get_optim_params()} == {id(p) for p in policy.model.parameters()}
    batch = synthetic_batch(("front",))
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    online_weights = []
    for _ in range(2):
        optimizer_step(policy, batch, opt)
        online_weights.append(policy.model.position_head[0].weight.detach().clone())
    decay = 1 - 2 ** (-2 / 3)  # the second update's (power 2/3); the first copies the weights
    torch.testing.assert_close(
        policy.ema.averaged.position_head[0].weight,
        decay * online_weights[0] + (1 - decay) * online_weights[1],
    )
    policy.eval()
    noise = torch.randn(2, 4, 1, 3)
    actions = policy.predict_action_chunk(batch, noise=noise)
    assert not torch.allclose(actions, policy.model.generate(batch, noise=noise), atol=1e-4)
    policy.save_pretrained(tmp_path)
    loaded = FlowMatchActor3DPolicy.from_pretrained(tmp_path).eval()
    assert torch.equal(loaded.predict_action_chunk(batch, noise=noise), actions)
    assert torch.equal(loaded.model.position_head[0].weight, online_weights[1])  # training resumes these


def test_cached_scene_keys_give_the_same_actions_as_recomputing_them_every_step():
    cams = ("front", "wrist")
    policy = FlowMatchActor3DPolicy(
        small_config(cams, 16, 16),
        dataset_stats={
            keys.ACTION: {
                "min": torch.tensor([-0.3, 0.1, 0.0, -1, -1, -1, -1, 0] * 2),
                "max": torch.tensor([0.4, 0.9, 0.5, 1, 1, 1, 1, 1.0] * 2),
            }
        },
    )
    batch = synthetic_batch(cams, ee_dim=16, action_dim=16)
    for p in policy.model.cross_attn.parameters():  # AdaLN starts at zero: make every projection matter
        torch.nn.init.normal_(p, std=0.2)
    policy.eval()
    noise = torch.randn(2, 4, 2, 9)
    policy.config.cache_scene_keys = True
    cached = policy.predict_action_chunk(batch, noise=noise)
    policy.config.cache_scene_keys = False
    recomputed = policy.predict_action_chunk(batch, noise=noise)
    assert torch.allclose(cached, recomputed, atol=1e-5, rtol=0)
    # and the cache really is the context's keys: a different scene changes the actions
    other = {**batch, "observation.images.front": batch["observation.images.front"].flip(-1)}
    policy.config.cache_scene_keys = True
    assert not torch.allclose(policy.predict_action_chunk(other, noise=noise), cached, atol=1e-4)


def test_preprocessor_batches_a_single_observation_and_converts_depth_to_metres():
    from lerobot_flowpolicies.policies.flowmatch_actor.processor_flowmatch_actor import (
        make_3dfa_pre_post_processors,
    )

    cfg = small_config()
    FlowMatchActor3DPolicy(cfg, dataset_stats=action_stats(4))
    pre, post = make_3dfa_pre_post_processors(cfg, dataset_stats=action_stats(4))
    names = [type(s).__name__ for s in pre.steps]
    assert names[:2] == ["RenameObservationsProcessorStep", "AddBatchDimensionProcessorStep"]
    single = {k: v[0, -1] for k, v in synthetic_batch(("front",)).items() if k.startswith("observation.")}
    single[keys.depth_key("front")] = (
        single[keys.depth_key("front")] * 1000.0
    )  # millimetres, as LeRobot returns
    out = pre(single)
    assert out[keys.depth_key("front")].shape == (1, 1, H, H)
    assert out[keys.OBS_EE_POSE].shape == (1, 8) and out[keys.intrinsics_key("front")].shape == (1, 3, 3)
    assert (
        float(out[keys.depth_key("front")].min()) >= 0.5 and float(out[keys.depth_key("front")].max()) <= 1.5
    )


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------
def test_joint_space_actions_are_rejected():
    cfg = small_config(("front",), ee_dim=16, action_dim=14)
    with pytest.raises(FlowMatchActorInputError, match=r"14 dims.*joint-space.*control='ee'"):
        FlowMatchActor3DPolicy(cfg)
    with pytest.raises(FlowMatchActorInputError, match="action_mode='ee_6d' expects 20 dims"):
        FlowMatchActor3DPolicy(small_config(("front",), ee_dim=16, action_dim=16, action_mode="ee_6d"))


def test_missing_calibration_and_depth_are_named():
    with pytest.raises(
        FlowMatchActorInputError, match=r"camera 'front' has no calibration.*observation.intrinsics.front"
    ):
        FlowMatchActor3DPolicy(small_config(calibration=False))
    policy = FlowMatchActor3DPolicy(small_config(), dataset_stats=action_stats(4))
    batch = synthetic_batch(("front",))
    no_k = {k: v for k, v in batch.items() if k != keys.extrinsics_key("front")}
    with pytest.raises(
        FlowMatchActorInputError, match=r"missing calibration \['observation.extrinsics.front'\]"
    ):
        policy.forward(no_k)
    no_depth = {k: v for k, v in batch.items() if k != keys.depth_key("front")}
    with pytest.raises(FlowMatchActorInputError, match=r"missing 'observation.images.front_depth'.*metres"):
        policy.forward(no_depth)
    no_ee = {k: v for k, v in batch.items() if k != keys.OBS_EE_POSE}
    with pytest.raises(FlowMatchActorInputError, match="observation.ee_pose"):
        policy.forward(no_ee)


def test_fixed_calibration_file_replaces_missing_calibration(tmp_path):
    path = tmp_path / "calib.json"
    path.write_text(
        json.dumps(
            {
                "cameras": {
                    "front": {"intrinsics": camera_k().tolist(), "world_from_camera": torch.eye(4).tolist()}
                }
            }
        )
    )
    policy = FlowMatchActor3DPolicy(
        small_config(calibration=False, calibration_file=str(path)), dataset_stats=action_stats(4)
    )
    batch = synthetic_batch(("front",), calibration=False)
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)


def test_smooth_positions_hand_computed():
    """Two arms x [xyz, quat, gripper]: only each arm's xyz moves alpha of the way from the previous action."""
    prev = torch.tensor([[0.0, 0.0, 0.0, 1, 0, 0, 0, 1.0, 1.0, 2.0, 3.0, 1, 0, 0, 0, 0.0]])
    new = torch.tensor([[1.0, -1.0, 0.5, 0, 1, 0, 0, 0.0, 2.0, 2.0, 2.0, 0, 0, 1, 0, 1.0]])
    out = smooth_positions(new, prev, 0.25, per_arm=8)
    expected = torch.tensor([[0.25, -0.25, 0.125, 0, 1, 0, 0, 0.0, 1.25, 2.0, 2.75, 0, 0, 1, 0, 1.0]])
    assert torch.allclose(out, expected)
    assert torch.equal(smooth_positions(new, None, 0.25, per_arm=8), new)  # first step of an episode
    assert torch.allclose(smooth_positions(new, prev, 1.0, per_arm=8), new)


def test_action_smoothing_filters_the_executed_positions_across_chunks_and_resets_per_episode():
    ee_dim = action_dim = 16  # two arms, ee_quat
    stats = action_stats(action_dim)
    raw = FlowMatchActor3DPolicy(
        small_config(ee_dim=ee_dim, action_dim=action_dim, n_action_steps=2), dataset_stats=stats
    )
    smoothed = FlowMatchActor3DPolicy(
        small_config(ee_dim=ee_dim, action_dim=action_dim, n_action_steps=2, action_smoothing=0.5),
        dataset_stats=stats,
    )
    smoothed.load_state_dict(raw.state_dict())
    raw.eval(), smoothed.eval()
    batch = synthetic_batch(("front",), ee_dim=ee_dim, action_dim=action_dim)
    obs = {k: v[:, -1] for k, v in batch.items() if k.startswith("observation.")}
    torch.manual_seed(0)
    raw_actions = [raw.select_action(obs) for _ in range(4)]  # two chunks
    torch.manual_seed(0)
    got = [smoothed.select_action(obs) for _ in range(4)]
    assert torch.equal(got[0], raw_actions[0])
    expected = raw_actions[0]
    for raw_a, got_a in zip(raw_actions[1:], got[1:]):
        expected = smooth_positions(raw_a, expected, 0.5, per_arm=8)
        assert torch.allclose(got_a, expected)
    xyz = [0, 1, 2, 8, 9, 10]
    assert not torch.allclose(got[2][:, xyz], raw_actions[2][:, xyz])  # the chunk boundary is smoothed too
    assert torch.equal(got[2][:, 3:8], raw_actions[2][:, 3:8])
    smoothed.reset()
    torch.manual_seed(0)
    assert torch.equal(smoothed.select_action(obs), raw_actions[0])  # a new episode starts unfiltered


def _ee_chunk(x, horizon, quat=(1.0, 0, 0, 0), gripper=0.0):
    """(1, horizon, 8) one-arm ee_quat chunk holding x in the first coordinate."""
    step = torch.tensor([x, 0.0, 0.0, *quat, gripper])
    return step.expand(1, horizon, 8).clone()


def test_chunk_ensembler_hand_computed_weights_and_quaternion_signs():
    """coeff = ln 2: the i-th prediction of a step weighs 2**-i, so the mean of 1, 4, 7 is
    (1 + 4/2 + 7/4) / (1 + 1/2 + 1/4) = 4.75 / 1.75 on the steps all three chunks cover."""
    ens = ChunkEnsembler(math.log(2), per_arm=8, quaternions=True)
    ens.add_chunk(_ee_chunk(1.0, 4))
    assert ens.pop()[0, 0].item() == 1.0 and len(ens) == 3
    ens.add_chunk(_ee_chunk(4.0, 4, quat=(-1.0, 0, 0, 0), gripper=1.0))  # -q is the same rotation as q
    first = ens.pop()
    assert first[0, 0].item() == pytest.approx(2.0)  # (1 + 4/2) / 1.5
    assert first[0, 7].item() == pytest.approx(1 / 3)  # grippers are averaged too
    assert torch.allclose(first[0, 3:7], torch.tensor([1.0, 0, 0, 0]))  # aligned, not cancelled out
    ens.add_chunk(_ee_chunk(7.0, 4))
    got = [ens.pop()[0, 0].item() for _ in range(4)]
    assert got == pytest.approx([4.75 / 1.75, 4.75 / 1.75, (4 + 7 / 2) / 1.5, 7.0])
    with pytest.raises(RuntimeError, match="no predicted step left"):
        ens.pop()
    ens.add_chunk(_ee_chunk(9.0, 4))  # an empty ensemble starts over at weight 1
    assert ens.pop()[0, 0].item() == 9.0


def test_temporal_ensembling_averages_overlapping_chunks_in_select_action_and_resets_per_episode():
    ee_dim = action_dim = 8  # one arm, ee_quat
    policy = FlowMatchActor3DPolicy(
        small_config(
            ee_dim=ee_dim, action_dim=action_dim, horizon=4, n_action_steps=2, temporal_ensemble_coeff=0.0
        ),
        dataset_stats=action_stats(action_dim),
    ).eval()
    chunks = iter(
        [_ee_chunk(x, 4) + torch.arange(4.0)[None, :, None] * torch.eye(8)[0] for x in (0.0, 10.0, 20.0)]
    )
    policy.predict_action_chunk = lambda batch, noise=None: next(chunks)
    obs = {
        k: v[:1, -1]
        for k, v in synthetic_batch(("front",), b=1, ee_dim=ee_dim, action_dim=action_dim).items()
        if k.startswith("observation.")
    }
    got = [policy.select_action(obs)[0, 0].item() for _ in range(4)]
    # chunk 0 predicts 0,1,2,3 for steps 0-3; chunk 1 (at step 2) predicts 10,11,.. for steps 2-5: plain means
    assert got == pytest.approx([0.0, 1.0, (2 + 10) / 2, (3 + 11) / 2])
    policy.reset()
    assert policy.select_action(obs)[0, 0].item() == 20.0  # a new episode does not average with the old one


def test_bad_configs_fail_clearly():
    with pytest.raises(ValueError, match="clip_rn50.*local file"):
        FlowMatchActor3DPolicy(small_config(backbone="clip_rn50", use_group_norm=False))
    with pytest.raises(ValueError, match="noise_model"):
        FlowMatchActor3DConfig(noise_model="ddim")
    with pytest.raises(ValueError, match=r"attention_dropout must be in \[0, 1\), got 1.5"):
        FlowMatchActor3DConfig(attention_dropout=1.5)
    with pytest.raises(ValueError, match="relative_position_range must be > 0 metres, got 0"):
        FlowMatchActor3DConfig(relative_positions=True, relative_position_range=0)
    with pytest.raises(ValueError, match="relative_delta_range must be > 0 metres per step, got -0.01"):
        FlowMatchActor3DConfig(
            relative_positions=True, relative_position_mode="deltas", relative_delta_range=-0.01
        )
    with pytest.raises(
        ValueError, match=r"relative_position_mode must be one of \('offsets', 'deltas'\), got 'cumsum'"
    ):
        FlowMatchActor3DConfig(relative_positions=True, relative_position_mode="cumsum")
    with pytest.raises(
        ValueError, match="relative_position_mode='deltas' takes effect only with relative_positions=true"
    ):
        FlowMatchActor3DConfig(relative_position_mode="deltas")
    with pytest.raises(FlowMatchActorInputError, match="delta_xyz actions found here are relative already"):
        FlowMatchActor3DPolicy(small_config(relative_positions=True))
    with pytest.raises(
        ValueError, match=r"action_smoothing must be in \(0, 1\] \(1 = no smoothing\) or null \(off\), got 0"
    ):
        FlowMatchActor3DConfig(action_smoothing=0.0)
    with pytest.raises(
        FlowMatchActorInputError, match="action_smoothing applies to absolute end-effector poses"
    ):
        FlowMatchActor3DPolicy(small_config(action_smoothing=0.3))
    with pytest.raises(ValueError, match=r"temporal_ensemble_coeff must be a finite number >= 0 .* got -0.1"):
        FlowMatchActor3DConfig(temporal_ensemble_coeff=-0.1)
    with pytest.raises(
        FlowMatchActorInputError, match="found here are 4-D delta_xyz: leave temporal_ensemble_coeff null"
    ):
        FlowMatchActor3DPolicy(small_config(temporal_ensemble_coeff=0.01))
    with pytest.raises(
        ValueError, match=r"augment_zoom_range must be \[low, high\] with 0 < low <= high, got \[1.2, 0.8\]"
    ):
        FlowMatchActor3DConfig(augment_zoom_range=[1.2, 0.8])
    with pytest.raises(ValueError, match=r"augment_prob must be in \[0, 1\], got 2"):
        FlowMatchActor3DConfig(augment_prob=2)
    with pytest.raises(ValueError, match="rotary_max_frequency must be > 0 radians per metre, got -1"):
        FlowMatchActor3DConfig(rotary_max_frequency=-1.0)
    with pytest.raises(
        ValueError, match=r"ema_max_decay in \[0, 1\); got ema_power=0.6666666666666666, ema_max_decay=1.0"
    ):
        FlowMatchActor3DConfig(ema_max_decay=1.0)
    with pytest.raises(RuntimeError, match="normaliser is unset"):
        FlowMatchActor3DPolicy(small_config()).forward(synthetic_batch(("front",)))


def test_cpu_presets_are_valid_configs():
    from lerobot_flowpolicies.bench.presets import PRESET_DIR, resolve_preset

    # every 3dfa preset in configs/, so a new one is checked without being listed here
    names = sorted(p.stem for p in PRESET_DIR.glob("3dfa_*.json"))
    assert {"3dfa_cpu", "3dfa_cpu_ema", "3dfa_cpu_fpn4"} <= set(names), names
    schedules, history = {}, {}
    relative, dropouts, zooms, emas, stages, languages, resizes = {}, {}, {}, {}, {}, {}, {}
    for name in names:
        preset = resolve_preset(name)
        assert preset.policy_type == "3dfa"
        fields = {**preset.policy_overrides, **preset.inference_overrides}
        cfg = FlowMatchActor3DConfig(
            **{k: (tuple(v) if k == "optimizer_betas" else v) for k, v in fields.items()}
        )
        if preset.train_label != name:  # evaluation-only: trains as its parent, checked below through it
            continue
        assert cfg.backbone_num_stages <= 4
        schedules[name] = cfg.get_scheduler_preset()
        history[name] = cfg.observation_delta_indices
        relative[name] = cfg.relative_position_mode if cfg.relative_positions else None
        dropouts[name] = (cfg.dropout, cfg.attention_dropout)
        zooms[name] = cfg.augment_zoom_range
        emas[name] = cfg.use_ema
        stages[name] = cfg.backbone_num_stages
        languages[name] = cfg.use_language
        resizes[name] = cfg.resize_shape
    assert history["3dfa_cpu"] == [-2, -1, 0] and history["3dfa_cpu_nhist1"] == [0]
    assert {n: r for n, r in relative.items() if r} == {
        "3dfa_cpu_relative": "offsets",
        "3dfa_cpu_fpn4_deltas": "deltas",
    }
    # attention_dropout None follows dropout (test_attention_dropout_defaults_to_dropout_and_leaves_...)
    assert dropouts["3dfa_cpu_nodropout"] == (0.0, None) and dropouts["3dfa_cpu"] == (0.1, None)
    # docs/results' 3dfa_cpu rows were trained without augmentation; only the zoom preset has it
    assert {n: z for n, z in zooms.items() if z is not None} == {"3dfa_cpu_zoom": [0.75, 1.25]}
    assert schedules["3dfa_cpu"] is None  # the authors' constant rate
    # the authors' scripts train without one
    assert [n for n, e in emas.items() if e] == ["3dfa_cpu_ema", "3dfa_cpu_fpn4", "3dfa_cpu_fpn4_deltas"]
    # the whole ResNet-18 under the stride-8 level only in 3dfa_cpu_fpn4 (and its variant); the others stop after layer2
    assert {n: s for n, s in stages.items() if s != 2} == {"3dfa_cpu_fpn4": 4, "3dfa_cpu_fpn4_deltas": 4}
    assert (schedules["3dfa_cpu_cosine"].name, schedules["3dfa_cpu_cosine"].num_warmup_steps) == (
        "cosine",
        200,
    )
    assert [n for n, lang in languages.items() if lang] == ["3dfa_cpu_multitask"]  # the rest are single-task
    # the training-speed options; every row before them saw the env's full image
    assert {n: r for n, r in resizes.items() if r} == {
        "3dfa_cpu_96px": [96, 96],
        "3dfa_cpu_96px_nodropout": [96, 96],
    }
    assert dropouts["3dfa_cpu_96px_nodropout"] == (0.0, None)


# ---------------------------------------------------------------------------------------------
# end to end through LeRobot's own entry points
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_lerobot_train_eval_and_reload_on_recorded_metaworld(metaworld_dataset, tiny_training, tmp_path):
    from safetensors.torch import load_file

    from tests.conftest import METAWORLD_TEST_ENV_ARGS, eval_one_episode

    ckpt = tiny_training(
        "3dfa"
    ).checkpoint  # lerobot-train, 4 steps (shared with the Hub round trip and the resume tests)
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["type"] == "3dfa"
    assert (
        keys.depth_key("corner2") in cfg["input_features"]
        and keys.OBS_POINT_CLOUD not in cfg["input_features"]
    )

    eval_one_episode(ckpt, [*METAWORLD_TEST_ENV_ARGS, "--env.episode_length=10"], tmp_path / "eval")

    # reload: every parameter and buffer comes from the checkpoint (LeRobot loads with strict=False),
    # and two loads give identical actions for the same noise on a real dataset sample
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    a = FlowMatchActor3DPolicy.from_pretrained(ckpt).eval()
    b = FlowMatchActor3DPolicy.from_pretrained(ckpt).eval()
    saved = load_file(str(ckpt / "model.safetensors"))
    assert set(a.state_dict()) == set(saved)
    assert float(a.model.normalizer_ready) == 1
    pre, _ = make_pre_post_processors(a.config, pretrained_path=str(ckpt))
    ds = LeRobotDataset("local/mw_test", root=metaworld_dataset)
    item = ds[10]  # one unbatched frame, as a robot would send it: the preprocessor batches it
    batch = pre(item)
    noise = torch.randn(1, a.config.horizon, 1, 3)
    assert torch.equal(a.predict_action_chunk(batch, noise=noise), b.predict_action_chunk(batch, noise=noise))
