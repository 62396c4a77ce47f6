"""h3dp: hand-computed layering / VQ / interval checks, training and inference on synthetic batches,
numerically identical reload, bad-input errors, presets, and (slow) the real train -> eval loop."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from diffusers import DPMSolverMultistepScheduler
from lerobot.configs import FeatureType, PolicyFeature

import lerobot_flowpolicies  # noqa: F401  (registers h3dp)
from lerobot_flowpolicies.integration.keys import OBS_STATE
from lerobot_flowpolicies.integration.processor_steps import DepthInputError, DepthToMetresStep
from lerobot_flowpolicies.policies.h3dp.configuration_h3dp import H3DPConfig
from lerobot_flowpolicies.policies.h3dp.depth_layering import (
    layer_boundaries,
    layer_index,
    layer_masks,
    layered_input,
)
from lerobot_flowpolicies.policies.h3dp.modeling_h3dp import H3DPPolicy
from lerobot_flowpolicies.policies.h3dp.multiscale_quantizer import MultiScaleResidualQuantizer
from lerobot_flowpolicies.policies.h3dp.noise_intervals import scale_for_timestep, timestep_loss_weights
from lerobot_flowpolicies.policies.h3dp.vector_quantizer import (
    LayeredCodebook,
    nearest_code,
    perplexity,
    straight_through,
)
from tests.conftest import optimizer_step

REPO = Path(__file__).resolve().parents[2]
CAM = "corner2"
RGB, DEPTH = f"observation.images.{CAM}", f"observation.images.{CAM}_depth"
H = W = 32


def small_config(**kw) -> H3DPConfig:
    """Tiny but complete h3dp (all three levels), fast on one CPU thread."""
    args = dict(
        device="cpu",
        push_to_hub=False,
        input_features={
            RGB: PolicyFeature(FeatureType.VISUAL, (3, H, W)),
            DEPTH: PolicyFeature(FeatureType.VISUAL, (1, H, W)),
            OBS_STATE: PolicyFeature(FeatureType.STATE, (4,)),
            "observation.point_cloud": PolicyFeature(FeatureType.STATE, (64, 6)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        depth_min=0.5,
        depth_max=2.0,
        encoder_channels=(4, 8),
        codebook_size=32,
        codebook_dim=16,
        scales=((1, 1), (2, 2), (3, 3), (4, 4)),
        obs_feature_dim=32,
        state_feature_dim=16,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        n_groups=4,
        num_inference_steps=8,
        cond_proj_channels=4,
    )
    args.update(kw)
    return H3DPConfig(**args)


def synthetic_batch(cfg: H3DPConfig, b: int = 3, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    to = cfg.n_obs_steps
    depth = 0.5 + 1.5 * torch.rand(b, to, 1, H, W, generator=g)
    depth[..., :2, :] = 0.0  # a few holes
    return {
        RGB: torch.rand(b, to, 3, H, W, generator=g),
        DEPTH: depth,
        OBS_STATE: torch.randn(b, to, 4, generator=g),
        "action": torch.rand(b, cfg.horizon, 4, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(b, cfg.horizon, dtype=torch.bool),
    }


# ---------------------------------------------------------------- level 1: layering
def test_layer_index_hand_computed():
    # N=3, [0, 1]: layer m starts at m(m+1)/20 -> 0.1, 0.3, 0.6 (eps makes each boundary itself fall below)
    d = torch.tensor([0.0, 0.05, 0.1, 0.11, 0.29, 0.31, 0.5, 0.59, 0.61, 0.99, 1.0, 3.0])
    assert layer_index(d, 3, 0.0, 1.0).tolist() == [0, 0, 0, 1, 1, 2, 2, 2, 3, 3, 3, 3]
    # d=0.5: x=0.5, sqrt(1 + 80*0.5) = 6.40, floor(-0.5 + 3.20) = 2
    assert int(layer_index(torch.tensor(0.5), 3, 0.0, 1.0)) == 2
    assert layer_boundaries(3, 0.0, 1.0, eps=0.0) == pytest.approx([0.1, 0.3, 0.6])
    # N=1 on [1, 4] m: boundary at 1 + 3 * 2/6 = 2 m
    assert layer_index(torch.tensor([1.0, 1.9, 2.1, 4.0, 0.2]), 1, 1.0, 4.0).tolist() == [0, 0, 1, 1, 0]


def test_layer_masks_partition_valid_pixels():
    depth = torch.tensor([[[[0.0, 0.55, 0.8], [1.2, 1.9, 5.0]]]])  # (1, 1, 2, 3)
    masks = layer_masks(depth, 3, 0.5, 2.0)
    assert masks.shape == (1, 4, 2, 3)
    assert masks.sum(1).tolist() == [[[0.0, 1.0, 1.0], [1.0, 1.0, 1.0]]]  # hole in no layer, others in one
    # boundaries at 0.65, 0.95, 1.4 m
    assert masks.argmax(1)[0].tolist() == [[0, 0, 1], [2, 3, 3]]


def test_layered_input_masks_rgb_and_depth():
    depth = torch.tensor([[[[0.6, 1.8]]]])
    rgb = torch.ones(1, 3, 1, 2)
    x = layered_input(rgb, depth, 3, 0.5, 2.0)
    assert x.shape == (1, 4, 5, 1, 2)
    assert x[0, 0, :3].tolist() == [[[1.0, 0.0]]] * 3  # layer 0 sees only the near pixel
    assert x[0, 3, :3].tolist() == [[[0.0, 1.0]]] * 3
    assert x[0, 3, 3, 0, 1] == pytest.approx((1.8 - 0.5) / 1.5, abs=1e-5)  # range-normalised depth
    assert x[0, :, 4].sum(0).tolist() == [[1.0, 1.0]]  # mask channel
    one = layered_input(rgb, depth, 3, 0.5, 2.0, use_layering=False)
    assert one.shape == (1, 1, 5, 1, 2) and one[0, 0, :3].min() == 1.0


# ---------------------------------------------------------------- level 2: VQ
def test_nearest_code_and_straight_through():
    codebook = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    x = torch.tensor([[0.9, 0.1], [0.2, 0.7], [-0.1, 0.05], [0.6, 0.45]], requires_grad=True)
    idx = nearest_code(x, codebook)
    assert idx.tolist() == [1, 2, 0, 1]  # last: squared distances 0.5625, 0.3625, 0.6625
    q = straight_through(x, codebook[idx])
    assert torch.equal(q.detach(), codebook[idx])
    w = torch.arange(8.0).view(4, 2)
    (q * w).sum().backward()
    assert torch.equal(x.grad, w)  # identity gradient to the input


def test_layered_codebook_quantize_gradient_reaches_used_codes_only():
    cb = LayeredCodebook(layers=2, num_codes=3, dim=2)
    with torch.no_grad():
        cb.weight.copy_(
            torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], [[5.0, 5.0], [-1.0, 0.0], [0.0, -1.0]]])
        )
    x = torch.tensor([[[0.9, 0.0]], [[0.1, -0.8]]])  # (L=2, N=1, C=2)
    codes, idx = cb.quantize(x)
    assert idx.tolist() == [[1], [2]]
    codes.sum().backward()
    assert cb.weight.grad[0, 1].tolist() == [1.0, 1.0] and cb.weight.grad[1, 2].tolist() == [1.0, 1.0]
    assert cb.weight.grad.abs().sum() == 4.0


def test_dead_codes_are_restarted_onto_inputs():
    cb = LayeredCodebook(layers=1, num_codes=4, dim=2)
    with torch.no_grad():
        cb.weight.copy_(torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [9.0, 9.0]]]))
    x = torch.tensor([[[0.1, 0.0], [0.9, 0.1], [0.0, 0.8]]])
    idx = cb.quantize(x)[1]
    assert idx.tolist() == [[0, 1, 2]]
    restarted = [cb.restart_dead(x, idx, decay=0.5, threshold=0.1) for _ in range(4)]
    assert restarted == [0, 0, 0, 1]  # code 3's use EMA: 0.5, 0.25, 0.125, 0.0625 < 0.1
    assert any(torch.equal(cb.weight[0, 3], row) for row in x[0])  # moved onto a current input
    assert cb.usage[0, 3] == 1.0


def test_perplexity():
    assert perplexity(torch.tensor([0, 1, 2, 3]), 8).item() == pytest.approx(4.0)
    assert perplexity(torch.tensor([5, 5, 5]), 8).item() == pytest.approx(1.0)


def test_multiscale_quantizer_straight_through_losses_and_init():
    torch.manual_seed(0)
    q = MultiScaleResidualQuantizer(layers=2, num_codes=16, dim=8, scales=((1, 1), (2, 2), (4, 4)))
    assert q._init_bounds[0] == 0 and q._init_bounds[-1] == 16
    f = torch.randn(3, 2, 8, 4, 4, requires_grad=True)
    q.eval()
    q(f)
    assert not bool(q.codebook.initialized)  # never initialised outside training
    q.train()
    out = q(f)
    assert bool(q.codebook.initialized)
    assert len(out.features) == 3 and out.loss_codebook.shape == (3,) and out.perplexity.shape == (2,)
    assert [i.shape for i in out.indices] == [(2, 3), (2, 12), (2, 48)]
    # the features carry the quantized value, but the gradient of the encoder's f
    assert not torch.allclose(out.features[0], f)
    out.features[1].sum().backward(retain_graph=True)
    assert torch.equal(f.grad, torch.ones_like(f))
    f.grad = None
    (out.loss_codebook.sum()).backward(retain_graph=True)  # codebook term: no gradient to the encoder
    assert f.grad is None or f.grad.abs().sum() == 0
    assert q.codebook.weight.grad.abs().sum() > 0 and q.phi[0][0].conv.weight.grad.abs().sum() > 0
    q.zero_grad()
    out.loss_commitment.sum().backward()  # commitment term: only to the encoder
    assert f.grad.abs().sum() > 0 and (
        q.codebook.weight.grad is None or q.codebook.weight.grad.abs().sum() == 0
    )


# ---------------------------------------------------------------- level 3: intervals
def test_interval_to_scale_mapping():
    k = scale_for_timestep(torch.arange(100), 100, 4)
    assert (
        k[99] == 0
        and k[75] == 0
        and k[74] == 1
        and k[50] == 1
        and k[49] == 2
        and k[25] == 2
        and k[24] == 3
        and k[0] == 3
    )
    assert k.bincount().tolist() == [25, 25, 25, 25]
    assert scale_for_timestep(torch.arange(10), 10, 1).tolist() == [0] * 10
    with pytest.raises(ValueError, match="timesteps must be in"):
        scale_for_timestep(torch.tensor([100]), 100, 4)


def test_timestep_loss_weights_hand_computed():
    # betas 0.1, 0.2, 0.3 -> alphas 0.9, 0.8, 0.7, alphabar 0.9, 0.72, 0.504, SNR 9, 0.72/0.28, 0.504/0.496
    alphabar = torch.tensor([0.9, 0.72, 0.504])
    snr = torch.tensor([9.0, 0.72 / 0.28, 0.504 / 0.496])
    elbo = torch.tensor(
        [0.1 / (2 * 0.9 * 0.1), 0.2 / (2 * 0.8 * 0.28), 0.3 / (2 * 0.7 * 0.496)]
    )  # 5/9, 25/56, ..
    min_snr = torch.tensor([5.0 / 9.0, 1.0, 1.0])  # min(SNR, 5) / SNR
    cases = {
        ("none", "epsilon"): torch.ones(3),
        ("none", "sample"): torch.ones(3),
        ("elbo", "epsilon"): elbo,
        ("elbo", "sample"): elbo * snr,
        ("min_snr", "epsilon"): min_snr,
        ("min_snr", "sample"): torch.tensor([5.0, 0.72 / 0.28, 0.504 / 0.496]),
    }
    for (weighting, prediction), expected in cases.items():
        got = timestep_loss_weights(alphabar, weighting, prediction, min_snr_gamma=5.0)
        torch.testing.assert_close(got, expected / expected.mean(), msg=f"{weighting}, {prediction}")
        assert got.mean().item() == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"must be one of \('none', 'elbo', 'min_snr'\), got 'snr'"):
        timestep_loss_weights(alphabar, "snr")


def test_diffusion_loss_weighting_scales_each_sample_by_its_timestep_weight():
    batch = synthetic_batch(small_config(), b=4)
    torch.manual_seed(0)
    weights0 = H3DPPolicy(small_config()).state_dict()
    losses, steps = {}, {}
    for weighting in ("none", "min_snr"):
        policy = H3DPPolicy(small_config(diffusion_loss_weighting=weighting, consistency_alpha=0.0))
        policy.load_state_dict(weights0)  # the same weights for both
        policy.model.unet.register_forward_pre_hook(
            lambda _, args, w=weighting: steps.__setitem__(w, args[1])
        )
        torch.manual_seed(3)  # the same noise and timesteps for both
        losses[weighting] = policy.forward(batch, reduction="none")[0]
    t = steps["none"]
    assert torch.equal(t, steps["min_snr"])
    weights = H3DPPolicy(small_config(diffusion_loss_weighting="min_snr")).loss_weights
    assert weights.shape == (100,) and not torch.allclose(weights, torch.ones(100))
    torch.testing.assert_close(losses["min_snr"], losses["none"] * weights[t])
    assert torch.equal(H3DPPolicy(small_config()).loss_weights, torch.ones(100))  # the default: gamma_t = 1
    assert "loss_weights" not in H3DPPolicy(small_config()).state_dict()  # derived, not saved
    with pytest.raises(
        ValueError, match=r"diffusion_loss_weighting must be one of \('none', 'elbo', 'min_snr'\)"
    ):
        small_config(diffusion_loss_weighting="snr")


@pytest.mark.parametrize("copy", [False, True])
def test_restarted_codes_reach_the_ema_only_with_ema_copy_restarted_codes(copy):
    """A restart moves online codes in one step; the EMA's rows follow at once only with the option."""
    torch.manual_seed(0)
    # codes die fast: a code unused for 3 batches (0.6^3 < 0.25) is restarted
    cfg = small_config(dead_code_decay=0.6, dead_code_threshold=0.25, ema_copy_restarted_codes=copy)
    policy = H3DPPolicy(cfg)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    online = policy.model.obs_encoder.quantizer.codebook
    averaged = policy.ema.averaged.obs_encoder.quantizer.codebook
    checked, ever = 0, torch.zeros_like(online.restarted_since_update)
    for step in range(8):
        loss, _ = policy.forward(synthetic_batch(cfg, seed=step))
        opt.zero_grad()
        loss.backward()
        opt.step()
        moved = online.restarted_since_update.clone()
        ever |= moved
        policy.update()
        assert not online.restarted_since_update.any()  # cleared by every update
        if step < 3 or not moved.any():
            continue
        checked += 1
        gap = (averaged.weight[moved] - online.weight[moved]).abs().amax()
        if copy:
            assert gap == 0.0
        else:  # decay > 0 from the second update on: the EMA row is a mix of the old and the new code
            assert gap > 1e-3
    assert checked > 0
    # rows never restarted only differ by the EMA's lag behind a few small optimizer steps
    assert (averaged.weight[~ever] - online.weight[~ever]).abs().amax() < 0.02
    # restarted rows: without the copy the EMA still holds a mix several updates later
    lag = (averaged.weight[ever] - online.weight[ever]).abs().amax()
    assert (lag < 0.02) if copy else (lag > 0.05)


