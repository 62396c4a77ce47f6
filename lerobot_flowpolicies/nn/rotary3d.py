"""3D rotary relative position encoding and the attention layers that use it (3D FlowMatch Actor).

Rotary encoding rotates pairs of query/key channels by angles proportional to the token's x, y or z
coordinate (metres). The dot product of a rotated query at p and a rotated key at p' then depends
only on p - p', so attention is invariant to a common translation of the whole scene.

Channel layout. 3DFA (Gkanatsios et al., 2025) splits the model width into three equal blocks
(x, y, z), each with geometric frequencies base^(-j/n), and rotates q/k over the full width before
splitting heads. With width 120 and 8 heads a head is 15 channels, so some rotation pairs straddle
two heads and those heads lose the relative property. Here the pairs are laid out head by head
(each head keeps floor(head_dim / 2) pairs, an odd channel is left unrotated), then assigned to the
axes in the same contiguous x | y | z order with the same per-axis frequencies, so every head is
exactly relative.

Layers follow the authors' post-norm design: ``x = LN(x + Attn(AdaLN(x)))``, ``x = LN(x + FFN(AdaLN(x)))``,
AdaLN being a zero-initialised scale/shift from a conditioning vector (flow time + proprioception).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_flowpolicies.nn.fused_linear import cached_concatenated_weights, concatenated_weights


class RotaryPositionEncoding3D(nn.Module):
    """xyz (B, N, 3) -> code (cos, signed sin), each (B, N, d_model), laid out per head (module docstring).

    The sin half carries the rotate-half sign of each channel already, so applying a code is one
    gather and two multiplies (`rotate`), the hot path of every attention layer.
    """

    def __init__(self, d_model: int, num_heads: int, base: float = 10000.0, max_frequency: float = 1.0):
        super().__init__()
        if max_frequency <= 0:
            raise ValueError(f"max_frequency must be > 0 radians per metre, got {max_frequency}")
        if d_model % num_heads:
            raise ValueError(f"d_model={d_model} must be divisible by num_heads={num_heads}")
        head_dim = d_model // num_heads
        pairs_per_head = head_dim // 2
        if pairs_per_head == 0:
            raise ValueError(f"head dim {head_dim} is too small for rotary encoding (need >= 2 channels)")
        self.d_model, self.num_heads, self.head_dim = d_model, num_heads, head_dim
        n_pairs = num_heads * pairs_per_head
        n_xy = n_pairs // 3
        counts = (n_xy, n_xy, n_pairs - 2 * n_xy)
        axis = torch.cat([torch.full((c,), a, dtype=torch.long) for a, c in enumerate(counts)])
        # per axis max_frequency * base^(-j/n): 1 rad/m at the top is the authors' (a 1 cm offset turns a
        # pair by 0.01 rad); a higher top frequency lets attention tell apart points a few cm apart
        freq = torch.cat(
            [max_frequency * base ** (-torch.arange(c, dtype=torch.float32) / max(c, 1)) for c in counts]
        )
        # channel indices of the two members of each pair (within-head, adjacent)
        head = torch.arange(n_pairs) // pairs_per_head
        local = torch.arange(n_pairs) % pairs_per_head
        first = head * head_dim + 2 * local
        # partner channel for the rotate-half trick (its sign lives in the code's sin); unpaired
        # channels map to themselves with sin = 0
        partner = torch.arange(d_model)
        partner[first], partner[first + 1] = first + 1, first
        self.register_buffer("partner", partner, persistent=False)
        # the same layout per channel, so a code is one gather + cos + sin (no scatter): both members of
        # a pair share its axis and frequency; unpaired channels get frequency 0 (angle 0) and sign 0
        channel_axis = torch.zeros(d_model, dtype=torch.long)
        channel_freq = torch.zeros(d_model)
        channel_sign = torch.zeros(d_model)
        for member, sign in ((first, -1.0), (first + 1, 1.0)):
            channel_axis[member], channel_freq[member], channel_sign[member] = axis, freq, sign
        self.register_buffer("channel_axis", channel_axis, persistent=False)
        self.register_buffer("channel_freq", channel_freq, persistent=False)
        self.register_buffer("channel_sign", channel_sign, persistent=False)

    @torch.no_grad()
    def forward(self, xyz: Tensor) -> tuple[Tensor, Tensor]:
        if xyz.shape[-1] != 3:
            raise ValueError(f"rotary positions must be (..., 3) xyz, got shape {tuple(xyz.shape)}")
        angle = xyz.float().index_select(-1, self.channel_axis) * self.channel_freq  # (..., d_model)
        return torch.cos(angle), torch.sin(angle) * self.channel_sign

    def rotate(self, x: Tensor, code: tuple[Tensor, Tensor]) -> Tensor:
        """Apply the rotation to channels of x (B, N, d_model)."""
        cos, signed_sin = code
        return x * cos.to(x.dtype) + x.index_select(-1, self.partner) * signed_sin.to(x.dtype)


class AdaLN(nn.Module):
    """Scale/shift from a conditioning vector, zero-initialised so a fresh layer is the identity."""

    def __init__(self, d_model: int):
        super().__init__()
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 2 * d_model))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        scale, shift = self.modulation(cond).chunk(2, dim=-1)
        return x * (1 + scale[:, None]) + shift[:, None]


class RotaryMultiheadAttention(nn.Module):
    """Multi-head attention whose q/k are rotated by the 3D positions of their tokens."""

    # One GEMM for the projections that share an input (q, k, v in self-attention; k, v of a context)
    # instead of two or three: the same weights, the same outputs, fewer calls on CPU, where these
    # 120-wide GEMMs are call-overhead bound (docs/speed.md). False: one Linear per projection.
    fuse_projections: bool = True
    # Without autograd (inference), the concatenated weights are kept until a weight changes, instead of
    # being concatenated again in every call. Same bytes; no gain measurable on a 3dfa chunk (docs/speed.md).
    cache_fused_weights: bool = True

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        self.num_heads = num_heads
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def forward(
        self,
        query: Tensor,
        key: Tensor,
        value: Tensor,
        rotary: RotaryPositionEncoding3D | None = None,
        query_code: tuple[Tensor, Tensor] | None = None,
        key_code: tuple[Tensor, Tensor] | None = None,
        key_padding_mask: Tensor | None = None,
        return_scores: bool = False,
    ):
        """key_padding_mask (B, S) is True where a key must be ignored (LeRobot/PyTorch convention).

        ``key`` may instead be the ``(k, v)`` pair :meth:`project_keys` returned (``value`` is then ignored).
        """
        rotate = rotary is not None and query_code is not None and key_code is not None
        if self.fuse_projections and query is key and key is value:  # self-attention: one GEMM for q, k, v
            q, k, v = self._projections(query, (self.q_proj, self.k_proj, self.v_proj))
            k, v = self._heads(rotary.rotate(k, key_code) if rotate else k), self._heads(v)
        else:
            q = self.q_proj(query)
            k, v = (
                key
                if isinstance(key, tuple)
                else self.project_keys(key, value, rotary if rotate else None, key_code)
            )
        if rotate:
            q = rotary.rotate(q, query_code)
        b, n_q, d = q.shape
        h = self.num_heads
        q = self._heads(q)
        mask = None
        if key_padding_mask is not None:
            mask = (~key_padding_mask)[:, None, None, :]
        if return_scores:
            return torch.einsum("bhqd,bhkd->bhqk", q, k) / math.sqrt(d // h)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out_proj(out.transpose(1, 2).reshape(b, n_q, d))

    def project_keys(
        self,
        key: Tensor,
        value: Tensor,
        rotary: RotaryPositionEncoding3D | None = None,
        key_code: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Rotated keys and values in head layout (B, heads, S, head_dim): reusable while the context is fixed."""
        if self.fuse_projections and key is value:
            k, v = self._projections(key, (self.k_proj, self.v_proj))
        else:
            k, v = self.k_proj(key), self.v_proj(value)
        if rotary is not None and key_code is not None:
            k = rotary.rotate(k, key_code)
        return self._heads(k), self._heads(v)

    def _projections(self, x: Tensor, layers: tuple[nn.Linear, ...]) -> tuple[Tensor, ...]:
        """``tuple(layer(x) for layer in layers)`` as one GEMM (gradients reach each layer's own weights)."""
        if torch.is_grad_enabled() or not self.cache_fused_weights:
            weight, bias = concatenated_weights(list(layers))
        else:
            weight, bias = cached_concatenated_weights(self, f"_fused_cache_{len(layers)}", list(layers))
        return F.linear(x, weight, bias).split([layer.out_features for layer in layers], dim=-1)

    def _heads(self, x: Tensor) -> Tensor:
        """(B, N, d_model) -> (B, heads, N, head_dim); ``reshape``: a split of a fused GEMM is not viewable."""
        b, n, d = x.shape
        return x.reshape(b, n, self.num_heads, d // self.num_heads).transpose(1, 2)


class RotaryAttentionLayer(nn.Module):
    """Post-norm attention + feed-forward block with optional AdaLN and 3D rotary positions."""

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        dim_ff: int,
        dropout: float = 0.1,
        use_adaln: bool = True,
        is_self: bool = False,
        attention_dropout: float | None = None,
    ):
        """``attention_dropout`` (None: ``dropout``) drops attention weights; on CPU any value > 0 sends
        attention to PyTorch's unfused kernel, several times slower than the fused one."""
        super().__init__()
        self.is_self = is_self
        self.attn = RotaryMultiheadAttention(
            d_model, num_heads, dropout if attention_dropout is None else attention_dropout
        )
        self.attn_dropout = nn.Dropout(dropout)
        self.attn_norm = nn.LayerNorm(d_model)
        self.attn_adaln = AdaLN(d_model) if use_adaln else None
        self.ffn = nn.Sequential(
            nn.Linear(d_model, dim_ff),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(dim_ff, d_model),
            nn.Dropout(dropout),
        )
        self.ffn_norm = nn.LayerNorm(d_model)
        self.ffn_adaln = AdaLN(d_model) if use_adaln else None

    def forward(
        self,
        x,
        context,
        rotary,
        x_code,
        context_code,
        context_padding_mask=None,
        cond=None,
        num_outputs: int | None = None,
    ):
        """``context`` may be this layer's precomputed ``(k, v)`` (cross-attention only); a self-attention
        layer given ``num_outputs`` returns only the first that many tokens (all still serve as keys)."""
        q = x if self.attn_adaln is None or cond is None else self.attn_adaln(x, cond)
        if self.is_self:
            # only the kept tokens query; all of them stay keys
            query, query_code = q, x_code
            if num_outputs is not None:
                x, query, query_code = (
                    x[:, :num_outputs],
                    q[:, :num_outputs],
                    tuple(c[:, :num_outputs] for c in x_code),
                )
            attended = self.attn(
                query, q, q, rotary, query_code, x_code, key_padding_mask=context_padding_mask
            )
        else:  # the authors modulate only the queries in cross-attention
            attended = self.attn(
                q, context, context, rotary, x_code, context_code, key_padding_mask=context_padding_mask
            )
        x = self.attn_norm(x + self.attn_dropout(attended))
        h = x if self.ffn_adaln is None or cond is None else self.ffn_adaln(x, cond)
        return self.ffn_norm(h + self.ffn(h))


