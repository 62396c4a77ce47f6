"""The LR schedule that all three policy configs share: its check and its hand-computed traces."""

import pytest
import torch

from lerobot_flowpolicies.integration.config_presets import LR_SCHEDULES
from lerobot_flowpolicies.policies.flow_diffusion.configuration_flow_diffusion import FlowDiffusion3DConfig
from lerobot_flowpolicies.policies.flowmatch_actor.configuration_flowmatch_actor import FlowMatchActor3DConfig
from lerobot_flowpolicies.policies.h3dp.configuration_h3dp import H3DPConfig

CONFIGS = [FlowDiffusion3DConfig, FlowMatchActor3DConfig, H3DPConfig]


def lr_trace(cfg, total_steps: int, n: int) -> list[float]:
    """The learning rate at steps 0..n-1 of a run of ``total_steps``, as lerobot-train would step it."""
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=cfg.optimizer_lr)
    scheduler = cfg.get_scheduler_preset().build(optimizer, num_training_steps=total_steps)
    lrs = []
    for _ in range(n):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return lrs


@pytest.mark.parametrize("config_cls", CONFIGS, ids=lambda c: c.__name__)
def test_unknown_schedule_fails_at_config_time_naming_the_choices(config_cls):
    with pytest.raises(ValueError, match=r"scheduler_name must be null or one of .*'cosine'.*got 'cosine_annealing'"):
        config_cls(scheduler_name="cosine_annealing")
    with pytest.raises(ValueError, match="scheduler_warmup_steps must be >= 0, got -1"):
        config_cls(scheduler_warmup_steps=-1)


@pytest.mark.parametrize("name", LR_SCHEDULES)
def test_every_allowed_schedule_builds_and_warms_up(name):
    lrs = lr_trace(H3DPConfig(scheduler_name=name, scheduler_warmup_steps=4, optimizer_lr=1e-3), 20, 8)
    if name == "constant":  # the one schedule that ignores warmup
        assert lrs == [pytest.approx(1e-3)] * 8
    else:  # linear warmup 0 -> peak over 4 steps
        assert lrs[0] == 0.0 and lrs[2] == pytest.approx(5e-4) and lrs[4] == pytest.approx(1e-3)


def test_3dfa_cosine_schedule_warms_up_then_decays_to_zero():
    cfg = FlowMatchActor3DConfig(optimizer_lr=2e-4, scheduler_name="cosine", scheduler_warmup_steps=10)
    lrs = lr_trace(cfg, 110, 111)
    # linear warmup 0 -> 2e-4 over 10 steps, then half a cosine over the remaining 100
    assert lrs[0] == 0.0 and lrs[5] == pytest.approx(1e-4) and lrs[10] == pytest.approx(2e-4)
    assert lrs[60] == pytest.approx(1e-4) and lrs[110] == pytest.approx(0.0, abs=1e-12)
    assert FlowMatchActor3DConfig().get_scheduler_preset() is None  # the authors' constant rate