def test_inference_goes_coarse_to_fine_and_ablation_scale_choice():
    cfg = small_config(num_inference_steps=20)
    policy = H3DPPolicy(cfg)
    used = []
    orig = policy._scale_index

    def spy(t, training):
        k = orig(t, training)
        used.append(int(k[0]))
        return k

    policy._scale_index = spy
    batch = synthetic_batch(cfg, b=1)
    policy.generate_actions(batch[RGB], batch[DEPTH], batch[OBS_STATE])
    assert len(used) == 20 and used == sorted(used) and set(used) == {0, 1, 2, 3}

    t = torch.tensor([99, 60, 30, 0])
    assert policy._scale_index(t, training=True).tolist() == [0, 1, 2, 3]
    finest = H3DPPolicy(small_config(train_on_finest_scale_only=True))
    assert finest._scale_index(t, training=True).tolist() == [3, 3, 3, 3]
    assert finest._scale_index(t, training=False).tolist() == [0, 1, 2, 3]  # inference stays hierarchical
    flat = H3DPPolicy(small_config(use_hierarchical_conditioning=False))
    assert flat._scale_index(t, training=False).tolist() == [3, 3, 3, 3]
    single = H3DPPolicy(small_config(use_multiscale=False))
    assert single._scale_index(t, training=False).tolist() == [0, 0, 0, 0]