class RotaryTransformer(nn.Module):
    """A stack of :class:`RotaryAttentionLayer` (self-attention when ``is_self``, else cross-attention)."""

    def __init__(
        self,
        num_layers: int,
        d_model: int,
        num_heads: int,
        dim_ff: int | None = None,
        dropout: float = 0.1,
        use_adaln: bool = True,
        is_self: bool = False,
        attention_dropout: float | None = None,
    ):
        super().__init__()
        self.is_self = is_self
        self.layers = nn.ModuleList(
            RotaryAttentionLayer(
                d_model, num_heads, dim_ff or d_model, dropout, use_adaln, is_self, attention_dropout
            )
            for _ in range(num_layers)
        )

    def precompute_context(
        self, context: Tensor, rotary: RotaryPositionEncoding3D, context_code: tuple[Tensor, Tensor]
    ) -> list[tuple[Tensor, Tensor]]:
        """Every cross-attention layer's keys/values of a fixed context, for ``forward(context_kv=...)``.

        Why: the scene does not change across the denoising steps of one chunk, so its key/value
        projections (most of a cross-attention layer's work when the scene has many tokens) need
        computing once per chunk instead of once per step.
        """
        if self.is_self:
            raise ValueError("precompute_context is for cross-attention stacks (is_self=False)")
        return [layer.attn.project_keys(context, context, rotary, context_code) for layer in self.layers]

    def forward(
        self,
        x,
        rotary,
        x_code,
        context=None,
        context_code=None,
        padding_mask=None,
        cond=None,
        context_kv: list[tuple[Tensor, Tensor]] | None = None,
        num_outputs: int | None = None,
    ):
        """``padding_mask`` masks the keys: the context tokens (cross) or x's own tokens (self).

        ``num_outputs`` (self-attention): return only the first that many tokens; the last layer then
        computes no queries, output projection or FFN for the others (they remain keys and values),
        the same result as slicing the full output.
        """
        if num_outputs is not None and not self.is_self:
            raise ValueError("num_outputs is for self-attention stacks (is_self=True)")
        if padding_mask is not None and not padding_mask.any():
            # nothing to mask: attention without a mask gives the same bytes, and its CPU kernel is
            # 12-16% faster at the sizes of a 3dfa denoising pass (quiet microbenchmark, docs/speed.md)
            padding_mask = None
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(
                x,
                context if context_kv is None else context_kv[i],
                rotary,
                x_code,
                context_code,
                padding_mask,
                cond,
                num_outputs if i == last else None,
            )
        return x
