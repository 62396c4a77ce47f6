"""3dfdp (3D Flow Diffusion Policy): hand-computed parts, training step, queueing, round trip, errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from torch import nn

import lerobot_flowpolicies  # noqa: F401  (registers 3dfdp)
from lerobot_flowpolicies.integration.keys import (
    FLOW_DISPLACEMENTS,
    FLOW_QUERY_POINTS,
    FLOW_VALID,
    OBS_POINT_CLOUD,
    OBS_STATE,
)
from lerobot_flowpolicies.nn.point_encoder import PointNetEncoder, gather_query_features, knn_indices
from lerobot_flowpolicies.policies.flow_diffusion.configuration_flow_diffusion import FlowDiffusion3DConfig
from lerobot_flowpolicies.policies.flow_diffusion.modeling_flow_diffusion import (
    FlowDiffusion3DPolicy,
    FlowLabelError,
    PlanEncoder,
    advance_queries,
    snap_to_cloud,
)
from lerobot_flowpolicies.policies.flow_diffusion.processor_flow_diffusion import (
    make_3dfdp_pre_post_processors,
)
from tests.conftest import optimizer_step

REPO = Path(__file__).resolve().parents[2]
N_POINTS, M, T_F, STATE_DIM, ACTION_DIM = 128, 10, 16, 4, 4


def small_config(**overrides) -> FlowDiffusion3DConfig:
    kw = dict(
        device="cpu",
        input_features={
            OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
            OBS_POINT_CLOUD: PolicyFeature(FeatureType.STATE, (N_POINTS, 6)),
            FLOW_QUERY_POINTS: PolicyFeature(FeatureType.STATE, (M, 3)),
            "observation.ee_pose": PolicyFeature(FeatureType.STATE, (8,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        num_query_points=M,
        query_knn=4,
        query_feature_dim=32,
        pointnet_hidden_dims=(16, 32, 64),
        encoder_output_dim=16,
        state_mlp_dims=(16, 16),
        flow_transformer_dim=32,
        flow_transformer_layers=1,
        flow_transformer_heads=4,
        plan_conv_channels=(16, 16),
        down_dims=(32, 64),
        diffusion_step_embed_dim=16,
        n_groups=4,
        num_inference_steps=3,
        push_to_hub=False,
        prediction_type="sample",  # the 3dfdp_cpu presets' (the config default is the paper's epsilon)
    )
    kw.update(overrides)
    return FlowDiffusion3DConfig(**kw)


def synthetic_batch(batch: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    cloud = torch.rand(batch, 2, N_POINTS, 6, generator=g)
    return {
        OBS_STATE: torch.randn(batch, 2, STATE_DIM, generator=g),
        OBS_POINT_CLOUD: cloud,
        FLOW_QUERY_POINTS: cloud[:, :, :M, :3].clone(),
        FLOW_DISPLACEMENTS: 0.004 * torch.randn(batch, 2, T_F, M, 3, generator=g),
        FLOW_VALID: torch.ones(batch, 2, T_F, M),
        "action": torch.rand(batch, 16, ACTION_DIM, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(batch, 16, dtype=torch.bool),
    }


def obs_step(seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        OBS_STATE: torch.randn(1, STATE_DIM, generator=g),
        OBS_POINT_CLOUD: torch.rand(1, N_POINTS, 6, generator=g),
    }


# -- parts, hand computed -------------------------------------------------------------------
def test_knn_and_query_feature_pooling_hand_computed():
    # five points on the x axis at 0, 1, 2, 3, 4; features are [x, -x]
    xs = torch.arange(5.0)
    points = torch.stack([xs, torch.zeros(5), torch.zeros(5)], dim=-1)[None]
    local = torch.stack([xs, -xs], dim=-1)[None]
    queries = torch.tensor([[[0.4, 0.0, 0.0], [3.6, 0.0, 0.0]]])
    idx = knn_indices(queries, points, k=2)
    assert idx.tolist() == [[[0, 1], [4, 3]]]
    out_max = gather_query_features(queries, points, local, k=2, pooling="max")
    out_mean = gather_query_features(queries, points, local, k=2, pooling="mean")
    # query 0: neighbours x=0,1 -> max [1, 0], mean [0.5, -0.5]; query 1: x=4,3 -> max [4, -3], mean [3.5, -3.5]
    assert torch.allclose(out_max, torch.tensor([[[1.0, 0.0], [4.0, -3.0]]]))
    assert torch.allclose(out_mean, torch.tensor([[[0.5, -0.5], [3.5, -3.5]]]))
    # padded points are never neighbours while real ones remain
    mask = torch.tensor([[True, False, True, True, True]])
    assert knn_indices(queries, points, k=2, mask=mask).tolist() == [[[0, 2], [4, 3]]]


def test_pointnet_encoder_shapes_layers_and_mask():
    enc = PointNetEncoder(3, (64, 128, 256), 64)
    linears = [m for m in enc.mlp if isinstance(m, nn.Linear)]
    assert [(lin.in_features, lin.out_features) for lin in linears] == [(3, 64), (64, 128), (128, 256)]
    assert sum(isinstance(m, nn.LayerNorm) for m in enc.mlp) == 3
    pts = torch.rand(2, 5, 50, 6)  # any leading dims; rgb channels ignored for in_channels=3
    glob, local = enc(pts)
    assert glob.shape == (2, 5, 64) and local.shape == (2, 5, 50, 256)
    # a masked-out point cannot change the pooled feature
    mask = torch.ones(2, 5, 50, dtype=torch.bool)
    mask[..., -1] = False
    moved = pts.clone()
    moved[..., -1, :3] = 100.0
    assert torch.allclose(enc(pts, mask)[0], enc(moved, mask)[0])
    assert not torch.allclose(enc(pts)[0], enc(moved)[0])
    with pytest.raises(ValueError, match="channels per point"):
        PointNetEncoder(6)(torch.rand(1, 10, 3))


def test_plan_embedding_is_temporal_conv_then_global_average_pool():
    enc = PlanEncoder(channels=(3,), kernel_size=1, include_query_xyz=False)
    conv = enc.convs[0]
    with torch.no_grad():  # identity 1x1 conv: the embedding is the mean displacement
        conv.weight.copy_(torch.eye(3)[:, :, None])
        conv.bias.zero_()
    flow = torch.zeros(1, 2, 4, 3)
    flow[0, 0, :, 0] = torch.tensor([1.0, 2.0, 3.0, 6.0])  # query 0 moves along x: time mean 3
    flow[0, 1, :, 2] = 2.0  # query 1 moves along z: time mean 2
    assert torch.allclose(enc(flow), torch.tensor([[1.5, 0.0, 1.0]]))
    # masked query is left out of the average; query order does not matter
    assert torch.allclose(
        enc(flow, query_mask=torch.tensor([[True, False]])), torch.tensor([[3.0, 0.0, 0.0]])
    )
    assert torch.allclose(enc(flow.flip(1)), enc(flow))
    # default layout: (B, M, T_f, 3) + xyz -> (B, C)
    full = PlanEncoder((64, 128), 3, include_query_xyz=True)
    assert full(torch.randn(5, M, T_F, 3), torch.rand(5, M, 3)).shape == (5, 128)


class ZeroDenoiser(nn.Module):
    def forward(self, noisy, *args, **kwargs):
        return torch.zeros_like(noisy)


def test_flow_loss_is_l1_over_valid_entries_only():
    cfg = small_config(flow_normalization="constant", flow_scale=0.01, action_flow_source="ground_truth")
    policy = FlowDiffusion3DPolicy(cfg)
    policy.model.flow_denoiser = ZeroDenoiser()  # prediction 0 -> loss = mean |target| over valid entries
    batch = synthetic_batch(batch=1)
    disp = torch.zeros(1, 2, T_F, M, 3)
    disp[0, -1, 0, 0] = torch.tensor([0.005, -0.002, 0.0])  # valid: |.|/0.01 -> 0.5 + 0.2
    disp[0, -1, 1, 0] = torch.tensor([0.003, 0.0, 0.0])  # valid: 0.3
    disp[0, -1, 2, 0] = torch.tensor([9.0, 9.0, 9.0])  # invalid: must be ignored
    disp[0, 0] = 7.0  # previous observation step's label: must be ignored
    valid = torch.zeros(1, 2, T_F, M)
    valid[0, -1, :2, :] = 1.0  # 2 steps x M queries valid
    batch[FLOW_DISPLACEMENTS], batch[FLOW_VALID] = disp, valid
    _, info = policy.forward(batch)
    expected = (0.5 + 0.2 + 0.3) / (2 * M * 3)
    assert math.isclose(info["flow_loss"], expected, rel_tol=1e-5)


def test_the_default_is_the_papers_epsilon_prediction_for_both_denoisers():
    assert FlowDiffusion3DConfig().prediction_type == "epsilon"
    cfg = small_config(
        prediction_type="epsilon", flow_normalization="constant", action_flow_source="ground_truth"
    )
    policy = FlowDiffusion3DPolicy(cfg)
    assert policy.model.flow_scheduler.config.prediction_type == "epsilon"
    assert policy.model.action_scheduler.config.prediction_type == "epsilon"
    policy.model.flow_denoiser = ZeroDenoiser()  # prediction 0 -> flow loss = mean |noise| over valid entries
    batch = synthetic_batch(batch=1)
    valid = torch.zeros(1, 2, T_F, M)
    valid[0, -1, :3] = 1.0  # the first 3 steps of the current frame's label
    batch[FLOW_VALID] = valid
    draws, pair = [], policy.model._noise_pair
    policy.model._noise_pair = lambda clean, sched: draws.append(pair(clean, sched)) or draws[-1]
    _, info = policy.forward(batch)
    noise = draws[0][1]  # the flow's (B, M, T_f, 3) noise: the target
    assert noise.shape == (1, M, T_F, 3)
    expected = noise[:, :, :3].abs().sum() / (3 * M * 3)
    assert math.isclose(info["flow_loss"], float(expected), rel_tol=1e-5)
    policy.eval()
    assert torch.isfinite(policy.predict_action_chunk(synthetic_batch(batch=2))).all()


def test_flow_targets_layout_scale_and_clipping():
    cfg = small_config(flow_normalization="constant", flow_scale=0.01)
    model = FlowDiffusion3DPolicy(cfg).model
    batch = synthetic_batch(batch=2)
    batch[FLOW_DISPLACEMENTS][:, -1] = 0.0
    batch[FLOW_DISPLACEMENTS][1, -1, 3, 7] = torch.tensor([0.002, -0.05, 0.0])  # step 3, query 7
    q, flow, valid = model.flow_targets(batch)
    assert q.shape == (2, M, 3) and flow.shape == (2, M, T_F, 3) and valid.shape == (2, M, T_F)
    assert torch.allclose(flow[1, 7, 3], torch.tensor([0.2, -1.0, 0.0]))  # -5 clipped to -1
    assert flow.abs().sum() == pytest.approx(1.2)


def test_flow_scale_from_dataset_stats_and_saved():
    stats = {
        FLOW_DISPLACEMENTS: {
            "min": np.array([-0.12, -0.02, 0.0]),
            "max": np.array([0.01, 0.003, 0.001]),
            "q01": np.array([-0.004, -0.008, 0.0]),
            "q99": np.array([0.002, 0.003, 0.001]),
        }
    }
    policy = FlowDiffusion3DPolicy(small_config(), dataset_stats=stats)  # quantile: 1.25 * 0.008
    assert policy.model.flow_scale.item() == pytest.approx(0.01)
    assert policy.ema.averaged.flow_scale.item() == pytest.approx(0.01)
    max_abs = FlowDiffusion3DPolicy(small_config(flow_normalization="max_abs"), dataset_stats=stats)
    assert max_abs.model.flow_scale.item() == pytest.approx(0.12)
    no_quantiles = {FLOW_DISPLACEMENTS: {k: stats[FLOW_DISPLACEMENTS][k] for k in ("min", "max")}}
    assert FlowDiffusion3DPolicy(
        small_config(), dataset_stats=no_quantiles
    ).model.flow_scale.item() == pytest.approx(0.12)
    static = {FLOW_DISPLACEMENTS: {"min": np.zeros(3), "max": np.zeros(3)}}
    assert FlowDiffusion3DPolicy(
        small_config(), dataset_stats=static
    ).model.flow_scale.item() == pytest.approx(1e-3)
    assert FlowDiffusion3DPolicy(small_config(), dataset_stats=None).model.flow_scale.item() == pytest.approx(
        0.01
    )
    assert FlowDiffusion3DPolicy(
        small_config(flow_normalization="constant", flow_scale=0.05), dataset_stats=stats
    ).model.flow_scale.item() == pytest.approx(0.05)


def test_ema_decay_schedule_and_update():
    policy = FlowDiffusion3DPolicy(small_config(ema_update_after_step=1))
    ema = policy.ema
    assert ema.decay() == 0.0  # updates 1 and 2 copy (update_after_step=1)
    ema.num_updates.fill_(11)
    assert ema.decay() == pytest.approx(1 - 11**-0.75)
    ema.num_updates.fill_(10**9)
    assert ema.decay() == pytest.approx(0.9999)
    ema.num_updates.zero_()
    p = next(policy.model.parameters())
    e = next(ema.averaged.parameters())
    for _ in range(2):
        with torch.no_grad():
            p.add_(1.0)
        policy.update()  # decay 0 -> copy
        assert torch.equal(p, e)
    before = e.clone()
    with torch.no_grad():
        p.add_(1.0)
    policy.update()  # third update, step 1 after the copies: decay 1 - 2 ** -0.75
    d = 1 - 2**-0.75
    assert torch.allclose(e, d * before + (1 - d) * p)
    assert int(policy.num_updates) == 3 and int(ema.num_updates) == 3
    assert not any(q.requires_grad for q in ema.averaged.parameters())
    policy.train()
    assert policy.model.training and not ema.averaged.training  # the average never trains (dropout)


def test_schedule_probability_ramps():
    policy = FlowDiffusion3DPolicy(small_config(flow_schedule_start_step=10, flow_schedule_end_step=30))
    for step, expected in [(0, 0.0), (10, 0.0), (20, 0.5), (30, 1.0), (99, 1.0)]:
        policy.num_updates.fill_(step)
        assert policy.predicted_flow_probability() == pytest.approx(expected)
    assert (
        FlowDiffusion3DPolicy(small_config(action_flow_source="predicted")).predicted_flow_probability()
        == 1.0
    )
    assert (
        FlowDiffusion3DPolicy(small_config(action_flow_source="ground_truth")).predicted_flow_probability()
        == 0.0
    )


# -- training step ----------------------------------------------------------------------------
@pytest.mark.parametrize("source", ["ground_truth", "predicted", "schedule"])
def test_forward_backward_trains_every_branch(source):
    torch.manual_seed(0)
    policy = FlowDiffusion3DPolicy(
        small_config(action_flow_source=source, flow_schedule_start_step=0, flow_schedule_end_step=0)
    )
    assert sorted(policy.config.input_features) == [OBS_POINT_CLOUD, OBS_STATE]  # flow labels, ee_pose pruned
    policy.train()
    loss, info = policy.forward(synthetic_batch())
    assert torch.isfinite(loss) and {"flow_loss", "action_loss"} <= set(info)
    loss.backward()
    for name in (
        "point_encoder",
        "state_mlp",
        "query_encoder",
        "flow_denoiser",
        "plan_encoder",
        "action_unet",
    ):
        grads = [p.grad for p in getattr(policy.model, name).parameters() if p.grad is not None]
        assert grads and any(g.abs().sum() > 0 for g in grads), f"{name} gets no gradient"
    assert all(p.grad is None for p in policy.ema.averaged.parameters())
    if source != "ground_truth":
        assert info["predicted_flow_fraction"] == 1.0


@pytest.mark.parametrize("trains_encoder", [True, False])
def test_flow_loss_gradient_into_shared_encoder_is_optional(trains_encoder):
    torch.manual_seed(0)
    policy = FlowDiffusion3DPolicy(
        small_config(
            action_loss_weight=0.0, action_flow_source="ground_truth", flow_loss_trains_encoder=trains_encoder
        )
    )
    with (
        torch.no_grad()
    ):  # move off the zero-initialised modulation, which would block the global feature's gradient
        for param in policy.model.flow_denoiser.parameters():
            param.add_(0.01 * torch.randn_like(param))
    policy.train()
    loss, _ = policy.forward(synthetic_batch())
    loss.backward()

    def grad_norm(name):
        return sum(
            float(p.grad.abs().sum()) for p in getattr(policy.model, name).parameters() if p.grad is not None
        )

    assert grad_norm("query_encoder") > 0 and grad_norm("flow_denoiser") > 0
    for shared in ("point_encoder", "state_mlp"):
        assert (grad_norm(shared) > 0) == trains_encoder, shared


def test_use_flow_false_is_dp3_like_and_needs_no_labels():
    policy = FlowDiffusion3DPolicy(small_config(use_flow=False))
    assert not hasattr(policy.model, "flow_denoiser")
    batch = {k: v for k, v in synthetic_batch().items() if not k.startswith("observation.scene_flow")}
    loss, info = policy.forward(batch)
    loss.backward()
    assert "flow_loss" not in info
    policy.eval()
    assert policy.select_action(obs_step(0)).shape == (1, ACTION_DIM)
    assert policy.last_flow is None


def test_padding_mask_option_drops_padded_actions():
    policy = FlowDiffusion3DPolicy(small_config(use_flow=False, do_mask_loss_for_padding=True))
    batch = synthetic_batch(batch=1)
    batch["action_is_pad"][:] = True
    torch.manual_seed(0)
    _, info = policy.forward(batch)
    assert info["action_loss"] == 0.0


# -- inference ------------------------------------------------------------------------------
def test_select_action_queues_observations_and_chunks():
    policy = FlowDiffusion3DPolicy(small_config())
    policy.eval()
    calls = []
    original = policy.predict_action_chunk

    def counting(batch, **kw):
        calls.append(
            {k: torch.stack(list(q), dim=1).clone() for k, q in policy._queues.items() if k != "action"}
        )
        return original(batch, **kw)

    policy.predict_action_chunk = counting
    torch.manual_seed(0)
    actions = [policy.select_action(obs_step(i)) for i in range(17)]
    assert len(calls) == 3  # steps 0, 8, 16 with n_action_steps = 8
    assert all(a.shape == (1, ACTION_DIM) for a in actions)
    # first call: the queue repeats the first observation n_obs_steps times
    first = calls[0][OBS_POINT_CLOUD]
    assert first.shape == (1, 2, N_POINTS, 6) and torch.equal(first[:, 0], first[:, 1])
    # second chunk sees observations 7 and 8
    assert torch.equal(calls[1][OBS_STATE][0], torch.cat([obs_step(7)[OBS_STATE], obs_step(8)[OBS_STATE]]))
    # the flow predicted for the chunk is kept for visualization: FPS queries of the current cloud
    assert policy.last_flow["displacements"].shape == (1, T_F, M, 3)
    assert policy.last_flow["query_points"].shape == (1, M, 3)
    policy.reset()
    assert all(len(q) == 0 for q in policy._queues.values())


def test_tracked_queries_move_by_their_executed_flow_and_snap_to_the_cloud():
    queries = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    disp = torch.zeros(1, 4, 2, 3)  # (B, T_f, M, 3)
    disp[0, :, 0, 0] = torch.tensor(
        [0.1, 0.1, 0.1, 5.0]
    )  # query 0 moves 0.1 a step in x; step 3 is not executed
    disp[0, :, 1, 2] = 0.05
    moved = advance_queries(queries, disp, steps=3)
    assert torch.allclose(moved, torch.tensor([[[0.3, 0.0, 0.0], [1.0, 0.0, 0.15]]]))
    cloud = torch.tensor([[[0.25, 0.0, 0.0], [0.9, 0.0, 0.2], [5.0, 5.0, 5.0]]])
    assert torch.equal(snap_to_cloud(moved, cloud), cloud[:, [0, 1]])


def test_tracked_query_points_are_sampled_once_then_followed():
    policy = FlowDiffusion3DPolicy(small_config(query_points="tracked"))
    policy.eval()
    seen, original = [], policy.model.generate
    policy.ema = None  # generate of the online model, to spy on its query points

    def spy(batch, **kw):
        seen.append(kw.get("query_points"))
        return original(batch, **kw)

    policy.model.generate = spy
    torch.manual_seed(0)
    flows = []
    for i in range(17):
        policy.select_action(obs_step(i))
        if i % 8 == 0:
            flows.append(dict(policy.last_flow))
    assert len(seen) == 3 and seen[0] is None  # first chunk: FPS on the first frame
    for k in (1, 2):  # later chunks: the last chunk's queries, moved by its first 8 predicted steps, snapped
        cloud = obs_step(8 * k)[OBS_POINT_CLOUD][..., :3]
        expected = snap_to_cloud(
            advance_queries(flows[k - 1]["query_points"], flows[k - 1]["displacements"], 8), cloud
        )
        assert torch.equal(seen[k], expected)
        assert torch.equal(flows[k]["query_points"], expected)
    policy.reset()
    assert policy._tracked_queries is None
    per_frame = FlowDiffusion3DPolicy(small_config())
    per_frame.eval()
    per_frame.select_action(obs_step(0))
    assert per_frame._tracked_queries is None
    with pytest.raises(
        ValueError, match=r"query_points must be one of \('per_frame', 'tracked'\), got 'first'"
    ):
        small_config(query_points="first")


@pytest.mark.parametrize("recorded", ["per_frame", "tracked"])
def test_query_points_must_match_the_recording(recorded, tmp_path):
    from types import SimpleNamespace

    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "flowpolicies_recording.json").write_text(
        json.dumps({"flow_query_points": recorded})
    )
    meta = SimpleNamespace(
        repo_id="local/x",
        root=tmp_path,
        features={
            k: {}
            for k in (OBS_STATE, OBS_POINT_CLOUD, FLOW_QUERY_POINTS, FLOW_DISPLACEMENTS, FLOW_VALID, "action")
        },
    )
    FlowDiffusion3DPolicy(small_config(query_points=recorded), dataset_meta=meta)
    other = "tracked" if recorded == "per_frame" else "per_frame"
    with pytest.raises(
        ValueError,
        match=rf"recorded with query points '{recorded}'.*--policy.query_points={recorded}"
        rf".*--flow_query_points={other}",
    ):
        FlowDiffusion3DPolicy(small_config(query_points=other), dataset_meta=meta)


def test_inference_uses_ema_weights():
    policy = FlowDiffusion3DPolicy(small_config())
    policy.eval()
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(torch.randn_like(p))  # online weights differ, EMA untouched
    torch.manual_seed(1)
    a = policy.predict_action_chunk(synthetic_batch(batch=1))
    reference = FlowDiffusion3DPolicy(small_config())
    reference.model.load_state_dict(policy.ema.averaged.state_dict())
    reference.config.use_ema = False
    reference.ema = None
    reference.eval()
    torch.manual_seed(1)
    assert torch.allclose(a, reference.predict_action_chunk(synthetic_batch(batch=1)))


def test_save_pretrained_from_pretrained_same_actions(tmp_path):
    torch.manual_seed(0)
    policy = FlowDiffusion3DPolicy(
        small_config(),
        dataset_stats={FLOW_DISPLACEMENTS: {"min": np.full(3, -0.007), "max": np.full(3, 0.006)}},
    )
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    for _ in range(3):  # make online and EMA weights differ from the init
        optimizer_step(policy, synthetic_batch(), opt)
    policy.save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["type"] == "3dfdp"
    loaded = FlowDiffusion3DPolicy.from_pretrained(tmp_path)
    for (n1, t1), (n2, t2) in zip(policy.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert n1 == n2 and torch.equal(t1, t2), n1
    assert loaded.model.flow_scale.item() == pytest.approx(0.007)
    assert int(loaded.num_updates) == 3
    policy.eval()
    loaded.eval()
    outs = []
    for p in (policy, loaded):
        p.reset()
        torch.manual_seed(42)
        outs.append(torch.stack([p.select_action(obs_step(i)) for i in range(10)]))
    assert torch.equal(outs[0], outs[1])
    # explicit noise gives the same actions too
    noise = torch.randn(1, 16, ACTION_DIM)
    flow_noise = torch.randn(1, M, T_F, 3)
    b = synthetic_batch(batch=1)
    for p in (policy, loaded):
        p.reset()
    a1 = policy.predict_action_chunk(b, noise=noise, flow_noise=flow_noise)
    a2 = loaded.predict_action_chunk(b, noise=noise, flow_noise=flow_noise)
    assert torch.equal(a1, a2)


# -- bad inputs ------------------------------------------------------------------------------
def test_missing_flow_labels_error_names_recorder_option():
    policy = FlowDiffusion3DPolicy(small_config())
    batch = synthetic_batch()
    del batch[FLOW_DISPLACEMENTS]
    with pytest.raises(FlowLabelError, match=r"--scene_flow=true") as err:
        policy.forward(batch)
    assert FLOW_DISPLACEMENTS in str(err.value) and "use_flow=false" in str(err.value)


def test_dataset_without_flow_labels_fails_at_construction():
    class Meta:
        repo_id = "local/no_flow"
        features = {OBS_STATE: {}, OBS_POINT_CLOUD: {}, "action": {}}

    with pytest.raises(FlowLabelError, match=r"local/no_flow.*--scene_flow=true"):
        FlowDiffusion3DPolicy(small_config(), dataset_meta=Meta())
    FlowDiffusion3DPolicy(small_config(use_flow=False), dataset_meta=Meta())  # the ablation needs none


@pytest.mark.parametrize(
    "cloud, match",
    [
        (
            torch.rand(3, 2, N_POINTS),
            r"observation.point_cloud.*\(B, n_obs_steps, N, C\).*got shape \(3, 2, 128\)",
        ),
        (torch.rand(3, 2, N_POINTS, 2), r"C >= 3.*got shape \(3, 2, 128, 2\)"),
        (torch.rand(3, 2, 5, 3), r"5 points, fewer than num_query_points=10"),
    ],
)
def test_wrong_point_cloud_shape_is_a_clear_error(cloud, match):
    policy = FlowDiffusion3DPolicy(small_config())
    batch = synthetic_batch()
    batch[OBS_POINT_CLOUD] = cloud
    with pytest.raises(ValueError, match=match):
        policy.forward(batch)
    policy.eval()
    with pytest.raises(ValueError, match=r"observation.point_cloud.*\(B, N, C\)"):
        policy.select_action({OBS_STATE: torch.zeros(1, 4), OBS_POINT_CLOUD: torch.zeros(1, 2, N_POINTS, 6)})


def test_wrong_flow_label_shape_names_the_key():
    policy = FlowDiffusion3DPolicy(small_config())
    batch = synthetic_batch()
    batch[FLOW_QUERY_POINTS] = torch.rand(3, 2, M + 1, 3)
    with pytest.raises(ValueError, match=r"observation.scene_flow.query_points.*M=10.*num_query_points"):
        policy.forward(batch)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="action_flow_source"):
        small_config(action_flow_source="oracle")
    with pytest.raises(ValueError, match="divisible"):
        small_config(horizon=10, down_dims=(32, 64, 128))
    cfg = small_config()
    cfg.input_features = {OBS_STATE: PolicyFeature(FeatureType.STATE, (4,))}
    with pytest.raises(ValueError, match="observation.point_cloud.*depth"):
        cfg.validate_features()


# -- processors -----------------------------------------------------------------------------
def _stats():
    return {
        OBS_STATE: {"min": torch.full((4,), -2.0), "max": torch.full((4,), 2.0)},
        "action": {"min": torch.full((4,), -1.0), "max": torch.full((4,), 1.0)},
        OBS_POINT_CLOUD: {"min": torch.zeros(6), "max": torch.full((6,), 0.1)},
    }


def test_preprocessor_keeps_point_cloud_metric_and_normalizes_state():
    cfg = small_config()
    FlowDiffusion3DPolicy(cfg)  # prunes features
    pre, post = make_3dfdp_pre_post_processors(cfg, _stats())
    assert len(pre.steps) == 5  # rename, batch, batch 3D keys, device, normalizer
    cloud = torch.rand(N_POINTS, 6)
    out = pre({OBS_STATE: torch.ones(4), OBS_POINT_CLOUD: cloud})  # unbatched, as a real robot gives it
    assert out[OBS_POINT_CLOUD].shape == (1, N_POINTS, 6) and torch.equal(out[OBS_POINT_CLOUD][0], cloud)
    assert torch.allclose(out[OBS_STATE], torch.full((1, 4), 0.5))  # (1 - -2) / 4 * 2 - 1
    assert torch.allclose(post(torch.zeros(1, 4)), torch.zeros(1, 4))


def test_processor_step_names_match_lerobot_overrides():
    from lerobot.processor import ProcessorStepRegistry

    cfg = small_config()
    FlowDiffusion3DPolicy(cfg)
    pre, post = make_3dfdp_pre_post_processors(cfg, _stats())
    registered = {ProcessorStepRegistry.get(n): n for n in ProcessorStepRegistry.list()}
    pre_names = [registered[type(s)] for s in pre.steps]
    for name in (
        "rename_observations_processor",
        "to_batch_processor",
        "device_processor",
        "normalizer_processor",
    ):
        assert name in pre_names
    assert [registered[type(s)] for s in post.steps] == ["unnormalizer_processor", "device_processor"]


def test_point_cloud_built_from_depth_when_dataset_has_none():
    # camera at the origin looking down +z (OpenCV) at a plane 1 m away; workspace box around it
    h = w = 16
    cfg = small_config(
        input_features={
            OBS_STATE: PolicyFeature(FeatureType.STATE, (4,)),
            "observation.images.cam_depth": PolicyFeature(FeatureType.VISUAL, (1, h, w)),
            "observation.intrinsics.cam": PolicyFeature(FeatureType.STATE, (3, 3)),
            "observation.extrinsics.cam": PolicyFeature(FeatureType.STATE, (4, 4)),
            "observation.images.cam": PolicyFeature(FeatureType.VISUAL, (3, h, w)),
        },
        num_points=N_POINTS,
        point_cloud_bounds_min=[-5.0, -5.0, 0.5],
        point_cloud_bounds_max=[5.0, 5.0, 1.5],
    )
    policy = FlowDiffusion3DPolicy(cfg)
    assert cfg.point_cloud_cameras == ["cam"]
    assert "observation.images.cam" not in cfg.input_features  # xyz only: rgb not needed
    pre, _ = make_3dfdp_pre_post_processors(cfg, _stats())
    k = torch.tensor([[10.0, 0, 7.5], [0, 10.0, 7.5], [0, 0, 1]])
    obs = {
        OBS_STATE: torch.zeros(1, 4),
        "observation.images.cam_depth": torch.full((1, 1, h, w), 1000.0),  # millimetres
        "observation.intrinsics.cam": k[None],
        "observation.extrinsics.cam": torch.eye(4)[None],
    }
    out = pre(obs)
    cloud = out[OBS_POINT_CLOUD]
    assert cloud.shape == (1, N_POINTS, 6)
    assert torch.allclose(cloud[..., 2], torch.ones(1, N_POINTS))  # metres after the unit conversion
    policy.eval()
    assert policy.select_action(out).shape == (1, ACTION_DIM)


# -- visualization --------------------------------------------------------------------------
def test_flow_trajectories_and_renderers(tmp_path):
    from lerobot_flowpolicies.tools.flow_viz import (
        endpoint_error_mm,
        flow_trajectories,
        render_flow_overlay,
        render_flow_quiver,
    )

    q = np.array([[0.0, 0.5, 0.1], [0.1, 0.6, 0.1]])
    disp = np.zeros((3, 2, 3))
    disp[:, 0, 0] = 0.01
    valid = np.array([[1, 1], [1, 1], [0, 0]])
    traj = flow_trajectories(q, disp, valid)
    assert traj.shape == (2, 4, 3)
    np.testing.assert_allclose(traj[0, :, 0], [0.0, 0.01, 0.02, 0.02])
    assert endpoint_error_mm(disp, np.zeros_like(disp), valid) == pytest.approx(10.0 * 2 / 4)
    img = render_flow_quiver(
        q, disp, disp * 0.5, valid, point_cloud=np.random.rand(50, 3), path=tmp_path / "q.png", exaggerate=5.0
    )
    assert img.ndim == 3 and img.shape[-1] == 3 and (tmp_path / "q.png").stat().st_size > 1000
    ext = np.eye(4)
    ext[:3, 3] = [0.05, 0.55, -1.0]  # camera 1.1 m behind the points, looking along +z
    k = np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]])
    img = render_flow_overlay(
        np.zeros((64, 64, 3), np.uint8), q, disp, k, ext, gt_displacements=disp, path=tmp_path / "o.png"
    )
    assert (tmp_path / "o.png").is_file() and img.shape[-1] == 3
    from lerobot_flowpolicies.tools.flow_viz import write_flow_rrd

    rrd = write_flow_rrd(tmp_path / "f.rrd", q, disp, disp * 0.5, valid, point_cloud=np.random.rand(50, 6))
    assert rrd.stat().st_size > 100


def test_flow_viz_hook_writes_pngs_during_rollout(tmp_path):
    policy = FlowDiffusion3DPolicy(small_config(flow_viz_dir=str(tmp_path / "viz"), flow_viz_every=2))
    policy.eval()
    for i in range(24):  # 3 chunks -> predictions 1 and 3 are rendered
        policy.select_action(obs_step(i))
    assert sorted(p.name for p in (tmp_path / "viz").iterdir()) == ["flow_00001.png", "flow_00003.png"]


# -- presets --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(p.name for p in (REPO / "configs" / "policies").glob("3dfdp_*.json")))
def test_cpu_presets_are_valid_config_overrides(name):
    from lerobot_flowpolicies.bench.presets import load_preset_file

    preset = load_preset_file(REPO / "configs" / "policies" / name)
    assert preset.policy_type == "3dfdp"
    fields = {**preset.policy_overrides, **preset.inference_overrides}
    # every preset names its prediction type, so a change of the config default leaves it as it was
    assert fields["prediction_type"] == ("epsilon" if name.endswith("_eps.json") else "sample")
    assert fields.get("query_points", "per_frame") == ("tracked" if "tracked" in name else "per_frame")
    unknown = set(fields) - set(FlowDiffusion3DConfig.__dataclass_fields__)
    assert not unknown, f"{name} sets unknown fields {unknown}"
    if preset.train_label != preset.label:  # evaluation-only: its training is its parent's, tested as that
        FlowDiffusion3DConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
        return
    # the preset at full size (1024 points, 100 queries) builds and trains one step
    cfg = FlowDiffusion3DConfig(
        device="cpu",
        input_features={
            OBS_STATE: PolicyFeature(FeatureType.STATE, (4,)),
            OBS_POINT_CLOUD: PolicyFeature(FeatureType.STATE, (1024, 6)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        **{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()},
    )
    policy = FlowDiffusion3DPolicy(cfg)
    cloud = torch.rand(2, 2, 1024, 6)
    batch = {
        OBS_STATE: torch.randn(2, 2, 4),
        OBS_POINT_CLOUD: cloud,
        "action": torch.rand(2, 16, 4) * 2 - 1,
        FLOW_QUERY_POINTS: cloud[:, :, :100, :3],
        FLOW_DISPLACEMENTS: torch.zeros(2, 2, 16, 100, 3),
        FLOW_VALID: torch.ones(2, 2, 16, 100),
    }
    loss, info = policy.forward(batch)
    # the loss is the weighted sum of the denoisers' L1 terms (the flow term only with use_flow), each > 0
    assert torch.isfinite(loss) and info["action_loss"] > 0
    assert ("flow_loss" in info) == cfg.use_flow
    expected = cfg.action_loss_weight * info["action_loss"]
    if cfg.use_flow:
        assert info["flow_loss"] > 0
        expected += cfg.flow_loss_weight * info["flow_loss"]
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    loss.backward()
    for name in ("flow_denoiser", "action_unet") if cfg.use_flow else ("action_unet",):
        grads = [p.grad for p in getattr(policy.model, name).parameters() if p.requires_grad]
        assert all(g is not None and torch.isfinite(g).all() for g in grads), (
            f"{name}: missing or non-finite grad"
        )
        assert any(g.abs().sum() > 0 for g in grads), f"{name} gets no gradient"


# -- end to end with the real entry points ---------------------------------------------------
@pytest.mark.slow
def test_record_train_eval_reload_end_to_end(metaworld_dataset, tiny_training, tmp_path):
    from tests.conftest import METAWORLD_TEST_ENV_ARGS, eval_one_episode

    ckpt = tiny_training(
        "3dfdp"
    ).checkpoint  # lerobot-train, 4 steps (shared with the Hub round trip and the resume tests)
    assert (ckpt / "model.safetensors").is_file()
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["type"] == "3dfdp" and sorted(cfg["input_features"]) == [OBS_POINT_CLOUD, OBS_STATE]

    eval_one_episode(
        ckpt,
        [*METAWORLD_TEST_ENV_ARGS, "--env.episode_length=16"],
        tmp_path / "eval",
        f"--policy.flow_viz_dir={tmp_path / 'viz'}",
    )
    assert list((tmp_path / "viz").glob("flow_*.png"))

    # reload and compare actions on a real dataset frame, same seed
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    policy = FlowDiffusion3DPolicy.from_pretrained(ckpt)
    again = FlowDiffusion3DPolicy.from_pretrained(ckpt)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    ds = LeRobotDataset("local/mw_test", root=metaworld_dataset)
    frame = ds[5]
    obs = {OBS_STATE: frame[OBS_STATE][None], OBS_POINT_CLOUD: frame[OBS_POINT_CLOUD][None]}
    batch = pre(obs)
    actions = []
    for p in (policy, again):
        p.eval()
        p.reset()
        torch.manual_seed(0)
        actions.append(p.select_action(dict(batch)))
    assert torch.equal(actions[0], actions[1])
    assert torch.isfinite(actions[0]).all()

    # flow prediction error on a recorded episode (what the benchmark reports next to success)
    from lerobot_flowpolicies.tools.flow_eval import flow_endpoint_error

    res = flow_endpoint_error(
        ckpt, metaworld_dataset, "local/mw_test", episodes=[1], max_frames=8, batch_size=4
    )
    # the labels' side by hand from the recorded frames: the valid entries and the zero-motion baseline
    # (mean norm of the labelled displacements), which the predicted flow's error is read against
    episode_1 = LeRobotDataset("local/mw_test", root=metaworld_dataset, episodes=[1])
    disp = torch.stack([episode_1[i][FLOW_DISPLACEMENTS] for i in range(8)]).double()
    valid = torch.stack([episode_1[i][FLOW_VALID] for i in range(8)]).double()
    assert res["frames"] == 8 and res["valid_entries"] == int(valid.sum()) > 0
    zero_mm = 1000 * float((disp.norm(dim=-1) * valid).sum() / valid.sum())
    assert zero_mm > 0  # drawer-open moves the drawer: the baseline is a real displacement
    assert res["zero_flow_epe_mm"] == pytest.approx(zero_mm, rel=1e-5)
    assert math.isfinite(res["flow_epe_mm"]) and res["flow_epe_mm"] != res["zero_flow_epe_mm"]
