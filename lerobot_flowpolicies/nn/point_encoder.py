"""DP3-style PointNet point-cloud encoder, extended to return per-point local features.

DP3 (Ze et al., 2024) encodes a cropped, FPS-sampled cloud with a per-point MLP 3->64->128->256
(Linear + LayerNorm + ReLU), a max-pool over points and a Linear + LayerNorm projection to a compact
global feature (64-D). 3D FDP reuses that encoder and also reads the 256-D per-point features
before the pool, to describe the neighbourhood of each flow query point. Written for any policy in
this package: it takes (..., N, C) clouds with any leading dims and an optional validity mask.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


class PointNetEncoder(nn.Module):
    """Per-point MLP + max-pool + projection (DP3's `PointNetEncoderXYZ`, optionally with rgb).

    Args:
        in_channels: 3 for xyz, 6 for xyz + rgb (the cloud's first ``in_channels`` channels are used).
        hidden_dims: widths of the per-point MLP layers (DP3: 64, 128, 256).
        out_dim: size of the projected global feature (DP3: 64).
        use_layernorm: LayerNorm after each per-point Linear (DP3 default; stabilises training on
            unnormalised metric xyz).
        final_norm: LayerNorm after the global projection (DP3 default).
    """

    def __init__(
        self,
        in_channels: int = 3,
        hidden_dims: Sequence[int] = (64, 128, 256),
        out_dim: int = 64,
        use_layernorm: bool = True,
        final_norm: bool = True,
    ):
        super().__init__()
        if in_channels < 1 or not hidden_dims:
            raise ValueError(
                f"PointNetEncoder needs in_channels >= 1 and hidden dims, got {in_channels}, {hidden_dims}"
            )
        layers: list[nn.Module] = []
        prev = in_channels
        for width in hidden_dims:
            layers += [
                nn.Linear(prev, width),
                nn.LayerNorm(width) if use_layernorm else nn.Identity(),
                nn.ReLU(),
            ]
            prev = width
        self.mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(
            nn.Linear(prev, out_dim), nn.LayerNorm(out_dim) if final_norm else nn.Identity()
        )
        self.in_channels = in_channels
        self.local_dim = prev
        self.out_dim = out_dim

    def forward(self, points: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """points (..., N, C >= in_channels), mask (..., N) of real points -> (global (..., out_dim), local (..., N, local_dim)).

        Padded points (mask False) are left out of the max-pool; their local features are still returned.
        """
        if points.shape[-1] < self.in_channels:
            raise ValueError(
                f"point cloud has {points.shape[-1]} channels per point, the encoder needs >= {self.in_channels} "
                f"(xyz{' + rgb' if self.in_channels >= 6 else ''}); got shape {tuple(points.shape)}"
            )
        local = self.mlp(points[..., : self.in_channels])
        pooled_input = local if mask is None else local.masked_fill(~mask[..., None].bool(), float("-inf"))
        pooled = pooled_input.max(dim=-2).values
        if mask is not None:  # a cloud with no valid point pools to zeros, not -inf
            pooled = torch.where(torch.isfinite(pooled), pooled, torch.zeros_like(pooled))
        return self.projection(pooled), local


def knn_indices(queries: Tensor, points: Tensor, k: int, mask: Tensor | None = None) -> Tensor:
    """Indices (B, M, k) of the k nearest ``points`` (B, N, 3) to each query (B, M, 3), nearest first.

    Padded points (mask False) are pushed to the end; ties break by lower index (torch.topk order).
    """
    if k > points.shape[1]:
        raise ValueError(f"k={k} nearest neighbours requested from a cloud of {points.shape[1]} points")
    dist = torch.cdist(queries[..., :3].float(), points[..., :3].float())  # (B, M, N)
    if mask is not None:
        dist = dist.masked_fill(~mask[:, None, :].bool(), float("inf"))
    return dist.topk(k, dim=-1, largest=False, sorted=True).indices


def gather_query_features(
    queries: Tensor,
    points: Tensor,
    local_features: Tensor,
    k: int = 16,
    pooling: str = "max",
    mask: Tensor | None = None,
) -> Tensor:
    """Pool the per-point features of each query's k nearest cloud points -> (B, M, C).

    queries (B, M, 3), points (B, N, >=3), local_features (B, N, C). ``pooling`` is "max" (PointNet's
    symmetric function: keeps the strongest local evidence, e.g. a handle edge) or "mean".
    """
    if pooling not in ("max", "mean"):
        raise ValueError(f"query pooling must be 'max' or 'mean', got {pooling!r}")
    idx = knn_indices(queries, points, k, mask)  # (B, M, k)
    batch, num_queries, _ = idx.shape
    num_points, channels = local_features.shape[1:]
    # flat index_select: an expanded (B, M*k, C) gather index would cost C times more memory
    flat = (idx + torch.arange(batch, device=idx.device)[:, None, None] * num_points).reshape(-1)
    neighbours = local_features.reshape(batch * num_points, channels).index_select(0, flat)
    neighbours = neighbours.reshape(batch, num_queries, k, channels)
    # max() rather than amax(): its backward is cheaper
    return neighbours.max(dim=2).values if pooling == "max" else neighbours.mean(dim=2)
