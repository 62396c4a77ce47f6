"""H3DP level 2 (representation): multi-scale residual quantization of each layer's feature map.

H3DP's "upsample + conv for cross-scale consistency" and its consistency loss
    sum_k ||f_hat_{m,k} - sg(f_m)||^2 + beta ||f_m - sg(f_hat_{m,k})||^2
are VAR's multi-scale VQ (Tian et al. 2024), which we follow: for layer m with feature map f_m
(C x h x w, h x w = the finest scale) and scales s_1 < ... < s_K,

    r <- f_m;  f_hat <- 0
    for k: z_k = Q_m(area_downsample(r, s_k))        nearest codes of codebook m at scale s_k
           u_k = phi_{m,k}(upsample(z_k, h x w))     bicubic as in VAR
           f_hat_{m,k} = f_hat <- f_hat + u_k;   r <- r - u_k

so f_hat_{m,k} is the reconstruction of f_m from scales 1..k: coarse for small k, ~f_m at k = K.
phi is VAR's residual-blended 3x3 conv, phi(x) = (1 - rho) x + rho conv(x), rho = 0.5.
The first loss term trains codebook and phi (codebook term), the second the encoder (commitment).
What the policy conditions on is straight-through, f_m + sg(f_hat_{m,k} - f_m): the value of the
quantized scale-k reconstruction, the gradient of the encoder's features.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_flowpolicies.policies.h3dp.vector_quantizer import LayeredCodebook, perplexity, straight_through


class Phi(nn.Module):
    def __init__(self, dim: int, kernel_size: int = 3, residual_ratio: float = 0.5):
        super().__init__()
        self.conv = nn.Conv2d(dim, dim, kernel_size, padding=kernel_size // 2)
        self.ratio = residual_ratio

    def forward(self, x: Tensor) -> Tensor:
        return (1.0 - self.ratio) * x + self.ratio * self.conv(x)


@dataclass
class QuantizerOutput:
    features: list[Tensor]  # per scale k: (B, L, C, h, w) straight-through f_hat_{.,k}
    loss_codebook: Tensor  # (B,) mean over scales of ||f_hat_k - sg(f)||^2
    loss_commitment: Tensor  # (B,) mean over scales of ||f - sg(f_hat_k)||^2 (beta not applied)
    indices: list[Tensor]  # per scale: (L, B * s_h * s_w) code indices
    perplexity: Tensor  # (L,) over all scales of the batch
    restarted_codes: int = 0  # dead codes moved onto current inputs in this (training) forward


class MultiScaleResidualQuantizer(nn.Module):
    def __init__(
        self,
        layers: int,
        num_codes: int,
        dim: int,
        scales: tuple[tuple[int, int], ...],
        phi_kernel_size: int = 3,
        phi_residual_ratio: float = 0.5,
        init_codebook_from_data: bool = True,
        upsample_mode: str = "bicubic",
        restart_dead_codes: bool = True,
        dead_code_decay: float = 0.9,
        dead_code_threshold: float = 0.01,
    ):
        super().__init__()
        if upsample_mode not in ("bicubic", "bilinear", "nearest"):
            raise ValueError(f"upsample_mode must be bicubic, bilinear or nearest, got {upsample_mode!r}")
        self.upsample_mode = upsample_mode
        self.restart_dead_codes, self.dead_code_decay, self.dead_code_threshold = (
            restart_dead_codes,
            dead_code_decay,
            dead_code_threshold,
        )
        self.layers, self.num_codes, self.dim = layers, num_codes, dim
        self.scales = [tuple(int(v) for v in s) for s in scales]
        areas = [h * w for h, w in self.scales]
        if any(a1 > a2 for a1, a2 in zip(areas, areas[1:])):
            raise ValueError(f"scales must go from coarse to fine, got {self.scales}")
        self.codebook = LayeredCodebook(layers, num_codes, dim)
        self.phi = nn.ModuleList(
            nn.ModuleList(Phi(dim, phi_kernel_size, phi_residual_ratio) for _ in range(layers))
            for _ in self.scales
        )
        self.init_codebook_from_data = init_codebook_from_data
        # Codes [bounds[k], bounds[k+1]) are filled from scale-k residuals at data init, in proportion to
        # how many positions each scale has (a 1x1 scale has few distinct residuals, 7x7 many).
        total = sum(areas)
        cuts = [0]
        for a in areas:
            cuts.append(min(num_codes, cuts[-1] + max(1, round(num_codes * a / total))))
        cuts[-1] = num_codes
        self._init_bounds = cuts

    def _upsample(self, x: Tensor, size: tuple[int, int]) -> Tensor:
        if self.upsample_mode == "nearest":
            return F.interpolate(x, size=size, mode="nearest")
        return F.interpolate(x, size=size, mode=self.upsample_mode, align_corners=False)

    def _apply_phi(self, k: int, x: Tensor) -> Tensor:
        return torch.stack([phi(x[:, i]) for i, phi in enumerate(self.phi[k])], dim=1)

    def forward(self, f: Tensor) -> QuantizerOutput:
        """f (B, L, C, h, w) with (h, w) = the finest scale."""
        b, L, c, h, w = f.shape
        if (h, w) != self.scales[-1] or self.layers != L or c != self.dim:
            raise ValueError(
                f"quantizer expects (B, {self.layers}, {self.dim}, {self.scales[-1]}), got {tuple(f.shape)}"
            )
        init = self.training and self.init_codebook_from_data and not bool(self.codebook.initialized)
        f_ng = f.detach()
        rest = f_ng.clone()
        f_hat = torch.zeros_like(f)
        features, indices, inputs = [], [], []
        loss_cb = f.new_zeros(b)
        loss_commit = f.new_zeros(b)
        for k, (sh, sw) in enumerate(self.scales):
            r_k = (
                rest
                if (sh, sw) == (h, w)
                else F.interpolate(rest.flatten(0, 1), size=(sh, sw), mode="area").view(b, L, c, sh, sw)
            )
            x = r_k.permute(1, 0, 3, 4, 2).reshape(L, b * sh * sw, c)
            if init:
                self.codebook.init_from_data(x, self._init_bounds[k], self._init_bounds[k + 1])
            codes, idx = self.codebook.quantize(x)
            inputs.append(x)
            z = codes.view(L, b, sh, sw, c).permute(1, 0, 4, 2, 3)
            up = z if (sh, sw) == (h, w) else self._upsample(z.flatten(0, 1), (h, w)).view(b, L, c, h, w)
            u = self._apply_phi(k, up)
            f_hat = f_hat + u
            rest = rest - u.detach()
            loss_cb = loss_cb + (f_hat - f_ng).pow(2).flatten(1).mean(1)
            loss_commit = loss_commit + (f_hat.detach() - f).pow(2).flatten(1).mean(1)
            features.append(straight_through(f, f_hat))
            indices.append(idx)
        if init:
            self.codebook.initialized.fill_(True)
        n = len(self.scales)
        all_idx = torch.cat(indices, dim=1)
        ppl = torch.stack([perplexity(all_idx[i], self.num_codes) for i in range(L)])
        restarted = 0
        if self.training and self.restart_dead_codes:
            # After the losses: the codes this batch used are already in the graph; moved codes act next step.
            restarted = self.codebook.restart_dead(
                torch.cat(inputs, dim=1), all_idx, self.dead_code_decay, self.dead_code_threshold
            )
        return QuantizerOutput(features, loss_cb / n, loss_commit / n, indices, ppl, restarted)
