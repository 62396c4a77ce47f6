"""The speed-profiling helpers behind docs/speed.md: module timing hooks, op shares, interleaved env steps."""

import torch

from lerobot_flowpolicies.studies.env_profile import interleaved_steps
from lerobot_flowpolicies.studies.model_profile import module_times, op_profile


class _Denoiser(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU())
        self.step = torch.nn.Linear(8, 8)

    def forward(self, x, passes=3):
        h = self.encoder(x)
        for _ in range(passes):
            h = self.step(h)
        return h


def test_module_times_counts_calls_per_chunk_and_nests_names():
    model = _Denoiser()
    times = module_times(model, lambda: model(torch.randn(2, 4)), max_depth=2, repeats=2)
    assert times["step"]["calls"] == 3 and times["encoder"]["calls"] == 1
    assert times["encoder.0"]["calls"] == 1 and times["encoder.1"]["calls"] == 1
    assert all(v["ms"] >= 0 for v in times.values())
    assert not model._forward_hooks and not model.step._forward_pre_hooks  # hooks removed


def test_op_profile_reports_aten_share_and_heaviest_ops():
    a = torch.randn(64, 64)
    prof = op_profile(lambda: [a @ a for _ in range(3)], top=2)
    assert prof["top_ops"] and all(op["op"].startswith("aten::") for op in prof["top_ops"])
    assert any(op["op"] == "aten::mm" and op["calls"] == 3 for op in prof["top_ops"])
    assert 0.0 <= prof["outside_aten_fraction"] <= 1.0


class _LoggingEnv:
    def __init__(self, name, log):
        self.name, self.log = name, log

    def step(self, action):
        self.log.append((self.name, float(action[0])))


def test_env_steps_are_interleaved_in_rotating_order_with_the_same_actions():
    log = []
    envs = {n: _LoggingEnv(n, log) for n in ("after", "before", "stock")}
    out = interleaved_steps(envs, [[0.0], [1.0], [2.0]], reference={"before": True})
    assert [n for n, _ in log] == [
        "after",
        "before",
        "stock",
        "before",
        "stock",
        "after",
        "stock",
        "after",
        "before",
    ]
    assert [a for _, a in log] == [0.0] * 3 + [1.0] * 3 + [2.0] * 3
    assert set(out) == {"after", "before", "stock"} and all(v["mean_ms"] >= 0 for v in out.values())


def test_train_option_variants_parse_fields_as_json_and_refuse_unknown_suffixes():
    import pytest

    from lerobot_flowpolicies.studies.train_options import Variant, parse_variant

    assert parse_variant("3dfa_cpu") == Variant("3dfa_cpu", "3dfa_cpu", {}, None)
    v = parse_variant(" 3dfa_cpu:attention_dropout=0,backbone=resnet18,augment_zoom_range=[0.9,1.1]@bf16 ")
    assert (v.preset, v.autocast) == ("3dfa_cpu", "bf16")
    assert v.fields == {"attention_dropout": 0, "backbone": "resnet18", "augment_zoom_range": [0.9, 1.1]}
    with pytest.raises(ValueError, match="the only autocast suffix is '@bf16', found '@fp16'"):
        parse_variant("3dfa_cpu@fp16")
    with pytest.raises(ValueError, match="expected field=value after ':', found 'dropout'"):
        parse_variant("3dfa_cpu:dropout")
