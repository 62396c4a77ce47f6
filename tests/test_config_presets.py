"""What the three policy configs share: the optimizer / LR-schedule / EMA fields, declared once with each
policy's own defaults, the schedule's check and its hand-computed traces."""

import ast
import dataclasses
import inspect
import json
import typing

import draccus
import pytest
import torch
from lerobot.configs import PreTrainedConfig

from lerobot_flowpolicies.integration.config_presets import (
    LR_SCHEDULES,
    SHARED_FIELDS,
    SharedPolicyPresets,
    policy_defaults,
)
from lerobot_flowpolicies.policies.flow_diffusion.configuration_flow_diffusion import FlowDiffusion3DConfig
from lerobot_flowpolicies.policies.flowmatch_actor.configuration_flowmatch_actor import FlowMatchActor3DConfig
from lerobot_flowpolicies.policies.h3dp.configuration_h3dp import H3DPConfig

CONFIGS = [FlowDiffusion3DConfig, FlowMatchActor3DConfig, H3DPConfig]

# Each policy's defaults as its config declared them before the fields were shared (written out by hand).
DEFAULTS_BEFORE = {
    FlowDiffusion3DConfig: {
        "optimizer_lr": 1e-4,
        "optimizer_betas": (0.95, 0.999),
        "optimizer_eps": 1e-8,
        "optimizer_weight_decay": 1e-6,
        "optimizer_grad_clip_norm": 10.0,
        "scheduler_name": "cosine",
        "scheduler_warmup_steps": 500,
        "use_ema": True,
        "ema_power": 0.75,
        "ema_max_decay": 0.9999,
    },
    FlowMatchActor3DConfig: {
        "optimizer_lr": 1e-4,
        "optimizer_betas": (0.9, 0.95),
        "optimizer_eps": 1e-8,
        "optimizer_weight_decay": 1e-10,
        "optimizer_grad_clip_norm": 10.0,
        "scheduler_name": None,
        "scheduler_warmup_steps": 500,
        "use_ema": False,
        "ema_power": 2 / 3,
        "ema_max_decay": 0.9999,
    },
    H3DPConfig: {
        "optimizer_lr": 1e-4,
        "optimizer_betas": (0.95, 0.999),
        "optimizer_eps": 1e-8,
        "optimizer_weight_decay": 1e-6,
        "optimizer_grad_clip_norm": 10.0,
        "scheduler_name": "cosine",
        "scheduler_warmup_steps": 500,
        "use_ema": True,
        "ema_power": 0.75,
        "ema_max_decay": 0.9999,
    },
}
# Fields only one policy has: they stay in its own config.
OWN_FIELDS = {
    FlowDiffusion3DConfig: {"ema_inv_gamma": 1.0, "ema_min_decay": 0.0, "ema_update_after_step": 0},
    FlowMatchActor3DConfig: {},
    H3DPConfig: {"ema_copy_restarted_codes": False},
}


def annotated_in_class_body(cls) -> set[str]:
    """Field names the class's own source declares (``name: type`` lines), read from the module's AST."""
    tree = ast.parse(inspect.getsource(inspect.getmodule(cls)))
    (node,) = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == cls.__name__]
    return {s.target.id for s in node.body if isinstance(s, ast.AnnAssign) and isinstance(s.target, ast.Name)}


def test_the_shared_fields_are_declared_once():
    assert SHARED_FIELDS == (
        "optimizer_lr",
        "optimizer_betas",
        "optimizer_eps",
        "optimizer_weight_decay",
        "optimizer_grad_clip_norm",
        "scheduler_name",
        "scheduler_warmup_steps",
        "use_ema",
        "ema_power",
        "ema_max_decay",
    )
    shared_types = typing.get_type_hints(SharedPolicyPresets)
    for cls in CONFIGS:
        assert issubclass(cls, SharedPolicyPresets)
        assert not annotated_in_class_body(cls) & set(SHARED_FIELDS), cls.__name__
        hints = typing.get_type_hints(cls)
        assert {n: hints[n] for n in SHARED_FIELDS} == {n: shared_types[n] for n in SHARED_FIELDS}
        # in the declaration's order, right after PreTrainedConfig's fields (config.json keeps one layout)
        names = [f.name for f in dataclasses.fields(cls)]
        start = names.index("optimizer_lr")
        assert tuple(names[start : start + len(SHARED_FIELDS)]) == SHARED_FIELDS
        assert set(names[:start]) == {f.name for f in dataclasses.fields(PreTrainedConfig)}
    assert typing.get_type_hints(SharedPolicyPresets)["scheduler_name"] == str | None


@pytest.mark.parametrize("config_cls", CONFIGS, ids=lambda c: c.__name__)
def test_each_policy_keeps_its_defaults(config_cls):
    cfg = config_cls()
    assert {n: getattr(cfg, n) for n in SHARED_FIELDS} == DEFAULTS_BEFORE[config_cls]
    assert {n: getattr(cfg, n) for n in OWN_FIELDS[config_cls]} == OWN_FIELDS[config_cls]
    for other in set(CONFIGS) - {config_cls}:
        assert not set(OWN_FIELDS[config_cls]) & {f.name for f in dataclasses.fields(other)}
    adamw = cfg.get_optimizer_preset()
    before = DEFAULTS_BEFORE[config_cls]
    assert (adamw.lr, adamw.betas, adamw.eps, adamw.weight_decay, adamw.grad_clip_norm) == (
        before["optimizer_lr"],
        before["optimizer_betas"],
        before["optimizer_eps"],
        before["optimizer_weight_decay"],
        before["optimizer_grad_clip_norm"],
    )


