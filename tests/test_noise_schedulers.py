"""The shared scheduler factory: what clip_sample means for each diffusers scheduler."""

import pytest
import torch
from diffusers import DPMSolverMultistepScheduler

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


def _diffusers_threshold(scheduler, x):
    """diffusers' own dynamic thresholding (quantile, clamp, divide) on the same scheduler config."""
    return DPMSolverMultistepScheduler._threshold_sample(scheduler, x)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_dpmsolver_clip_is_bit_identical_to_diffusers_thresholding(dtype):
    s = make_noise_scheduler("DPMSolver", prediction_type="epsilon", clip_sample=True)
    g = torch.Generator().manual_seed(0)
    x = (3 * torch.randn(5, 16, 7, generator=g)).to(dtype)
    x[0] = 0.5 * x[0].clamp(-1, 1)  # one sample fully in range
    x[2, 0, 0], x[2, 5, 1] = 40.0, -1.0
    x[1, 2, 2] = 1.0
    x[3, 1, 1] = float("nan")  # one NaN, or one inf, makes diffusers' quantile NaN: the whole sample NaN
    x[4, 0, 3], x[4, 6, 0] = float("inf"), float("-inf")
    ours, theirs = s._threshold_sample(x.clone()), _diffusers_threshold(s, x.clone())
    assert ours.dtype == theirs.dtype == dtype
    assert torch.equal(ours.isnan(), theirs.isnan()) and ours[3:].isnan().all()
    assert not ours[:3].isnan().any()
    assert torch.equal(ours[:3], theirs[:3])
    assert (ours[:3].abs() <= 1).all() and torch.equal(ours[0], x[0])


def test_dpmsolver_sampling_with_the_clip_matches_diffusers_to_the_bit():
    def off_eps(x, t):
        return 0.95 * x

    ours, _ = _sample(make_noise_scheduler("DPMSolver", prediction_type="epsilon", clip_sample=True), off_eps)
    stock = DPMSolverMultistepScheduler.from_config(
        make_noise_scheduler("DPMSolver", prediction_type="epsilon", clip_sample=True).config
    )
    theirs, _ = _sample(stock, off_eps)
    assert type(stock) is DPMSolverMultistepScheduler and stock.config.thresholding
    assert torch.equal(ours, theirs)


def test_dpmsolver_other_max_values_keep_diffusers_path():
    s = make_noise_scheduler("DPMSolver", prediction_type="epsilon", clip_sample=True)
    s.register_to_config(sample_max_value=2.0)
    x = 3 * torch.randn(3, 16, 4, generator=torch.Generator().manual_seed(1))
    out = s._threshold_sample(x.clone())
    assert torch.equal(out, _diffusers_threshold(s, x.clone()))
    assert (out.abs() <= 1).all() and not torch.equal(out, x.clamp(-1, 1))  # divided by s in (1, 2]


def test_dpmsolver_other_ratios_keep_diffusers_path():
    s = make_noise_scheduler("DPMSolver", prediction_type="epsilon", clip_sample=True)
    s.register_to_config(dynamic_thresholding_ratio=0.9)
    x = 3 * torch.randn(3, 16, 4, generator=torch.Generator().manual_seed(1))
    x[0, 0, 0] = float("inf")  # the 0.9 quantile stays finite: diffusers clips the inf, the row is not NaN
    out = s._threshold_sample(x.clone())
    assert torch.equal(out, _diffusers_threshold(s, x.clone())) and not out.isnan().any()
