"""H3DP level 3: which visual scale conditions which diffusion timestep (coarse-to-fine generation).

The T training timesteps are split into K equal intervals by value; the noisiest interval
(t near T-1) uses the coarsest scale 0 and the cleanest (t near 0) the finest scale K-1:

    scale(t) = min(K - 1, floor((T - 1 - t) * K / T))

T = 100, K = 4: t in [75, 99] -> 0, [50, 74] -> 1, [25, 49] -> 2, [0, 24] -> 3. The map depends on
the timestep's value, not on its position in an inference schedule, so training (random t) and any
inference schedule (20 DPM-Solver steps put ~5 steps in each interval) agree.
"""

from __future__ import annotations

import torch
from torch import Tensor


def scale_for_timestep(t: Tensor | int, num_train_timesteps: int, num_scales: int) -> Tensor:
    t = torch.as_tensor(t)
    if ((t < 0) | (t >= num_train_timesteps)).any():
        raise ValueError(f"timesteps must be in [0, {num_train_timesteps}), got {t.min().item()}..{t.max().item()}")
    k = torch.div((num_train_timesteps - 1 - t.long()) * num_scales, num_train_timesteps, rounding_mode="floor")
    return k.clamp(0, num_scales - 1)
