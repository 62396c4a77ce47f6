"""Exponential moving average of a module's weights (Diffusion Policy / DP3's `EMAModel` schedule).

Kept as a frozen submodule of the policy (3dfdp, h3dp; 3dfa with use_ema), so `save_pretrained` writes the averaged weights
next to the online ones and `from_pretrained` restores both (inference uses the average, resuming
training the online copy). Call `update(model)` after every optimizer step, i.e. from
`PreTrainedPolicy.update()`.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA(nn.Module):
    """decay(step) = 1 - (1 + step / inv_gamma) ** -power, clamped to [min_decay, max_decay].

    ``step`` counts the updates already made minus ``update_after_step``; while it is <= 0 an update
    copies the weights (decay 0).

    With power 0.75 the average follows the online weights closely for the first few hundred steps
    (decay ~0.99 at step 500) and only later becomes long-memory, which matters for short CPU runs.
    """

    def __init__(
        self,
        model: nn.Module,
        power: float = 0.75,
        inv_gamma: float = 1.0,
        min_decay: float = 0.0,
        max_decay: float = 0.9999,
        update_after_step: int = 0,
    ):
        super().__init__()
        self.averaged = copy.deepcopy(model).requires_grad_(False).eval()
        self.power, self.inv_gamma, self.min_decay, self.max_decay = power, inv_gamma, min_decay, max_decay
        self.update_after_step = update_after_step
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))

    def train(self, mode: bool = True):
        super().train(mode)
        self.averaged.eval()  # the average never trains: no dropout noise in its outputs
        return self

    def decay(self) -> float:
        """Decay for the next update."""
        step = int(self.num_updates) - self.update_after_step
        if step <= 0:
            return 0.0
        value = 1.0 - (1.0 + step / self.inv_gamma) ** -self.power
        return max(self.min_decay, min(value, self.max_decay))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        self.num_updates += 1
        for avg, new in zip(self.averaged.parameters(), model.parameters(), strict=True):
            if new.requires_grad:
                avg.mul_(d).add_(new.detach().to(avg.dtype), alpha=1.0 - d)
            else:
                avg.copy_(new)
        for avg, new in zip(self.averaged.buffers(), model.buffers(), strict=True):
            avg.copy_(new)


class EMAInference:
    """Policy mixin: ``self.ema`` (an EMA or None) averages ``self.model``; inference reads the average.

    lerobot-train calls ``policy.update()`` after every optimizer step, which is where the average moves.
    """

    ema: EMA | None
    model: nn.Module

    @torch.no_grad()
    def update(self) -> None:
        if self.ema is not None:
            self.ema.update(self.model)

    @property
    def inference_model(self) -> nn.Module:
        return self.ema.averaged if self.ema is not None else self.model
