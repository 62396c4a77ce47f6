"""H3DP level 1: depth-aware input layering (Lu et al. 2025, Sec. "Depth-aware Layering").

A pixel of depth d goes to layer

    m = floor(-0.5 + 0.5 * sqrt(1 + 4 (N+1)(N+2) (d - d_min) / (d_max - d_min + eps)))   clipped to [0, N].

Writing x = (d - d_min) / (d_max - d_min + eps), layer m covers x in [m(m+1), (m+1)(m+2)) / ((N+1)(N+2)):
the layers get linearly wider with distance (N = 3: 0.1, 0.2, 0.3, 0.4 of the range), so near, small,
manipulated objects are separated more finely than the far background.
"""

from __future__ import annotations

import torch
from torch import Tensor


def layer_index(depth: Tensor, n: int, d_min: float, d_max: float, eps: float = 1e-6) -> Tensor:
    """Layer of every pixel (same shape as ``depth``, long, in [0, n]). Depths outside [d_min, d_max] clip."""
    x = ((depth - d_min) / (d_max - d_min + eps)).clamp(min=0.0)
    m = torch.floor(-0.5 + 0.5 * torch.sqrt(1.0 + 4.0 * (n + 1) * (n + 2) * x))
    return m.clamp(0, n).long()


def layer_boundaries(n: int, d_min: float, d_max: float, eps: float = 1e-6) -> list[float]:
    """Depths where layer m+1 starts, m = 0..n-1 (for docs, plots and tests)."""
    return [d_min + (d_max - d_min + eps) * m * (m + 1) / ((n + 1) * (n + 2)) for m in range(1, n + 1)]


def layer_masks(depth: Tensor, n: int, d_min: float, d_max: float, eps: float = 1e-6) -> Tensor:
    """(..., 1, H, W) metric depth -> (..., n+1, H, W) float {0, 1} masks, one per layer.

    Depth 0 means "no measurement" (DepthToMetresStep keeps holes at 0): such pixels belong to no layer.
    """
    idx = layer_index(depth, n, d_min, d_max, eps)
    layers = torch.arange(n + 1, device=depth.device).view(*([1] * (depth.dim() - 3)), n + 1, 1, 1)
    return ((idx == layers) & (depth > 0)).to(depth.dtype)


def layered_input(
    rgb: Tensor,
    depth: Tensor,
    n: int,
    d_min: float,
    d_max: float,
    eps: float = 1e-6,
    use_layering: bool = True,
    mask_channel: bool = True,
) -> Tensor:
    """RGB (B, 3, H, W) in [0, 1] + metric depth (B, 1, H, W) -> (B, L, C_in, H, W).

    Each layer holds the RGB and the range-normalised depth of its own pixels, zero elsewhere, plus
    (``mask_channel``) its mask, so a black pixel and a masked-out pixel differ. With ``use_layering``
    False (the paper's "w/o layering" ablation) there is one layer: the whole RGB-D image, unmasked
    except for depth holes.
    """
    depth_norm = ((depth - d_min) / (d_max - d_min + eps)).clamp(0.0, 1.0)
    # (B, L, H, W) layer masks, or (B, 1, H, W) for the unlayered ablation
    masks = layer_masks(depth, n, d_min, d_max, eps) if use_layering else (depth > 0).to(depth.dtype)
    m = masks.unsqueeze(2)  # (B, L, 1, H, W)
    chans = [rgb.unsqueeze(1) * m, depth_norm.unsqueeze(1) * m]
    if mask_channel:
        chans.append(m)
    return torch.cat(chans, dim=2)
