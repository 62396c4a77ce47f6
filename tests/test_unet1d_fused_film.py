"""The U-Net's fused FiLM (inference): the same outputs as one Linear per residual block, on fixed inputs;
the cached weights follow in-place updates and copies; training keeps the per-block Linears."""

import copy

import torch

from lerobot_flowpolicies.nn.unet1d import ConditionalUnet1d


def _unet_and_inputs(seed=0):
    torch.manual_seed(seed)
    unet = ConditionalUnet1d(
        input_dim=4,
        global_cond_dim=10,
        down_dims=(16, 32, 64),
        kernel_size=3,
        n_groups=4,
        timestep_embed_dim=8,
    )
    x, t, cond = torch.randn(3, 8, 4), torch.tensor([0, 5, 99]), torch.randn(3, 10)
    return unet, x, t, cond


def _both(unet, *args):
    out = {}
    for fused in (True, False):
        unet.fuse_film = fused
        with torch.no_grad():
            out[fused] = unet(*args)
    del unet.fuse_film  # back to the class default
    return out[True], out[False]


def test_fused_film_equals_one_linear_per_block():
    unet, x, t, cond = _unet_and_inputs()
    fused, plain = _both(unet, x, t, cond)
    torch.testing.assert_close(fused, plain, rtol=0, atol=1e-6)
    assert len(unet._residual_blocks()) == 12  # 2 per level down (3), 2 mid, 2 per level up (2)
    with torch.inference_mode():
        torch.testing.assert_close(
            unet(x, torch.tensor(7), cond), _both(unet, x, torch.tensor(7), cond)[1], rtol=0, atol=1e-6
        )


def test_fused_film_cache_follows_weight_updates_and_copies():
    unet, x, t, cond = _unet_and_inputs(1)
    _both(unet, x, t, cond)  # fills the cache
    with torch.no_grad():
        unet.mid[0].film[1].weight.mul_(3.0)  # an in-place update (optimizer step, EMA, load_state_dict)
    fused, plain = _both(unet, x, t, cond)
    torch.testing.assert_close(fused, plain, rtol=0, atol=1e-6)
    clone = copy.deepcopy(unet)
    with torch.no_grad():
        clone.up[1][0].film[1].bias.add_(0.5)
    fused_c, plain_c = _both(clone, x, t, cond)
    torch.testing.assert_close(fused_c, plain_c, rtol=0, atol=1e-6)
    assert not torch.allclose(fused_c, fused)  # the copy's own weights, not the original's cache
    assert not any("film_cache" in k for k in unet.state_dict())


def test_training_uses_the_per_block_linears():
    unet, x, t, cond = _unet_and_inputs(2)
    unet.zero_grad()
    unet(x, t, cond).square().sum().backward()  # grad enabled: no fusion, ordinary autograd
    assert all(
        block.film[1].weight.grad is not None and block.film[1].weight.grad.abs().sum() > 0
        for block in unet._residual_blocks()
    )
    assert "_film_cache" not in unet.__dict__
