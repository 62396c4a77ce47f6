"""The shared scheduler factory: what clip_sample means for each diffusers scheduler."""

import pytest
import torch

from lerobot_flowpolicies.nn.noise_schedulers import make_noise_scheduler


def _sample(scheduler, eps_model, steps: int = 20, seed: int = 0) -> tuple[torch.Tensor, float]:
    """Run the sampler from N(0, 1); -> final sample and the largest |x| seen on the way."""
    x = torch.randn(4, 16, 4, generator=torch.Generator().manual_seed(seed))
    scheduler.set_timesteps(steps)
    peak = 0.0
    for t in scheduler.timesteps:
        x = scheduler.step(eps_model(x, t), t, x).prev_sample
        peak = max(peak, x.abs().max().item())
    return x, peak


def test_cosine_schedule_leaves_almost_no_signal_at_the_last_timestep():
    s = make_noise_scheduler("DPMSolver", prediction_type="epsilon")
    # squaredcos_cap_v2, T = 100: alpha_bar(99) ~ 2.4e-7, so x0 = (x - sigma eps) / sqrt(alpha_bar) amplifies ~2000x
    assert s.alphas_cumprod[-1].item() == pytest.approx(2.43e-7, rel=0.05)


def test_dpmsolver_clip_sample_keeps_x0_in_range():
    # An eps model that is wrong by 5%: the unclipped solver turns that into samples far outside [-1, 1]
    # (h3dp's chunks were all +-1 after the final clamp); clipped, every x0 stays in [-1, 1].
    def off_eps(x, t):
        return 0.95 * x

    unclipped, peak = _sample(
        make_noise_scheduler("DPMSolver", prediction_type="epsilon", clip_sample=False), off_eps
    )
    assert peak > 10
    clipped, peak = _sample(
        make_noise_scheduler("DPMSolver", prediction_type="epsilon", clip_sample=True), off_eps
    )
    assert clipped.abs().max() <= 1.0 + 1e-5  # the last step returns x0
    assert peak < 5  # the noisy intermediate samples stay at the scale of the initial N(0, 1) noise


def test_dpmsolver_clip_changes_nothing_when_x0_is_in_range():
    target = torch.full((4, 16, 4), 0.3)

    def exact_eps(x, t):  # the true noise for data == target: x0 predictions are exactly target
        a = make_noise_scheduler("DPMSolver").alphas_cumprod[int(t)]
        return (x - a.sqrt() * target) / (1 - a).sqrt()

    a, _ = _sample(make_noise_scheduler("DPMSolver", prediction_type="epsilon", clip_sample=True), exact_eps)
    b, _ = _sample(make_noise_scheduler("DPMSolver", prediction_type="epsilon", clip_sample=False), exact_eps)
    assert torch.allclose(a, b, atol=1e-5) and torch.allclose(a, target, atol=1e-4)


def test_dpmsolver_clip_range_other_than_one_is_refused():
    with pytest.raises(ValueError, match="clip_sample_range=2.0"):
        make_noise_scheduler("DPMSolver", clip_sample=True, clip_sample_range=2.0)
