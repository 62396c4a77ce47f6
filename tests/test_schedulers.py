"""The scheduler factory's DDIM and DDPM branches, and 3dfa's DDPM pair, against hand-computed schedules
and steps (tests/test_noise_schedulers.py has the DPM-Solver branch)."""

import math

import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from lerobot_flowpolicies.nn.noise_schedulers import make_noise_scheduler

T = 100


def cosine_alphas_cumprod(steps: int = T) -> torch.Tensor:
    """squaredcos_cap_v2 (Nichol & Dhariwal): beta_i = min(1 - abar((i+1)/T) / abar(i/T), 0.999),
    abar(s) = cos((s + 0.008) / 1.008 * pi / 2)^2."""

    def abar(s):
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = torch.tensor(
        [min(1 - abar((i + 1) / steps) / abar(i / steps), 0.999) for i in range(steps)], dtype=torch.float64
    )
    return torch.cumprod(1 - betas, 0)


def scaled_linear_alphas_cumprod(steps: int = T, start: float = 1e-4, end: float = 0.02) -> torch.Tensor:
    """scaled_linear (Stable Diffusion's): betas evenly spaced in sqrt(beta), squared."""
    betas = torch.linspace(math.sqrt(start), math.sqrt(end), steps, dtype=torch.float64) ** 2
    return torch.cumprod(1 - betas, 0)


def linear_alphas_cumprod(steps: int = T, start: float = 1e-4, end: float = 0.02) -> torch.Tensor:
    return torch.cumprod(1 - torch.linspace(start, end, steps, dtype=torch.float64), 0)


SCHEDULES = {
    "squaredcos_cap_v2": cosine_alphas_cumprod,
    "scaled_linear": scaled_linear_alphas_cumprod,
    "linear": linear_alphas_cumprod,
}


