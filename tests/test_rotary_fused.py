"""Fused q/k/v projections of the rotary attention: the same outputs and gradients as one Linear each, on
fixed inputs (self-attention, a fixed context's keys, the stacks 3dfa uses), and the same state dict."""

import pytest
import torch

from lerobot_flowpolicies.nn.rotary3d import (
    RotaryMultiheadAttention,
    RotaryPositionEncoding3D,
    RotaryTransformer,
)

D, HEADS = 24, 4


def _set_fused(module: torch.nn.Module, fused: bool):
    for m in module.modules():
        if isinstance(m, RotaryMultiheadAttention):
            m.fuse_projections = fused


def _inputs(seed=0, b=2, n=7, s=11):
    g = torch.Generator().manual_seed(seed)
    rotary = RotaryPositionEncoding3D(D, HEADS, max_frequency=3.0)
    x, ctx = torch.randn(b, n, D, generator=g), torch.randn(b, s, D, generator=g)
    x_code, ctx_code = rotary(torch.rand(b, n, 3, generator=g)), rotary(torch.rand(b, s, 3, generator=g))
    pad = torch.zeros(b, s, dtype=torch.bool)
    pad[0, -3:] = True
    return rotary, x, ctx, x_code, ctx_code, pad


@pytest.mark.parametrize("use_rotary", [True, False])
def test_self_attention_fused_equals_unfused_outputs_scores_and_gradients(use_rotary):
    torch.manual_seed(0)
    attn = RotaryMultiheadAttention(D, HEADS)
    rotary, x, _, x_code, _, _ = _inputs()
    pad = torch.zeros(2, 7, dtype=torch.bool)
    pad[1, -2:] = True
    args = (rotary, x_code, x_code) if use_rotary else (None, None, None)
    outs, grads = {}, {}
    for fused in (True, False):
        attn.fuse_projections = fused
        attn.zero_grad()
        out = attn(x, x, x, *args, key_padding_mask=pad)
        out.square().sum().backward()
        outs[fused] = (out, attn(x, x, x, *args, return_scores=True))
        grads[fused] = {n: p.grad.clone() for n, p in attn.named_parameters()}
    torch.testing.assert_close(outs[True][0], outs[False][0], rtol=0, atol=1e-6)
    torch.testing.assert_close(outs[True][1], outs[False][1], rtol=0, atol=1e-6)
    for name in grads[False]:
        torch.testing.assert_close(grads[True][name], grads[False][name], rtol=0, atol=1e-5, msg=name)
    assert sorted(dict(attn.named_parameters())) == [
        f"{p}_proj.{w}" for p in ("k", "out", "q", "v") for w in ("bias", "weight")
    ]


def test_context_keys_fused_equal_unfused_and_distinct_key_value_still_work():
    torch.manual_seed(1)
    attn = RotaryMultiheadAttention(D, HEADS)
    rotary, x, ctx, x_code, ctx_code, pad = _inputs(1)
    attn.fuse_projections = False
    k0, v0 = attn.project_keys(ctx, ctx, rotary, ctx_code)
    out0 = attn(x, ctx, ctx, rotary, x_code, ctx_code, key_padding_mask=pad)
    attn.fuse_projections = True
    k1, v1 = attn.project_keys(ctx, ctx, rotary, ctx_code)
    torch.testing.assert_close(k1, k0, rtol=0, atol=1e-6)
    torch.testing.assert_close(v1, v0, rtol=0, atol=1e-6)
    torch.testing.assert_close(
        attn(x, ctx, ctx, rotary, x_code, ctx_code, key_padding_mask=pad), out0, rtol=0, atol=1e-6
    )
    torch.testing.assert_close(
        attn(x, (k1, v1), None, rotary, x_code, ctx_code, key_padding_mask=pad), out0, rtol=0, atol=1e-6
    )
    value = torch.randn_like(ctx)  # key is not value: no fusion, the plain projections
    k2, v2 = attn.project_keys(ctx, value, rotary, ctx_code)
    torch.testing.assert_close(v2, attn._heads(attn.v_proj(value)))
    torch.testing.assert_close(k2, k0)


@pytest.mark.parametrize("is_self", [True, False])
def test_rotary_stacks_fused_equal_unfused(is_self):
    torch.manual_seed(2)
    stack = RotaryTransformer(
        num_layers=3, d_model=D, num_heads=HEADS, dim_ff=32, dropout=0.0, is_self=is_self
    ).eval()
    rotary, x, ctx, x_code, ctx_code, pad = _inputs(2)
    for layer in stack.layers:  # non-zero AdaLN so the conditioning takes part
        for ada in (layer.attn_adaln, layer.ffn_adaln):
            torch.nn.init.normal_(ada.modulation[-1].weight, std=0.1)
    cond = torch.randn(2, D)
    results = {}
    for fused in (True, False):
        _set_fused(stack, fused)
        with torch.no_grad():
            if is_self:
                seq_pad = torch.zeros(2, 7, dtype=torch.bool)
                seq_pad[0, -1] = True
                results[fused] = (
                    stack(x, rotary, x_code, padding_mask=seq_pad, cond=cond),
                    stack(x, rotary, x_code, padding_mask=seq_pad, cond=cond, num_outputs=3),
                )
            else:
                kv = stack.precompute_context(ctx, rotary, ctx_code)
                results[fused] = (
                    stack(x, rotary, x_code, ctx, ctx_code, pad, cond),
                    stack(x, rotary, x_code, ctx, ctx_code, pad, cond, context_kv=kv),
                )
    for new, old in zip(results[True], results[False], strict=True):
        torch.testing.assert_close(new, old, rtol=0, atol=1e-6)


