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
from tests.conftest import run_cli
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


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", ["3dfdp", "3dfa", "h3dp"])
def test_two_process_cpu_ddp_trains_in_sync_and_saves_a_loadable_checkpoint(
    policy_type, metaworld_dataset, tmp_path
):
    from lerobot.policies.factory import get_policy_class

    out, log = tmp_path / "train", tmp_path / "steps"
    args = train_args(policy_type, metaworld_dataset, out, steps=2, save_freq=2)
    if policy_type == "h3dp":
        args += H3DP_RESTARTS
    proc = run_cli([*LAUNCH, str(RECORDER), *args], timeout=600, env={"FLOWPOLICIES_STEP_LOG": str(log)})
    text = proc.stdout + proc.stderr
    assert "Effective batch size: 2 x 2 = 4" in text

    ranks = [read_step_log(log, rank) for rank in (0, 1)]
    assert sorted(ranks[0]) == sorted(ranks[1]) == [1, 2]
    assert ranks[0][1]["loss"] != ranks[1][1]["loss"]  # each rank trained on its own shard
    for step in (1, 2):
        assert ranks[0][step]["state_sha256"] == ranks[1][step]["state_sha256"], (
            f"ranks diverged at step {step}"
        )
    if policy_type == "h3dp":
        restarted = [float(v) for v in re.findall(r"codebook_restarted:([0-9.]+)", text)]
        assert restarted and max(restarted) > 0

    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file()
    policy = get_policy_class(policy_type).from_pretrained(ckpt)
    assert state_hash(policy) == ranks[0][2]["state_sha256"]


@pytest.mark.slow
def test_two_process_resume_continues_the_uninterrupted_ddp_run_exactly(metaworld_dataset, tmp_path):
    """h3dp (the policy with rank-synchronized state): 4 DDP steps vs. DDP steps 3-4 resumed from step 2."""
    straight_out, straight_log = tmp_path / "straight", tmp_path / "straight_steps"
    args = train_args("h3dp", metaworld_dataset, straight_out, steps=4, save_freq=2) + H3DP_RESTARTS
    run_cli([*LAUNCH, str(RECORDER), *args], timeout=600, env={"FLOWPOLICIES_STEP_LOG": str(straight_log)})
    config = straight_out / "checkpoints" / "000002" / "pretrained_model" / "train_config.json"
    resumed_log = tmp_path / "resumed_steps"
    run_cli(
        [
            *LAUNCH,
            str(RECORDER),
            f"--config_path={config}",
            "--resume=true",
            f"--output_dir={tmp_path / 'resumed'}",
        ],
        timeout=600,
        env={"FLOWPOLICIES_STEP_LOG": str(resumed_log)},
    )
    for rank in (0, 1):
        straight, resumed = read_step_log(straight_log, rank), read_step_log(resumed_log, rank)
        assert sorted(resumed) == [3, 4]
        for step in (3, 4):
            assert resumed[step]["loss"] == pytest.approx(straight[step]["loss"], rel=1e-6, abs=0), (
                rank,
                step,
            )
            assert resumed[step]["state_sha256"] == straight[step]["state_sha256"], (rank, step)
