"""diffusers noise schedulers behind one factory, so every policy builds them the same way."""

from __future__ import annotations

import torch
from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler


class ClippingDPMSolverMultistepScheduler(DPMSolverMultistepScheduler):
    """DPM-Solver whose dynamic thresholding, as the factory configures it, runs as the plain clip it equals.

    diffusers computes s = clamp(quantile(|x0|, ratio), 1, sample_max_value) per sample and returns
    clamp(x0, -s, s) / s. With ratio 1 and sample_max_value 1 the quantile is the sample's max |x0|, and s
    is exactly 1 wherever that max is finite: the result is clamp(x0, -1, 1), bit for bit. A sample holding
    a NaN or an inf gets a NaN quantile (torch.quantile interpolates inf - inf), so s is NaN and the whole
    sample comes out NaN, here as in diffusers. The quantile path costs ~0.3 ms a call at batch 1, the clip
    ~0.04 (docs/speed.md). Any other ratio or sample_max_value takes diffusers' own path.
    """

    def _threshold_sample(self, sample: torch.Tensor) -> torch.Tensor:
        if self.config.sample_max_value != 1.0 or self.config.dynamic_thresholding_ratio != 1.0:
            return super()._threshold_sample(sample)
        clipped = sample.clamp(-1.0, 1.0)
        not_finite = ~sample.reshape(sample.shape[0], -1).isfinite().all(dim=1)
        if not_finite.any():
            clipped[not_finite] = float("nan")
        return clipped


SCHEDULERS = {"DDIM": DDIMScheduler, "DDPM": DDPMScheduler, "DPMSolver": ClippingDPMSolverMultistepScheduler}


def make_noise_scheduler(
    name: str,
    num_train_timesteps: int = 100,
    beta_schedule: str = "squaredcos_cap_v2",
    prediction_type: str = "sample",
    clip_sample: bool = True,
    clip_sample_range: float = 1.0,
    beta_start: float = 0.0001,
    beta_end: float = 0.02,
):
    if name not in SCHEDULERS:
        raise ValueError(f"noise scheduler must be one of {sorted(SCHEDULERS)}, got {name!r}")
    kwargs = dict(
        num_train_timesteps=num_train_timesteps,
        beta_start=beta_start,
        beta_end=beta_end,
        beta_schedule=beta_schedule,
        prediction_type=prediction_type,
    )
    if name in ("DDIM", "DDPM"):
        kwargs.update(clip_sample=clip_sample, clip_sample_range=clip_sample_range)
    elif clip_sample:
        # DPM-Solver has no clip_sample: it turns each noise prediction into x0 = (x - sigma_t eps) / alpha_t,
        # and with the cosine schedule alpha_t at t = T-1 is ~5e-4 (T = 100), so an unclipped x0 reaches the
        # thousands and the chunk ends as +-1 after clamping. Its thresholding with sample_max_value 1 is
        # exactly DDIM's clip of x0 to [-1, 1].
        if clip_sample_range != 1.0:
            raise ValueError(
                f"clip_sample with the DPMSolver scheduler clips x0 to [-1, 1] only; got clip_sample_range="
                f"{clip_sample_range} (use DDIM/DDPM for another range, or clip_sample=False)"
            )
        kwargs.update(thresholding=True, sample_max_value=1.0, dynamic_thresholding_ratio=1.0)
    if name == "DDIM":
        kwargs.update(set_alpha_to_one=True, steps_offset=0)
    return SCHEDULERS[name](**kwargs)