def _stack_and_inputs(is_self: bool, seed: int = 3):
    torch.manual_seed(seed)
    stack = RotaryTransformer(
        num_layers=2, d_model=D, num_heads=HEADS, dim_ff=32, dropout=0.0, is_self=is_self
    ).eval()
    for layer in stack.layers:  # non-zero AdaLN so the conditioning takes part
        for ada in (layer.attn_adaln, layer.ffn_adaln):
            torch.nn.init.normal_(ada.modulation[-1].weight, std=0.1)
    return stack, *_inputs(seed), torch.randn(2, D)


def _set_cached(module: torch.nn.Module, cached: bool):
    for m in module.modules():
        if isinstance(m, RotaryMultiheadAttention):
            m.cache_fused_weights = cached


@pytest.mark.parametrize("is_self", [True, False])
def test_cached_fused_weights_give_the_same_bytes_and_follow_every_weight_change(is_self):
    stack, rotary, x, ctx, x_code, ctx_code, pad, cond = _stack_and_inputs(is_self)
    seq_pad = pad[:, -x.shape[1] :] if is_self else pad

    def run(cached: bool) -> torch.Tensor:
        _set_cached(stack, cached)
        with torch.inference_mode():
            if is_self:
                return stack(x, rotary, x_code, padding_mask=seq_pad, cond=cond)
            return stack(x, rotary, x_code, ctx, ctx_code, pad, cond)

    before = run(False)
    assert torch.equal(run(True), before) and torch.equal(run(True), before)  # filled, then read
    attn = stack.layers[0].attn
    with torch.no_grad():  # an in-place update (an optimizer step, an EMA copy) bumps the version
        attn.k_proj.weight.mul_(0.5)
    after_step = run(True)
    assert not torch.equal(after_step, before) and torch.equal(after_step, run(False))
    state = {k: v + 0.01 for k, v in stack.state_dict().items()}
    stack.load_state_dict(state)
    assert torch.equal(run(True), run(False)) and not torch.equal(run(True), after_step)
    # with autograd on, nothing is cached: gradients reach the layers' own weights
    _set_cached(stack, True)
    out = (
        stack(x, rotary, x_code, padding_mask=seq_pad, cond=cond)
        if is_self
        else stack(x, rotary, x_code, ctx, ctx_code, pad, cond)
    )
    out.square().sum().backward()
    assert attn.k_proj.weight.grad is not None and attn.v_proj.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("is_self", [True, False])
def test_a_padding_mask_with_nothing_to_mask_gives_the_bytes_of_no_mask(is_self, monkeypatch):
    """The stacks drop an all-False mask (the faster unmasked kernel): outputs and gradients unchanged."""
    from lerobot_flowpolicies.nn import rotary3d

    masks_seen = []
    sdpa = rotary3d.F.scaled_dot_product_attention

    def spy(*args, attn_mask=None, **kwargs):
        masks_seen.append(attn_mask)
        return sdpa(*args, attn_mask=attn_mask, **kwargs)

    monkeypatch.setattr(rotary3d.F, "scaled_dot_product_attention", spy)
    stack, rotary, x, ctx, x_code, ctx_code, pad, cond = _stack_and_inputs(is_self, seed=4)
    stack.train()  # dropout is 0: training mode, with gradients
    n_keys = x.shape[1] if is_self else ctx.shape[1]
    results = []
    for mask in (torch.zeros(2, n_keys, dtype=torch.bool), None):
        stack.zero_grad()
        if is_self:
            out = stack(x, rotary, x_code, padding_mask=mask, cond=cond)
        else:
            out = stack(x, rotary, x_code, ctx, ctx_code, mask, cond)
        out.square().sum().backward()
        results.append((out.detach(), [p.grad.clone() for p in stack.parameters() if p.grad is not None]))
    (out_masked, grads_masked), (out_plain, grads_plain) = results
    assert masks_seen and all(m is None for m in masks_seen)  # the all-False mask never reached attention
    assert torch.equal(out_masked, out_plain)
    assert len(grads_masked) == len(grads_plain) > 0
    assert all(torch.equal(a, b) for a, b in zip(grads_masked, grads_plain, strict=True))
    # a mask that hides something still reaches attention and changes the result
    masks_seen.clear()
    real = pad[:, -x.shape[1] :] if is_self else pad
    with torch.no_grad():
        if is_self:
            out_real = stack(x, rotary, x_code, padding_mask=real, cond=cond)
        else:
            out_real = stack(x, rotary, x_code, ctx, ctx_code, real, cond)
    assert all(m is not None for m in masks_seen) and not torch.equal(out_real, out_plain)
