"""Conditional 1D temporal U-Net (Diffusion Policy / DP3 style), shared by 3dfdp and h3dp.

The condition enters every residual block through FiLM (per-channel scale and bias), which is how
Diffusion Policy and DP3 condition their denoisers on the observation feature.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from lerobot_flowpolicies.nn.fused_linear import cached_concatenated_weights


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        freqs = torch.exp(
            torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000) / (half - 1))
        )
        args = t.float()[:, None] * freqs[None]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int = 8):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(min(n_groups, out_ch), out_ch),
            nn.Mish(),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.block(x)


class ConditionalResidualBlock1d(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel_size: int = 5, n_groups: int = 8):
        super().__init__()
        self.conv1 = Conv1dBlock(in_ch, out_ch, kernel_size, n_groups)
        self.conv2 = Conv1dBlock(out_ch, out_ch, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_ch))
        self.residual = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()
        self.out_ch = out_ch

    def forward(self, x: Tensor, cond: Tensor, film: Tensor | None = None) -> Tensor:
        """``film``: this block's ``self.film(cond)``, when the U-Net computed every block's at once."""
        h = self.conv1(x)
        scale, bias = (self.film(cond) if film is None else film).unsqueeze(-1).chunk(2, dim=1)
        h = self.conv2(h * (1 + scale) + bias)
        return h + self.residual(x)


class ConditionalUnet1d(nn.Module):
    """Denoiser over (B, T, D) sequences conditioned on a global vector (B, cond_dim) and timestep.

    ``down_dims`` sets width and depth; horizons must be divisible by 2 ** (len(down_dims) - 1).
    """

    # Without autograd (inference), the FiLM of all residual blocks, which share one condition, runs as
    # one Mish and one GEMM over their concatenated weights (cached until a weight changes) instead of
    # twelve of each: the same outputs, fewer of the small calls that dominate a batch-1 denoising pass
    # (docs/speed.md). Training keeps one Linear per block. False: one Linear per block always.
    fuse_film: bool = True

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        timestep_embed_dim: int = 128,
    ):
        super().__init__()
        self.time_embed = nn.Sequential(
            SinusoidalPosEmb(timestep_embed_dim),
            nn.Linear(timestep_embed_dim, timestep_embed_dim * 4),
            nn.Mish(),
            nn.Linear(timestep_embed_dim * 4, timestep_embed_dim),
        )
        cond_dim = timestep_embed_dim + global_cond_dim
        dims = [input_dim, *down_dims]
        self.down = nn.ModuleList()
        for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == len(down_dims) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1d(d_in, d_out, cond_dim, kernel_size, n_groups),
                        ConditionalResidualBlock1d(d_out, d_out, cond_dim, kernel_size, n_groups),
                        nn.Conv1d(d_out, d_out, 3, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList(
            [
                ConditionalResidualBlock1d(mid, mid, cond_dim, kernel_size, n_groups),
                ConditionalResidualBlock1d(mid, mid, cond_dim, kernel_size, n_groups),
            ]
        )
        self.up = nn.ModuleList()
        rev = list(reversed(down_dims))
        for d_out, d_in in zip(rev[1:], rev[:-1], strict=True):
            self.up.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1d(d_in * 2, d_out, cond_dim, kernel_size, n_groups),
                        ConditionalResidualBlock1d(d_out, d_out, cond_dim, kernel_size, n_groups),
                        nn.ConvTranspose1d(d_out, d_out, 4, stride=2, padding=1),
                    ]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], input_dim, 1),
        )
        self.downsample_factor = 2 ** (len(down_dims) - 1)

    def forward(self, x: Tensor, timestep: Tensor, global_cond: Tensor) -> Tensor:
        """x (B, T, D), timestep (B,) or scalar, global_cond (B, cond) -> (B, T, D)."""
        if x.shape[1] % self.downsample_factor:
            raise ValueError(
                f"horizon {x.shape[1]} must be divisible by {self.downsample_factor} (2 ** (len(down_dims) - 1))"
            )
        if timestep.dim() == 0:
            timestep = timestep.expand(x.shape[0])
        cond = torch.cat([self.time_embed(timestep.to(x.device)), global_cond], dim=-1)
        films = iter(self._films(cond) if self.fuse_film and not torch.is_grad_enabled() else [])

        def block(res, h):
            return res(h, cond, next(films, None))

        h = x.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            h = block(res2, block(res1, h))
            skips.append(h)
            h = downsample(h)
        for res in self.mid:
            h = block(res, h)
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = upsample(block(res2, block(res1, h)))
        return self.final(h).transpose(1, 2)

    def _residual_blocks(self) -> list[ConditionalResidualBlock1d]:
        """Every residual block in the order ``forward`` runs them."""
        return [
            *(r for res1, res2, _ in self.down for r in (res1, res2)),
            *self.mid,
            *(r for res1, res2, _ in self.up for r in (res1, res2)),
        ]

    def _films(self, cond: Tensor) -> list[Tensor]:
        """``[block.film(cond) for block in self._residual_blocks()]`` as one Mish and one GEMM."""
        linears = [block.film[1] for block in self._residual_blocks()]
        weight, bias = cached_concatenated_weights(self, "_film_cache", linears)
        out = torch.nn.functional.linear(torch.nn.functional.mish(cond), weight, bias)
        return list(out.split([lin.out_features for lin in linears], dim=-1))
