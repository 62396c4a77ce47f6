"""The conditional 1D U-Net shared by 3dfdp and h3dp: shapes, hand-computed pieces, and where the
condition and the timestep enter (FiLM in every residual block)."""

import math

import pytest
import torch

from lerobot_flowpolicies.nn.unet1d import ConditionalResidualBlock1d, ConditionalUnet1d, SinusoidalPosEmb


def _net(input_dim=3, cond=5, down_dims=(8, 16), seed=0) -> ConditionalUnet1d:
    torch.manual_seed(seed)
    return ConditionalUnet1d(
        input_dim, cond, down_dims=down_dims, kernel_size=3, n_groups=4, timestep_embed_dim=8
    )


def _inputs(batch=3, horizon=8, input_dim=3, cond=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(batch, horizon, input_dim, generator=g),
        torch.tensor([0, 17, 99][:batch]),
        torch.randn(batch, cond, generator=g),
    )


def test_timestep_embedding_hand_computed():
    # dim 4: two frequencies exp(-log(10000) * k / (2 - 1)) = 1 and 1e-4; [sin(f t), cos(f t)]
    emb = SinusoidalPosEmb(4)(torch.tensor([0.0, 2.0]))
    expected = torch.tensor(
        [[0.0, 0.0, 1.0, 1.0], [math.sin(2.0), math.sin(2e-4), math.cos(2.0), math.cos(2e-4)]]
    )
    torch.testing.assert_close(emb, expected)


@pytest.mark.parametrize(("down_dims", "horizon"), [((8,), 5), ((8, 16), 8), ((8, 16, 16), 16)])
def test_output_has_the_input_shape_and_horizons_must_divide(down_dims, horizon):
    net = _net(down_dims=down_dims)
    x, t, cond = _inputs(horizon=horizon)
    assert net(x, t, cond).shape == x.shape
    assert net.downsample_factor == 2 ** (len(down_dims) - 1)
    if net.downsample_factor > 1:
        bad = horizon + 1
        with pytest.raises(ValueError, match=rf"horizon {bad} must be divisible by {net.downsample_factor}"):
            net(torch.zeros(1, bad, 3), t[:1], cond[:1])


def test_scalar_timestep_equals_the_same_value_per_sample():
    net = _net()
    x, _, cond = _inputs()
    torch.testing.assert_close(
        net(x, torch.tensor(17), cond), net(x, torch.full((3,), 17), cond), rtol=0, atol=0
    )


def test_samples_do_not_see_each_other():
    """GroupNorm, not BatchNorm: each sample's output depends on its own inputs only."""
    net = _net()
    x, t, cond = _inputs()
    together = net(x, t, cond)
    for i in range(3):
        torch.testing.assert_close(
            together[i : i + 1], net(x[i : i + 1], t[i : i + 1], cond[i : i + 1]), atol=1e-6, rtol=1e-5
        )


def test_condition_and_timestep_each_change_the_output():
    net = _net()
    x, t, cond = _inputs()
    base = net(x, t, cond)
    other_cond = cond.clone()
    other_cond[1] += 1.0
    moved = net(x, t, other_cond)
    assert (moved[1] - base[1]).abs().max() > 1e-3  # sample 1 follows its condition ...
    torch.testing.assert_close(
        moved[[0, 2]], base[[0, 2]], atol=1e-6, rtol=1e-5
    )  # ... and only sample 1 moves
    other_t = t.clone()
    other_t[2] = 50
    assert (net(x, other_t, cond)[2] - base[2]).abs().max() > 1e-3


def test_with_film_zeroed_the_output_ignores_condition_and_timestep():
    """The condition's only way in is FiLM: zero every FiLM projection and nothing of it is left."""
    net = _net()
    for module in net.modules():
        if isinstance(module, ConditionalResidualBlock1d):
            torch.nn.init.zeros_(module.film[1].weight)
            torch.nn.init.zeros_(module.film[1].bias)
    x, t, cond = _inputs()
    base = net(x, t, cond)
    torch.testing.assert_close(net(x, torch.tensor([5, 60, 1]), 10 * torch.randn(3, 5)), base, rtol=0, atol=0)


def test_film_scales_and_shifts_the_first_convolutions_output():
    """block(x, c) = conv2(conv1(x) * (1 + scale) + bias) + residual(x), (scale, bias) = Linear(Mish(c))."""
    torch.manual_seed(0)
    block = ConditionalResidualBlock1d(2, 4, cond_dim=3, kernel_size=3, n_groups=2)
    linear = block.film[1]
    torch.nn.init.zeros_(linear.weight)
    with torch.no_grad():
        linear.bias.copy_(torch.tensor([0.5, -1.0, 0.0, 2.0, 0.1, 0.2, 0.3, 0.4]))  # 4 scales, then 4 biases
    x = torch.randn(2, 2, 6)
    out = block(x, torch.randn(2, 3))
    scale = torch.tensor([0.5, -1.0, 0.0, 2.0]).view(1, 4, 1)
    bias = torch.tensor([0.1, 0.2, 0.3, 0.4]).view(1, 4, 1)
    expected = block.conv2(block.conv1(x) * (1 + scale) + bias) + block.residual(x)
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    assert isinstance(
        block.residual, torch.nn.Conv1d
    )  # 2 -> 4 channels: a 1x1 projection, identity otherwise
    assert isinstance(ConditionalResidualBlock1d(4, 4, 3, n_groups=2).residual, torch.nn.Identity)


def test_every_parameter_gets_a_gradient():
    """Nothing is built and left unused (DDP would need find_unused_parameters)."""
    net = _net(down_dims=(8, 16, 16))
    x, t, cond = _inputs(horizon=16)
    net(x, t, cond).square().mean().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, missing
