"""H3DP level 3: which visual scale conditions which diffusion timestep (coarse-to-fine generation), and the
weight gamma_t of each timestep's loss.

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

from lerobot_flowpolicies.policies.h3dp.configuration_h3dp import LOSS_WEIGHTINGS


def scale_for_timestep(t: Tensor | int, num_train_timesteps: int, num_scales: int) -> Tensor:
    t = torch.as_tensor(t)
    if ((t < 0) | (t >= num_train_timesteps)).any():
        raise ValueError(
            f"timesteps must be in [0, {num_train_timesteps}), got {t.min().item()}..{t.max().item()}"
        )
    k = torch.div(
        (num_train_timesteps - 1 - t.long()) * num_scales, num_train_timesteps, rounding_mode="floor"
    )
    return k.clamp(0, num_scales - 1)


def timestep_loss_weights(
    alphas_cumprod: Tensor, weighting: str, prediction_type: str = "epsilon", min_snr_gamma: float = 5.0
) -> Tensor:
    """gamma_t, the weight of the diffusion loss at each training timestep t (T,), normalised to mean 1.

    gamma_t weights the epsilon loss ||eps - eps_theta||^2 (DDIM's L_gamma form of the DDPM objective):
      - "none": gamma_t = 1 (DDPM's L_simple);
      - "elbo": gamma_t = beta_t / (2 alpha_t (1 - alphabar_t)), the variational bound's weight (DDPM Eq. 12
        with sigma_t^2 = beta_t);
      - "min_snr": gamma_t = min(SNR_t, min_snr_gamma) / SNR_t, SNR_t = alphabar_t / (1 - alphabar_t)
        (Min-SNR weighting, Hang et al. 2023).
    With sample (x0) prediction the x0 error is weighted by gamma_t * SNR_t, so the objective is the same
    gamma_t-weighted epsilon loss (for one x_t, ||eps - eps_hat||^2 = SNR_t ||x0 - x0_hat||^2); "none" stays
    the plain MSE of whatever is predicted. The mean-1 normalisation keeps the loss's scale, and with it the
    balance against the consistency loss and the learning rate, that of the unweighted loss.
    """
    if weighting not in LOSS_WEIGHTINGS:
        raise ValueError(f"diffusion loss weighting must be one of {LOSS_WEIGHTINGS}, got {weighting!r}")
    ab = alphas_cumprod.double()
    if weighting == "none":
        return torch.ones_like(ab, dtype=torch.float32)
    previous = torch.cat([ab.new_ones(1), ab[:-1]])
    beta = 1.0 - ab / previous
    snr = ab / (1.0 - ab)
    if weighting == "elbo":
        gamma = beta / (2.0 * (1.0 - beta) * (1.0 - ab))
    else:
        gamma = snr.clamp(max=min_snr_gamma) / snr
    if prediction_type == "sample":
        gamma = gamma * snr
    return (gamma / gamma.mean()).float()
