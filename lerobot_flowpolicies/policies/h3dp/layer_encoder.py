"""H3DP level 2 (encoder): one small VQGAN-style convolutional encoder per depth layer.

VQGAN's encoder shape, scaled down to the paper's budget (< 0.7M parameters for all layers together
at the defaults): conv_in, per level ResNet blocks (GroupNorm, SiLU, 3x3 conv) and a stride-2
downsampling conv, a middle ResNet block, GroupNorm, SiLU, a 1x1 conv_out to the codebook width.
The output grid is adaptive-average-pooled to the finest quantization scale, so the finest scale
quantizes the feature map itself (as in VAR's multi-scale VQ) whatever the input resolution.

Layers have separate weights and run in a Python loop: on CPU that is faster than one grouped
convolution (docs/notes.md), and it costs little on a GPU at L = 4.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _norm(channels: int, groups: int) -> nn.GroupNorm:
    g = min(groups, channels)
    while channels % g:
        g -= 1
    return nn.GroupNorm(g, channels)


class ResBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, groups: int):
        super().__init__()
        self.norm1 = _norm(c_in, groups)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2 = _norm(c_out, groups)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return self.skip(x) + h


class VQGANStyleEncoder(nn.Module):
    """(B, C_in, H, W) -> (B, C, h, w), (h, w) = ``out_size``."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        channels: tuple[int, ...] = (16, 32, 64, 64),
        num_res_blocks: int = 1,
        norm_groups: int = 8,
        out_size: tuple[int, int] = (7, 7),
    ):
        super().__init__()
        self.out_size = tuple(out_size)
        self.conv_in = nn.Conv2d(in_channels, channels[0], 3, padding=1)
        blocks: list[nn.Module] = []
        c = channels[0]
        for i, c_next in enumerate(channels):
            for _ in range(num_res_blocks):
                blocks.append(ResBlock(c, c_next, norm_groups))
                c = c_next
            if i < len(channels) - 1:
                blocks.append(nn.Conv2d(c, c, 3, stride=2, padding=1))
        blocks.append(ResBlock(c, c, norm_groups))
        self.blocks = nn.Sequential(*blocks)
        self.norm_out = _norm(c, norm_groups)
        self.conv_out = nn.Conv2d(c, out_channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        h = self.conv_out(F.silu(self.norm_out(self.blocks(self.conv_in(x)))))
        return F.adaptive_avg_pool2d(h, self.out_size)


class LayeredConvEncoder(nn.Module):
    """(B, L, C_in, H, W) -> (B, L, C, h, w): layer l goes through its own encoder l."""

    def __init__(self, layers: int, in_channels: int, out_channels: int, **kwargs):
        super().__init__()
        self.layers, self.in_channels = layers, in_channels
        self.encoders = nn.ModuleList(
            VQGANStyleEncoder(in_channels, out_channels, **kwargs) for _ in range(layers)
        )

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 5 or x.shape[1] != self.layers or x.shape[2] != self.in_channels:
            raise ValueError(
                f"encoder expects (B, {self.layers}, {self.in_channels}, H, W), got {tuple(x.shape)}"
            )
        return torch.stack([enc(x[:, i]) for i, enc in enumerate(self.encoders)], dim=1)