def test_generate_actions_with_one_fixed_scale():
    """scale=k conditions every step on scale k: finest == the no-hierarchy schedule, coarsest differs."""
    torch.manual_seed(0)
    cfg = small_config(num_inference_steps=8)
    policy = H3DPPolicy(cfg).eval()
    batch = synthetic_batch(cfg, b=2)
    obs = (batch[RGB], batch[DEPTH], batch[OBS_STATE])
    noise = torch.randn(2, cfg.horizon, 4)
    finest = policy.generate_actions(*obs, noise=noise, scale=3)
    coarsest = policy.generate_actions(*obs, noise=noise, scale=0)
    hierarchical = policy.generate_actions(*obs, noise=noise)
    policy.config.use_hierarchical_conditioning = False
    assert torch.equal(policy.generate_actions(*obs, noise=noise), finest)
    assert not torch.allclose(finest, coarsest) and not torch.allclose(hierarchical, finest)
    with pytest.raises(ValueError, match="scale must index one of the 4 active scales, got 4"):
        policy.generate_actions(*obs, noise=noise, scale=4)


# ---------------------------------------------------------------- policy
def test_config_prunes_features_and_picks_camera():
    cfg = small_config()
    H3DPPolicy(cfg)
    assert cfg.camera == CAM and sorted(cfg.input_features) == sorted([RGB, DEPTH, OBS_STATE])


