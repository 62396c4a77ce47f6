"""Nearest-code vector quantization against one learnable codebook per depth layer.

Pieces kept separate so each can be tested by hand: `nearest_code` (argmin of squared Euclidean
distance), `straight_through` (forward value of the code, gradient of the input), `perplexity`
(exp of the entropy of code usage: V for uniform use of V codes, 1 for a collapsed codebook).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_flowpolicies.nn.distributed import all_reduce_sum_, broadcast_from_main_


def nearest_code(x: Tensor, codebook: Tensor) -> Tensor:
    """x (..., N, C), codebook (..., V, C) (same leading dims) -> indices (..., N) of the nearest code.

    Ties go to the lowest index (torch.argmin).
    """
    dist = (
        (x * x).sum(-1, keepdim=True)
        - 2.0 * x @ codebook.transpose(-1, -2)
        + (codebook * codebook).sum(-1).unsqueeze(-2)
    )
    return dist.argmin(dim=-1)


def straight_through(x: Tensor, quantized: Tensor) -> Tensor:
    """Value of ``quantized``, gradient of the identity to ``x`` (VQ-VAE's straight-through estimator)."""
    return x + (quantized - x).detach()


def perplexity(indices: Tensor, num_codes: int) -> Tensor:
    """exp(entropy) of the empirical code distribution of ``indices`` (any shape)."""
    counts = torch.bincount(indices.reshape(-1), minlength=num_codes).float()
    p = counts / counts.sum().clamp(min=1)
    return torch.exp(-(p * torch.log(p.clamp(min=1e-12))).sum())


class LayeredCodebook(nn.Module):
    """``layers`` codebooks of ``num_codes`` x ``dim``; layer l's features are quantized against codebook l.

    The codebook is filled from data on the first training batch (`init_from_data`), as k-means-style
    VQ implementations do: with random initial codes most of 512 codes are never nearest to anything
    and stay dead. ``initialized`` is a buffer, so a loaded checkpoint is never re-initialized.
    `restart_dead` keeps an exponential moving average of each code's use and moves codes that fell
    out of use onto random current inputs (the usual dead-code restart of VQ training): without it the
    codes fell out of use within the first training steps on Meta-World frames (docs/notes.md).
    Under DDP both stay identical on all ranks: use counts are summed over ranks (the EMA counts
    uses per global batch) and the codes filled from data are rank 0's, broadcast.
    """

    def __init__(self, layers: int, num_codes: int, dim: int):
        super().__init__()
        self.layers, self.num_codes, self.dim = layers, num_codes, dim
        self.weight = nn.Parameter(
            torch.empty(layers, num_codes, dim).uniform_(-1.0 / num_codes, 1.0 / num_codes)
        )
        self.register_buffer("initialized", torch.zeros((), dtype=torch.bool))
        self.register_buffer("usage", torch.ones(layers, num_codes))
        # codes moved by restart_dead since the policy's last update() (which clears it): training state only
        self.register_buffer(
            "restarted_since_update", torch.zeros(layers, num_codes, dtype=torch.bool), persistent=False
        )

    def quantize(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x (L, N, C) -> (codes (L, N, C) looked up with gradient to the codebook, indices (L, N))."""
        idx = nearest_code(x.detach(), self.weight.detach())
        codes = torch.gather(self.weight, 1, idx.unsqueeze(-1).expand(-1, -1, self.dim))
        return codes, idx

    @torch.no_grad()
    def init_from_data(
        self, x: Tensor, start: int, stop: int, generator: torch.Generator | None = None
    ) -> None:
        """Set codes [start, stop) of every layer to random rows of x (L, N, C) (with replacement if N is small)."""
        n, count = x.shape[1], stop - start
        if count <= 0 or n == 0:
            return
        if n >= count:
            rows = torch.stack(
                [torch.randperm(n, generator=generator, device="cpu")[:count] for _ in range(self.layers)]
            )
        else:
            rows = torch.randint(0, n, (self.layers, count), generator=generator, device="cpu")
        rows = rows.to(x.device)
        picked = torch.gather(x, 1, rows.unsqueeze(-1).expand(-1, -1, self.dim))
        self.weight.data[:, start:stop] = picked + 1e-3 * picked.std().clamp(min=1e-6) * torch.randn_like(
            picked
        )
        broadcast_from_main_(self.weight.data)

    @torch.no_grad()
    def restart_dead(self, x: Tensor, indices: Tensor, decay: float = 0.9, threshold: float = 0.01) -> int:
        """Update the use EMA with this batch's indices (L, N) and move dead codes onto rows of x (L, N, C).

        A code is dead when its EMA of uses per batch drops below ``threshold``; its EMA is reset to 1 so
        it gets time to be picked. Returns how many codes were restarted (all layers).
        """
        counts = torch.stack(
            [torch.bincount(indices[i], minlength=self.num_codes) for i in range(self.layers)]
        ).float()
        all_reduce_sum_(counts)  # same usage, so the same dead codes, on every rank
        self.usage.mul_(decay).add_(counts, alpha=1.0 - decay)
        dead = self.usage < threshold
        total = int(dead.sum())
        if total == 0 or x.shape[1] == 0:
            return 0
        for layer in range(self.layers):
            codes = dead[layer].nonzero().squeeze(1)
            if codes.numel() == 0:
                continue
            rows = torch.randint(0, x.shape[1], (codes.numel(),), device=x.device)
            self.weight.data[layer, codes] = x[layer, rows]
            self.usage[layer, codes] = 1.0
            self.restarted_since_update[layer, codes] = True
        broadcast_from_main_(self.weight.data)  # every rank picked rows of its own batch: keep rank 0's
        return total
