"""diffusers noise schedulers behind one factory, so every policy builds them the same way."""

from __future__ import annotations

from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler

SCHEDULERS = {"DDIM": DDIMScheduler, "DDPM": DDPMScheduler, "DPMSolver": DPMSolverMultistepScheduler}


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
    if name == "DDIM":
        kwargs.update(set_alpha_to_one=True, steps_offset=0)
    return SCHEDULERS[name](**kwargs)