def _tensors(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return 1.5 * torch.randn(2, 8, 3, generator=g), torch.randn(2, 8, 3, generator=g)  # x_t, model output


# -- the factory ------------------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "cls"), [("DDIM", DDIMScheduler), ("DDPM", DDPMScheduler)])
def test_factory_builds_the_named_class_with_the_given_values(name, cls):
    s = make_noise_scheduler(
        name,
        num_train_timesteps=50,
        beta_schedule="linear",
        prediction_type="epsilon",
        clip_sample=False,
        clip_sample_range=2.5,
        beta_start=2e-4,
        beta_end=0.03,
    )
    assert type(s) is cls
    c = s.config
    assert (c.num_train_timesteps, c.beta_schedule, c.prediction_type) == (50, "linear", "epsilon")
    assert (c.clip_sample, c.clip_sample_range, c.beta_start, c.beta_end) == (False, 2.5, 2e-4, 0.03)
    assert c.thresholding is False  # DPM-Solver's stand-in for clip_sample is not used here
    if name == "DDIM":  # the last step lands on x0 itself, and the grid starts at 0
        assert c.set_alpha_to_one is True and c.steps_offset == 0
    torch.testing.assert_close(
        s.alphas_cumprod.double(), linear_alphas_cumprod(50, 2e-4, 0.03), rtol=1e-5, atol=0
    )


def test_factory_defaults_and_unknown_name():
    s = make_noise_scheduler("DDIM")
    c = s.config
    assert (
        c.num_train_timesteps,
        c.beta_schedule,
        c.prediction_type,
        c.clip_sample,
        c.clip_sample_range,
    ) == (100, "squaredcos_cap_v2", "sample", True, 1.0)
    with pytest.raises(
        ValueError, match=r"noise scheduler must be one of \['DDIM', 'DDPM', 'DPMSolver'\], got 'ddim'"
    ):
        make_noise_scheduler("ddim")


@pytest.mark.parametrize("schedule", sorted(SCHEDULES))
def test_alphas_cumprod_follow_the_hand_computed_schedules(schedule):
    for name in ("DDIM", "DDPM"):
        s = make_noise_scheduler(name, beta_schedule=schedule)
        torch.testing.assert_close(s.alphas_cumprod.double(), SCHEDULES[schedule](), rtol=2e-5, atol=0)


def test_inference_timesteps_hand_computed():
    for name in ("DDIM", "DDPM"):
        s = make_noise_scheduler(name)
        s.set_timesteps(10)  # "leading" spacing, offset 0: 90, 80, ..., 0
        assert s.timesteps.tolist() == list(range(90, -1, -10)), name
        s.set_timesteps(4)  # T // 4 = 25
        assert s.timesteps.tolist() == [75, 50, 25, 0], name


# -- one step by hand -----------------------------------------------------------------------------
@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
@pytest.mark.parametrize("clip_range", [1.0, 2.0])
def test_ddim_step_hand_computed(prediction_type, clip_range):
    """eta = 0: x_prev = sqrt(abar_prev) clip(x0) + sqrt(1 - abar_prev) eps, eps from the unclipped x0."""
    s = make_noise_scheduler("DDIM", prediction_type=prediction_type, clip_sample_range=clip_range)
    s.set_timesteps(10)
    abar = cosine_alphas_cumprod()
    x, out = _tensors()
    x, out = x.double(), out.double()
    for t, t_prev in ((50, 40), (0, None)):
        a_t = abar[t]
        a_prev = (
            abar[t_prev] if t_prev is not None else torch.tensor(1.0, dtype=torch.float64)
        )  # set_alpha_to_one
        if prediction_type == "epsilon":
            x0, eps = (x - (1 - a_t).sqrt() * out) / a_t.sqrt(), out
        else:
            x0, eps = out, (x - a_t.sqrt() * out) / (1 - a_t).sqrt()
        clipped = x0.clamp(-clip_range, clip_range)
        assert (clipped != x0).any() and (clipped == x0).any()  # the case exercises the clip both ways
        expected = a_prev.sqrt() * clipped + (1 - a_prev).sqrt() * eps
        step = s.step(out.float(), t, x.float())
        torch.testing.assert_close(step.pred_original_sample.double(), clipped, atol=2e-5, rtol=1e-5)
        torch.testing.assert_close(step.prev_sample.double(), expected, atol=2e-5, rtol=1e-5)
        if t == 0:  # the last step returns the clipped x0 itself
            torch.testing.assert_close(step.prev_sample, clipped.float(), atol=1e-6, rtol=0)


def test_ddpm_step_hand_computed_with_its_posterior_noise():
    """x_prev = c0 clip(x0) + ct x_t + sigma z: c0 = sqrt(abar_prev) beta_t / (1 - abar_t),
    ct = sqrt(alpha_t) (1 - abar_prev) / (1 - abar_t), sigma^2 = (1 - abar_prev) / (1 - abar_t) beta_t
    (fixed_small), z the generator's next normal draw; at t = 0 no noise and x_prev = clip(x0)."""
    s = make_noise_scheduler("DDPM", prediction_type="epsilon")
    s.set_timesteps(10)
    abar = cosine_alphas_cumprod()
    x, eps = _tensors(1)
    xd, epsd = x.double(), eps.double()
    t, t_prev = 50, 40
    a_t, a_prev = abar[t], abar[t_prev]
    alpha_t = a_t / a_prev
    beta_t = 1 - alpha_t
    x0 = ((xd - (1 - a_t).sqrt() * epsd) / a_t.sqrt()).clamp(-1, 1)
    mean = a_prev.sqrt() * beta_t / (1 - a_t) * x0 + alpha_t.sqrt() * (1 - a_prev) / (1 - a_t) * xd
    sigma = ((1 - a_prev) / (1 - a_t) * beta_t).sqrt()
    z = torch.randn(x.shape, generator=torch.Generator().manual_seed(7)).double()
    step = s.step(eps, t, x, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(step.prev_sample.double(), mean + sigma * z, atol=2e-5, rtol=1e-5)
    assert float(sigma) > 0.05  # the noise term is a real part of the update, not a rounding
    last = s.step(eps, 0, x, generator=torch.Generator().manual_seed(7)).prev_sample
    a0 = abar[0]
    torch.testing.assert_close(
        last.double(), ((xd - (1 - a0).sqrt() * epsd) / a0.sqrt()).clamp(-1, 1), atol=2e-6, rtol=0
    )


def test_add_noise_is_the_forward_marginal():
    for name in ("DDIM", "DDPM"):
        s = make_noise_scheduler(name, beta_schedule="scaled_linear")
        x0, noise = _tensors(2)
        steps = torch.tensor([0, 99])
        abar = scaled_linear_alphas_cumprod()[steps].view(2, 1, 1)
        expected = abar.sqrt() * x0.double() + (1 - abar).sqrt() * noise.double()
        torch.testing.assert_close(s.add_noise(x0, noise, steps).double(), expected, atol=1e-6, rtol=1e-5)


# -- 3dfa's pair: positions on scaled-linear betas, rotations on the cosine schedule ------------------
def _ddpm_3dfa(**kw):
    from lerobot_flowpolicies.policies.flowmatch_actor.modeling_flowmatch_actor import FlowMatchActor3DPolicy
    from tests.policies.test_flowmatch_actor import action_stats, small_config

    torch.manual_seed(0)
    cfg = small_config(
        ee_dim=8, action_dim=8, noise_model="ddpm", **kw
    )  # one arm, ee_quat: xyz + 6D rotation
    return FlowMatchActor3DPolicy(cfg, dataset_stats=action_stats(8)).model, cfg


def test_3dfa_ddpm_pair_is_built_with_the_authors_schedules():
    model, cfg = _ddpm_3dfa()
    pos, rot = model.position_scheduler, model.rotation_scheduler
    assert type(pos) is DDPMScheduler and type(rot) is DDPMScheduler
    assert (pos.config.beta_schedule, rot.config.beta_schedule) == ("scaled_linear", "squaredcos_cap_v2")
    for s in (pos, rot):
        assert s.config.prediction_type == "epsilon" and s.config.clip_sample is True
        assert s.config.num_train_timesteps == cfg.num_train_timesteps
    torch.testing.assert_close(
        pos.alphas_cumprod.double(), scaled_linear_alphas_cumprod(cfg.num_train_timesteps), rtol=2e-5, atol=0
    )
    torch.testing.assert_close(
        rot.alphas_cumprod.double(), cosine_alphas_cumprod(cfg.num_train_timesteps), rtol=2e-5, atol=0
    )


def test_3dfa_ddpm_training_noises_each_part_on_its_own_schedule_and_regresses_the_noise(monkeypatch):
    from tests.policies.test_flowmatch_actor import synthetic_batch

    model, cfg = _ddpm_3dfa()
    seen = {}
    for part in ("position", "rotation"):
        sched = getattr(model, f"{part}_scheduler")

        def spy(x, noise, steps, _part=part, _orig=sched.add_noise):
            seen[_part] = (x.detach().clone(), noise.detach().clone(), steps.clone())
            return _orig(x, noise, steps)

        monkeypatch.setattr(sched, "add_noise", spy)
    denoise = model.denoise

    def denoise_spy(noisy, time_value, obs):
        pred, grip = denoise(noisy, time_value, obs)
        seen["denoise"] = (noisy.detach().clone(), time_value.clone(), pred.detach().clone())
        return pred, grip

    monkeypatch.setattr(model, "denoise", denoise_spy)
    _, info = model.compute_loss(synthetic_batch(("front",), ee_dim=8, action_dim=8))

    (xp, np_, tp), (xr, nr, tr) = seen["position"], seen["rotation"]
    assert xp.shape[-1] == 3 and xr.shape[-1] == 6 and torch.equal(tp, tr)  # one timestep per sample for both
    noisy, time_value, pred = seen["denoise"]
    assert torch.equal(time_value, tp.float())
    view = (-1,) + (1,) * (xp.dim() - 1)
    a_pos = scaled_linear_alphas_cumprod(cfg.num_train_timesteps)[tp].view(view)
    a_rot = cosine_alphas_cumprod(cfg.num_train_timesteps)[tr].view(view)
    expected = torch.cat(
        [
            a_pos.sqrt() * xp.double() + (1 - a_pos).sqrt() * np_.double(),
            a_rot.sqrt() * xr.double() + (1 - a_rot).sqrt() * nr.double(),
        ],
        -1,
    )
    torch.testing.assert_close(noisy.double(), expected, atol=1e-6, rtol=1e-5)
    # epsilon target: the L1 of the prediction against the very noise that was added (no padding here)
    assert info["pos_l1"] == pytest.approx(float((pred[..., :3] - np_).abs().mean()), rel=1e-5)
    assert info["rot_l1"] == pytest.approx(float((pred[..., 3:] - nr).abs().mean()), rel=1e-5)


def test_3dfa_ddpm_single_step_inference_denoises_each_part_with_its_own_alpha(monkeypatch):
    """One inference step is t = 0 (abar_prev = 1): z_out = clip((z - sqrt(1 - abar_0) eps) / sqrt(abar_0)),
    with the scaled-linear abar_0 for the positions and the cosine one for the rotations."""
    from tests.policies.test_flowmatch_actor import synthetic_batch

    model, cfg = _ddpm_3dfa(num_inference_steps=1)
    model.eval()
    batch = synthetic_batch(("front",), ee_dim=8, action_dim=8)
    shape = (2, cfg.horizon, 1, 9)
    z = 0.3 * torch.randn(shape, generator=torch.Generator().manual_seed(3))
    eps = torch.randn(shape, generator=torch.Generator().manual_seed(4))
    seen = {}

    def fixed_eps(noisy, time_value, obs):  # the network's part, replaced by a known noise prediction
        seen["in"] = (noisy.clone(), time_value.clone())
        return eps, torch.zeros(*shape[:3], 1)

    monkeypatch.setattr(model, "denoise", fixed_eps)
    to_actions = model.trajectory_to_actions

    def capture(traj, grip, ee_now):
        seen["out"] = traj.clone()
        return to_actions(traj, grip, ee_now)

    monkeypatch.setattr(model, "trajectory_to_actions", capture)
    model.generate(batch, noise=z)
    assert torch.equal(seen["in"][0], z) and seen["in"][1].tolist() == [0.0, 0.0]
    a_pos = scaled_linear_alphas_cumprod(cfg.num_train_timesteps)[0]
    a_rot = cosine_alphas_cumprod(cfg.num_train_timesteps)[0]
    zd, ed = z.double(), eps.double()
    expected = torch.cat(
        [
            ((zd[..., :3] - (1 - a_pos).sqrt() * ed[..., :3]) / a_pos.sqrt()).clamp(-1, 1),
            ((zd[..., 3:] - (1 - a_rot).sqrt() * ed[..., 3:]) / a_rot.sqrt()).clamp(-1, 1),
        ],
        -1,
    )
    torch.testing.assert_close(seen["out"].double(), expected, atol=5e-6, rtol=1e-5)
    # the two alphas differ enough that swapping the pair would be seen
    assert abs(float((1 - a_pos).sqrt() - (1 - a_rot).sqrt())) > 1e-3