@pytest.mark.parametrize("config_cls", CONFIGS, ids=lambda c: c.__name__)
def test_shared_fields_parse_from_flags_and_round_trip_through_config_json(config_cls, tmp_path):
    flags = [
        "--optimizer_lr=0.0003",
        "--optimizer_betas=[0.8,0.9]",
        "--optimizer_weight_decay=0.01",
        "--scheduler_name=linear",
        "--scheduler_warmup_steps=7",
        "--use_ema=false",
        "--ema_power=0.5",
    ]
    cfg = draccus.parse(config_cls, args=flags)
    assert (cfg.optimizer_lr, tuple(cfg.optimizer_betas)) == (3e-4, (0.8, 0.9))
    assert cfg.optimizer_weight_decay == 1e-2
    assert (cfg.scheduler_name, cfg.scheduler_warmup_steps) == ("linear", 7)
    assert (cfg.use_ema, cfg.ema_power) == (False, 0.5)
    assert draccus.parse(config_cls, args=["--scheduler_name=null"]).get_scheduler_preset() is None
    # a saved config.json names every shared field under its own key and loads back unchanged
    cfg._save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert {n: saved[n] for n in SHARED_FIELDS} == {
        "optimizer_lr": 3e-4,
        "optimizer_betas": [0.8, 0.9],
        "optimizer_eps": 1e-8,
        "optimizer_weight_decay": 0.01,
        "optimizer_grad_clip_norm": 10.0,
        "scheduler_name": "linear",
        "scheduler_warmup_steps": 7,
        "use_ema": False,
        "ema_power": 0.5,
        "ema_max_decay": 0.9999,
    }
    back = PreTrainedConfig.from_pretrained(tmp_path)
    assert type(back) is config_cls
    assert {n: getattr(back, n) for n in SHARED_FIELDS} == {n: getattr(cfg, n) for n in SHARED_FIELDS}
    # a config.json without the shared keys (hand-written, or older than a field) gets the policy's defaults
    (tmp_path / "config.json").write_text(json.dumps({"type": saved["type"]}))
    bare = PreTrainedConfig.from_pretrained(tmp_path)
    assert {n: getattr(bare, n) for n in SHARED_FIELDS} == DEFAULTS_BEFORE[config_cls]


@pytest.mark.parametrize("config_cls", CONFIGS, ids=lambda c: c.__name__)
def test_bad_ema_settings_fail_at_config_time(config_cls):
    with pytest.raises(
        ValueError,
        match=r"^ema_power must be > 0 and ema_max_decay in \[0, 1\); "
        r"got ema_power=0, ema_max_decay=0.9999$",
    ):
        config_cls(ema_power=0)
    with pytest.raises(ValueError, match=r"ema_max_decay in \[0, 1\); got ema_power=.*, ema_max_decay=1.0"):
        config_cls(ema_max_decay=1.0)


def test_policy_defaults_changes_only_the_defaults_and_rejects_misuse():
    @dataclasses.dataclass
    @policy_defaults(optimizer_lr=5e-4, scheduler_name=None)
    class Probe(SharedPolicyPresets):
        width: int = 3

        def __post_init__(self):  # SharedPolicyPresets' checks, without PreTrainedConfig
            self._check_lr_schedule()
            self._check_ema()

    probe = Probe()
    assert (probe.optimizer_lr, probe.scheduler_name, probe.width) == (5e-4, None, 3)
    assert probe.optimizer_betas == (0.95, 0.999)  # not named: the shared default
    assert [f.name for f in dataclasses.fields(Probe)] == [*SHARED_FIELDS, "width"]
    assert SharedPolicyPresets.optimizer_lr == 1e-4 and SharedPolicyPresets.scheduler_name == "cosine"

    with pytest.raises(
        TypeError,
        match=r"policy_defaults: \['optimizer_momentum'\] are not shared fields; "
        r"the shared fields are \['optimizer_lr', ",
    ):
        policy_defaults(optimizer_momentum=0.9)
    with pytest.raises(TypeError, match=r"Twice declares the shared field\(s\) \['optimizer_lr'\] itself"):

        @policy_defaults(optimizer_lr=5e-4)
        class Twice(SharedPolicyPresets):
            optimizer_lr: float = 2e-4

    with pytest.raises(TypeError, match="Late: @policy_defaults.* must come below @dataclass"):

        @policy_defaults(optimizer_lr=5e-4)
        @dataclasses.dataclass
        class Late(SharedPolicyPresets):
            pass

    with pytest.raises(TypeError, match="Stranger: @policy_defaults.* needs a subclass of SharedPolicyPre"):

        @policy_defaults(optimizer_lr=5e-4)
        class Stranger:
            pass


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
    with pytest.raises(ValueError, match=r"scheduler_name must be null or one of .*got 'cosine_annealing'"):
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
