"""Two-process DDP training on CPU (gloo) through `accelerate launch`, for all three policies.

`accelerate launch --cpu --num_processes 2` starts ONE process (accelerate's simple launcher; the
log says "Effective batch size: 2 x 1"): multi-process runs on CPU go through the torchrun launcher,
`--multi_gpu`, and lerobot-train's `--policy.device=cpu` makes each process a gloo CPU rank.
Checked: two ranks really ran on different shards, stayed bit-identical after every step
(gradients all-reduced; h3dp's data-driven codebook init and dead-code restarts synchronized), and
the checkpoint loads into exactly the trained state, and a two-process resume continues the
two-process run exactly.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import lerobot_flowpolicies  # noqa: F401  (registers the policies)
from tests.conftest import free_port, run_cli
from tests.production.record_train import read_step_log, state_hash, train_args

RECORDER = Path(__file__).with_name("record_train.py")
LAUNCH = [
    "accelerate",
    "launch",
    "--multi_gpu",
    "--num_processes",
    "2",
    "--num_machines",
    "1",
    "--mixed_precision",
    "no",
    "--dynamo_backend",
    "no",
]


def launch() -> list[str]:
    """The launcher with a rendezvous port of its own (torchrun's default 29500 may be taken)."""
    return [*LAUNCH, "--main_process_port", str(free_port())]


# h3dp: codes fall dead after one step (use EMA 0.1 * 1 + 0.9 * count < 0.5), so the restart runs under DDP
H3DP_RESTARTS = ["--policy.dead_code_decay=0.1", "--policy.dead_code_threshold=0.5"]


def test_every_trainable_parameter_gets_a_gradient_from_the_3dfa_backbone():
    """DDP needs no unused-parameter search: the feature pyramid keeps only the path to its output level."""
    import torch

    from lerobot_flowpolicies.nn.image_backbones import ImageFeaturePyramid

    for stages, stride in ((2, 8), (4, 8), (4, 16), (4, 32), (4, 4)):
        net = ImageFeaturePyramid("resnet18", 16, stride, None, stages, use_group_norm=True)
        out = net(torch.rand(1, 3, 64, 64))
        assert out.shape == (1, 16, 64 // stride, 64 // stride)
        out.square().mean().backward()
        unused = [n for n, p in net.named_parameters() if p.requires_grad and p.grad is None]
        assert not unused, (stages, stride, unused)


@pytest.fixture(scope="module")
def ddp_runs(metaworld_dataset, tmp_path_factory):
    """policy type -> (output dir, launcher output, per-rank step logs) of one 2-process run. h3dp's runs 4
    steps checkpointed at 2 and 4, so the resume test below continues it instead of training its own."""
    cache: dict[str, tuple] = {}

    def get(policy_type: str):
        if policy_type not in cache:
            root = tmp_path_factory.mktemp(f"ddp_{policy_type}")
            out, log = root / "train", root / "steps"
            steps = 4 if policy_type == "h3dp" else 2
            args = train_args(policy_type, metaworld_dataset, out, steps=steps, save_freq=2)
            if policy_type == "h3dp":
                args += H3DP_RESTARTS
            proc = run_cli(
                [*launch(), str(RECORDER), *args], timeout=600, env={"FLOWPOLICIES_STEP_LOG": str(log)}
            )
            cache[policy_type] = (out, proc.stdout + proc.stderr, [read_step_log(log, r) for r in (0, 1)])
        return cache[policy_type]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", ["3dfdp", "3dfa", "h3dp"])
def test_two_process_cpu_ddp_trains_in_sync_and_saves_a_loadable_checkpoint(policy_type, ddp_runs):
    from lerobot.policies.factory import get_policy_class

    out, text, ranks = ddp_runs(policy_type)
    assert "Effective batch size: 2 x 2 = 4" in text
    steps = sorted(ranks[0])
    assert steps == sorted(ranks[1]) == list(range(1, len(steps) + 1)) and len(steps) >= 2
    assert ranks[0][1]["loss"] != ranks[1][1]["loss"]  # each rank trained on its own shard
    for step in steps:
        assert ranks[0][step]["state_sha256"] == ranks[1][step]["state_sha256"], (
            f"ranks diverged at step {step}"
        )
    if policy_type == "h3dp":
        restarted = [float(v) for v in re.findall(r"codebook_restarted:([0-9.]+)", text)]
        assert restarted and max(restarted) > 0

    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file()
    policy = get_policy_class(policy_type).from_pretrained(ckpt)
    assert state_hash(policy) == ranks[0][steps[-1]]["state_sha256"]


@pytest.mark.slow
def test_two_process_resume_continues_the_uninterrupted_ddp_run_exactly(ddp_runs, tmp_path):
    """h3dp (the policy with rank-synchronized state): 4 DDP steps vs. DDP steps 3-4 resumed from step 2."""
    straight_out, _, straight_ranks = ddp_runs("h3dp")
    config = straight_out / "checkpoints" / "000002" / "pretrained_model" / "train_config.json"
    resumed_log = tmp_path / "resumed_steps"
    run_cli(
        [
            *launch(),
            str(RECORDER),
            f"--config_path={config}",
            "--resume=true",
            f"--output_dir={tmp_path / 'resumed'}",
        ],
        timeout=600,
        env={"FLOWPOLICIES_STEP_LOG": str(resumed_log)},
    )
    for rank in (0, 1):
        straight, resumed = straight_ranks[rank], read_step_log(resumed_log, rank)
        assert sorted(resumed) == [3, 4]
        for step in (3, 4):
            assert resumed[step]["loss"] == pytest.approx(straight[step]["loss"], rel=1e-6, abs=0), (
                rank,
                step,
            )
            assert resumed[step]["state_sha256"] == straight[step]["state_sha256"], (rank, step)