def test_default_sizes_match_the_paper():
    cfg = H3DPConfig(
        input_features={
            RGB: PolicyFeature(FeatureType.VISUAL, (3, 128, 128)),
            DEPTH: PolicyFeature(FeatureType.VISUAL, (1, 128, 128)),
            OBS_STATE: PolicyFeature(FeatureType.STATE, (4,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        device="cpu",
        depth_min=0.5,
        depth_max=2.0,
    )
    policy = H3DPPolicy(cfg)
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    enc = policy.model.obs_encoder
    assert cfg.num_layers == 4 and len(enc.encoder.encoders) == 4 and n(enc.encoder) < 700_000
    assert tuple(enc.quantizer.codebook.weight.shape) == (4, 512, 128)
    assert 1.5e6 < n(policy.model.unet) < 2.5e6
    assert (
        cfg.num_train_timesteps == 100
        and cfg.num_inference_steps == 20
        and cfg.beta_schedule == "squaredcos_cap_v2"
    )
    assert isinstance(policy.noise_scheduler, DPMSolverMultistepScheduler)


@pytest.mark.parametrize(
    "flags",
    [
        {},
        {"use_depth_layering": False},
        {"use_multiscale": False},
        {"use_hierarchical_conditioning": False},
        {"train_on_finest_scale_only": True},
        {"prediction_type": "sample", "noise_scheduler_type": "DDIM"},
    ],
)
def test_forward_backward_and_select_action(flags):
    torch.manual_seed(0)
    cfg = small_config(**flags)
    policy = H3DPPolicy(cfg)
    policy.train()
    batch = synthetic_batch(cfg)
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss)
    loss.backward()
    grads = {name: p.grad for name, p in policy.model.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values()), [
        k for k, g in grads.items() if g is None
    ]
    for key in (
        "loss_diffusion",
        "loss_consistency",
        "vq_reconstruction_mse",
        "codebook_perplexity",
        "codebook_usage",
        "codebook_restarted",
    ):
        assert math.isfinite(info[key])
    assert len([k for k in info if k.startswith("codebook_perplexity_l")]) == cfg.num_layers
    assert 1.0 <= info["codebook_perplexity_min"] <= cfg.codebook_size
    assert policy.model.obs_encoder.quantizer.codebook.weight.shape[0] == (
        1 if flags.get("use_depth_layering") is False else 4
    )
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (3,)
    policy.eval()
    policy.reset()
    obs = {k: v[:, -1] for k, v in batch.items() if k.startswith("observation.")}
    a = policy.select_action(obs)
    assert a.shape == (3, 4) and torch.isfinite(a).all() and a.abs().max() <= 1.0
    assert len(policy._queues["action"]) == cfg.n_action_steps - 1


def test_training_reduces_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    cfg = small_config()
    policy = H3DPPolicy(cfg)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    batch = synthetic_batch(cfg, b=4)
    losses = []
    for _ in range(40):
        torch.manual_seed(1)  # same noise and timesteps every step: a pure fit of one batch
        losses.append(optimizer_step(policy, batch, opt))
    assert losses[-1] < 0.5 * losses[0]
    assert int(policy.ema.num_updates) == 40


def test_ema_is_used_for_inference_and_optimizer_sees_online_weights_only():
    cfg = small_config()
    policy = H3DPPolicy(cfg)
    opt_ids = {id(p) for p in policy.get_optim_params()}
    assert opt_ids == {id(p) for p in policy.model.parameters()}
    assert not any(p.requires_grad for p in policy.ema.averaged.parameters())
    assert policy.inference_model is policy.ema.averaged
    without = H3DPPolicy(small_config(use_ema=False))
    assert without.ema is None and without.inference_model is without.model  # the online weights infer


def test_save_pretrained_from_pretrained_identical_actions(tmp_path):
    torch.manual_seed(0)
    cfg = small_config()
    policy = H3DPPolicy(cfg)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    batch = synthetic_batch(cfg)
    for _ in range(3):
        optimizer_step(policy, batch, opt)
    policy.save_pretrained(tmp_path)
    loaded = H3DPPolicy.from_pretrained(tmp_path)
    assert loaded.config.depth_min == cfg.depth_min and loaded.config.scales == cfg.scales
    assert bool(loaded.model.obs_encoder.quantizer.codebook.initialized)
    sd_a, sd_b = policy.state_dict(), loaded.state_dict()
    assert sd_a.keys() == sd_b.keys() and all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    obs = {k: v[:, -1] for k, v in batch.items() if k.startswith("observation.")}
    out = []
    for p in (policy, loaded):
        p.eval()
        p.reset()
        torch.manual_seed(42)
        out.append(torch.stack([p.select_action(dict(obs)) for _ in range(3)]))
    assert torch.equal(out[0], out[1])
    noise = torch.randn(3, cfg.horizon, 4)
    assert torch.equal(
        policy.predict_action_chunk(_stacked(batch), noise=noise),
        loaded.predict_action_chunk(_stacked(batch), noise=noise),
    )


def _stacked(batch):
    return {k: v for k, v in batch.items() if k.startswith("observation.")}


def test_depth_range_from_dataset_stats():
    stats = {
        DEPTH: {
            "min": torch.tensor([[[0.0]]]),
            "max": torch.tensor([[[5800.0]]]),
            "q01": torch.tensor([[[450.0]]]),
            "q99": torch.tensor([[[2500.0]]]),
        }
    }
    cfg = small_config(depth_min=None, depth_max=None)
    H3DPPolicy(cfg, dataset_stats=stats)
    assert (cfg.depth_min, cfg.depth_max) == (0.0, pytest.approx(5.8))  # mm -> m
    cfg = small_config(depth_min=None, depth_max=None, depth_range_stat="q01_q99")
    H3DPPolicy(cfg, dataset_stats=stats)
    assert (cfg.depth_min, cfg.depth_max) == (pytest.approx(0.45), pytest.approx(2.5))


# ---------------------------------------------------------------- bad input
def test_missing_depth_range_is_explained():
    with pytest.raises(
        ValueError, match=r"--policy.depth_min and --policy.depth_max.*observation.images.corner2_depth"
    ):
        H3DPPolicy(small_config(depth_min=None, depth_max=None))
    with pytest.raises(ValueError, match="set both depth_min and depth_max"):
        small_config(depth_min=0.5, depth_max=None)
    with pytest.raises(ValueError, match="0 <= depth_min < depth_max"):
        small_config(depth_min=2.0, depth_max=1.0)


def test_no_camera_with_depth_partner_is_explained():
    feats = {
        RGB: PolicyFeature(FeatureType.VISUAL, (3, H, W)),
        OBS_STATE: PolicyFeature(FeatureType.STATE, (4,)),
    }
    with pytest.raises(ValueError, match=r"one RGB camera with a depth partner.*found none"):
        H3DPPolicy(small_config(input_features=feats))
    two = {
        **small_config().input_features,
        "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, H, W)),
        "observation.images.top_depth": PolicyFeature(FeatureType.VISUAL, (1, H, W)),
    }
    with pytest.raises(ValueError, match=r"\['corner2', 'top'\].*--policy.camera"):
        H3DPPolicy(small_config(input_features=dict(two)))
    cfg = small_config(input_features=dict(two), camera="top")
    H3DPPolicy(cfg)
    assert sorted(cfg.input_features) == sorted(
        ["observation.images.top", "observation.images.top_depth", OBS_STATE]
    )


def test_wrong_depth_shape_is_explained():
    feats = dict(small_config().input_features)
    feats[DEPTH] = PolicyFeature(FeatureType.VISUAL, (3, H, W))
    with pytest.raises(ValueError, match=r"corner2_depth.*must be \(1, H, W\).*got shape \(3, 32, 32\)"):
        H3DPPolicy(small_config(input_features=feats))


def test_missing_depth_key_in_batch_is_explained():
    cfg = small_config()
    policy = H3DPPolicy(cfg)
    batch = synthetic_batch(cfg)
    del batch[DEPTH]
    with pytest.raises(KeyError, match="observation.images.corner2_depth"):
        policy.forward(batch)
    policy.eval()
    with pytest.raises(KeyError, match="h3dp observation lacks 'observation.images.corner2_depth'"):
        policy.select_action({k: v[:, -1] for k, v in batch.items() if k.startswith("observation.")})


def test_preprocessor_converts_depth_and_rejects_bad_depth():
    from lerobot_flowpolicies.policies.h3dp.processor_h3dp import make_h3dp_pre_post_processors

    cfg = small_config()
    H3DPPolicy(cfg)
    stats = {
        OBS_STATE: {"min": torch.full((4,), -1.0), "max": torch.ones(4)},
        "action": {"min": torch.full((4,), -1.0), "max": torch.ones(4)},
    }
    pre, post = make_h3dp_pre_post_processors(cfg, stats)
    names = [type(s).__name__ for s in pre.steps]
    assert "DepthToMetresStep" in names and names.index("DepthToMetresStep") < names.index(
        "NormalizerProcessorStep"
    )
    assert any(
        isinstance(s, DepthToMetresStep) and s.cameras == [CAM] and s.depth_unit == "mm" for s in pre.steps
    )
    obs = {RGB: torch.rand(3, H, W), DEPTH: torch.full((1, H, W), 1234.0), OBS_STATE: torch.zeros(4)}
    out = pre(dict(obs))
    assert out[DEPTH].shape == (1, 1, H, W) and torch.allclose(out[DEPTH], torch.tensor(1.234))
    assert torch.allclose(out[RGB], obs[RGB][None])  # RGB not normalised
    bad = dict(obs)
    bad[DEPTH] = obs[DEPTH].clone()
    bad[DEPTH][0, 3, 3] = float("nan")
    with pytest.raises(DepthInputError, match=r"corner2_depth.*NaN"):
        pre(bad)
    missing = {k: v for k, v in obs.items() if k != DEPTH}
    with pytest.raises(DepthInputError, match=r"missing depth 'observation.images.corner2_depth'"):
        pre(missing)
    policy = H3DPPolicy(cfg)
    with pytest.raises(ValueError, match="NaN/inf"):
        b = synthetic_batch(cfg)
        b[DEPTH][0, 0, 0, 0, 0] = float("inf")
        policy.forward(b)


# ---------------------------------------------------------------- presets
@pytest.mark.parametrize(
    "name, variant",
    [
        ("h3dp_cpu", None),
        ("h3dp_cpu_no_layering", "no_layering"),
        ("h3dp_cpu_no_multiscale", "no_multiscale"),
        ("h3dp_cpu_no_hierarchy", "no_hierarchy"),
        ("h3dp_cpu_2obs", "2obs"),
        ("h3dp_cpu_96px", "96px"),
        ("h3dp_cpu_sample", "sample_prediction"),
        ("h3dp_cpu_sample_no_layering", "sample_no_layering"),
        ("h3dp_cpu_sample_no_multiscale", "sample_no_multiscale"),
        ("h3dp_cpu_sample_no_hierarchy", "sample_no_hierarchy"),
        ("h3dp_cpu_sample_aloha", "sample_prediction"),
        ("h3dp_cpu_gamma", "gamma_elbo"),
        ("h3dp_cpu_sample_gamma", "sample_gamma_elbo"),
        ("h3dp_cpu_sample_emacopy", "sample_ema_copy"),
    ],
)
def test_presets_are_valid_h3dp_configs(name, variant):
    from lerobot_flowpolicies.bench.presets import resolve_preset

    preset = resolve_preset(name)
    assert preset.policy_type == "h3dp"
    cfg = H3DPConfig(**preset.policy_overrides)
    assert preset.variant == variant
    assert cfg.prediction_type == ("sample" if (variant or "").startswith("sample") else "epsilon")
    assert cfg.use_depth_layering == (not (variant or "").endswith("no_layering"))
    assert cfg.use_multiscale == (not (variant or "").endswith("no_multiscale"))
    assert cfg.use_hierarchical_conditioning == (not (variant or "").endswith("no_hierarchy"))
    assert (cfg.depth_min, cfg.depth_max) == ((0.4, 0.85) if name.endswith("aloha") else (0.5, 2.0))
    assert cfg.diffusion_loss_weighting == ("elbo" if name.endswith("gamma") else "none")
    assert cfg.ema_copy_restarted_codes == name.endswith("emacopy")
    assert json.loads((REPO / "configs" / "policies" / f"{name}.json").read_text())["_comment"]


# ---------------------------------------------------------------- end to end
@pytest.mark.slow
def test_record_train_eval_reload_end_to_end(metaworld_dataset, tiny_training, tmp_path):
    from tests.conftest import METAWORLD_TEST_ENV_ARGS, eval_one_episode

    ckpt = tiny_training(
        "h3dp"
    ).checkpoint  # lerobot-train, 4 steps (shared with the Hub round trip and the resume tests)
    assert (ckpt / "model.safetensors").is_file()
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["type"] == "h3dp" and cfg["camera"] == CAM
    assert sorted(cfg["input_features"]) == sorted([RGB, DEPTH, OBS_STATE])
    assert cfg["scales"] == [[1, 1], [2, 2], [3, 3], [4, 4]]

    eval_one_episode(ckpt, [*METAWORLD_TEST_ENV_ARGS, "--env.episode_length=16"], tmp_path / "eval")

    # reload twice and compare actions on a real dataset frame through the saved preprocessor, same seed
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    policy = H3DPPolicy.from_pretrained(ckpt)
    again = H3DPPolicy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    ds = LeRobotDataset("local/mw_test", root=metaworld_dataset)
    frame = ds[5]
    obs = {k: frame[k][None] for k in (RGB, DEPTH, OBS_STATE)}
    batch = pre(obs)
    assert batch[DEPTH].max() < 20.0  # metres after DepthToMetresStep
    actions = []
    for p in (policy, again):
        p.eval()
        p.reset()
        torch.manual_seed(0)
        actions.append(post(p.select_action(dict(batch))))
    assert torch.equal(actions[0], actions[1]) and torch.isfinite(actions[0]).all()

    # held-out action error by conditioning scale (what the README's h3dp analysis reports)
    from lerobot_flowpolicies.tools.action_eval import held_out_action_error

    res = held_out_action_error(
        ckpt, metaworld_dataset, "local/mw_test", episodes=[1], frame_stride=2, max_frames=6, batch_size=4
    )
    assert res["frames"] == 6 and set(res["action_l1"]) == {"hierarchical", "finest", "coarsest", "zero"}
    assert all(math.isfinite(v) and v > 0 for v in res["action_l1"].values()) and res["weights"] == "ema"
    # the "zero" row by hand: mean |min-max normalised action| over the chunks' real steps (frames 0, 2, .., 10
    # of episode 1; a step before the episode start is padding), with the dataset's own action stats
    episode_1 = LeRobotDataset("local/mw_test", root=metaworld_dataset, episodes=[1])
    recorded = torch.as_tensor(
        np.asarray(episode_1.hf_dataset.with_format("numpy")["action"]), dtype=torch.float64
    )
    stats = episode_1.meta.stats["action"]
    lo, hi = (torch.as_tensor(stats[k], dtype=torch.float64) for k in ("min", "max"))
    # a dimension the expert never varies (min == max) maps to -1, as LeRobot's normaliser divides by its eps
    normalised = torch.where(
        hi > lo, 2 * (recorded - lo) / (hi - lo) - 1, torch.tensor(-1.0, dtype=torch.float64)
    )
    steps = [
        t + d
        for t in range(0, 12, 2)
        for d in policy.config.action_delta_indices
        if 0 <= t + d < len(recorded)
    ]
    zero = float(normalised[steps].abs().mean())
    assert len(steps) == 6 * policy.config.horizon - 1  # one padded step: index -1 of frame 0
    assert res["action_l1"]["zero"] == pytest.approx(zero, rel=1e-5)
    online = held_out_action_error(
        ckpt,
        metaworld_dataset,
        "local/mw_test",
        episodes=[1],
        frame_stride=2,
        max_frames=6,
        batch_size=4,
        weights="online",
    )
    assert online["weights"] == "online" and online["action_l1"]["zero"] == res["action_l1"]["zero"]
    assert online["action_l1"]["hierarchical"] != res["action_l1"]["hierarchical"]  # 4 steps: EMA != online
