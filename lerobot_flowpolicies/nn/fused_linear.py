"""Several Linear layers that read the same input, run as one GEMM over their concatenated weights.

On CPU the small GEMMs of our denoisers cost more in per-call overhead than in arithmetic, so one call
instead of several is faster, and every output element is the same dot product as before. At inference
the concatenation itself is worth keeping: it is cached on the module until one of the weights changes.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def concatenated_weights(linears: list[nn.Linear]) -> tuple[Tensor, Tensor]:
    """Weights and biases stacked along the output dimension (autograd reaches each layer's own)."""
    return torch.cat([lin.weight for lin in linears]), torch.cat([lin.bias for lin in linears])


def cached_concatenated_weights(
    owner: nn.Module, slot: str, linears: list[nn.Linear]
) -> tuple[Tensor, Tensor]:
    """:func:`concatenated_weights`, detached and kept on ``owner`` under ``slot`` until a weight changes.

    For use without autograd. A tensor's storage, version counter, device and dtype identify its values:
    an optimizer step, ``load_state_dict``, an EMA copy or a move each change one of them. The cache is a
    plain attribute, so it is neither a parameter nor in the state dict.
    """
    params = [t for lin in linears for t in (lin.weight, lin.bias)]
    identity = tuple((t.data_ptr(), t._version, t.device, t.dtype) for t in params)
    cached = owner.__dict__.get(slot)
    if cached is None or cached[0] != identity:
        weight, bias = concatenated_weights(linears)
        cached = (identity, weight.detach(), bias.detach())
        owner.__dict__[slot] = cached
    return cached[1], cached[2]
