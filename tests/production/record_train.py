"""Run LeRobot's own `lerobot-train` and record every step's exact loss and a per-rank weight hash.

LeRobot logs the loss rounded to 3 decimals (AverageMeter ":.3f") and has no machine-readable log
besides W&B, so the resume and multi-process tests run the unchanged entry point
(`lerobot.scripts.lerobot_train.main`) with `update_policy` wrapped: after each optimizer step the
wrapper appends {"step", "rank", "loss", "state_sha256"} to `$FLOWPOLICIES_STEP_LOG.rank<R>.jsonl`.
`state_sha256` hashes every parameter and buffer of the unwrapped policy, so ranks that drifted apart
under DDP (e.g. a data-dependent in-place update done on one rank only) show different hashes.

    FLOWPOLICIES_STEP_LOG=/tmp/steps python -m tests.production.record_train --policy.type=... ...
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import torch

# `accelerate launch <this file>` runs it as a script: make `tests` importable like `-m` does.
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def state_hash(module) -> str:
    """sha256 over the raw bytes of every tensor of ``module.state_dict()`` in key order."""
    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def install_step_recorder() -> None:
    """Wrap `update_policy` so each step appends its record to `$FLOWPOLICIES_STEP_LOG.rank<R>.jsonl`."""
    from lerobot.scripts import lerobot_train

    log_base = os.environ["FLOWPOLICIES_STEP_LOG"]
    rank = int(os.environ.get("RANK", "0"))
    log_path = Path(f"{log_base}.rank{rank}.jsonl")
    original = lerobot_train.update_policy

    def recording_update_policy(train_metrics, policy, batch, optimizer, grad_clip_norm, accelerator, **kw):
        out = original(train_metrics, policy, batch, optimizer, grad_clip_norm, accelerator, **kw)
        record = {
            "step": train_metrics.steps + 1,  # the tracker's step counter is advanced after this call
            "rank": rank,
            "loss": train_metrics.metrics["loss"].val,
            "state_sha256": state_hash(accelerator.unwrap_model(policy)),
        }
        with log_path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        return out

    lerobot_train.update_policy = recording_update_policy


def main() -> None:
    from lerobot.scripts import lerobot_train

    install_step_recorder()
    lerobot_train.main()


# Model sizes of the end-to-end tests in tests/policies/ (a lerobot-train step takes seconds on CPU).
TINY_POLICY_ARGS = {
    "3dfdp": [
        "--policy.down_dims=[32,64]",
        "--policy.flow_transformer_dim=32",
        "--policy.flow_transformer_layers=1",
        "--policy.flow_transformer_heads=4",
        "--policy.num_inference_steps=2",
        "--policy.n_groups=4",
        "--policy.action_flow_source=predicted",
    ],
    "3dfa": [
        "--policy.backbone=resnet18",
        "--policy.backbone_num_stages=2",
        "--policy.use_group_norm=true",
        "--policy.num_self_attn_layers=1",
        "--policy.horizon=8",
        "--policy.n_action_steps=4",
    ],
    "h3dp": [
        "--policy.encoder_channels=[4,8]",
        "--policy.codebook_size=32",
        "--policy.codebook_dim=16",
        "--policy.scales=[[1,1],[2,2],[3,3],[4,4]]",
        "--policy.down_dims=[16,32]",
        "--policy.n_groups=4",
        "--policy.num_inference_steps=4",
        "--policy.depth_min=0.5",
        "--policy.depth_max=2.0",
    ],
}


def train_args(
    policy_type: str, dataset_root: Path, output_dir: Path, steps: int, save_freq: int
) -> list[str]:
    """lerobot-train arguments for a tiny CPU run of ``policy_type`` on the `metaworld_dataset` fixture."""
    return [
        f"--policy.type={policy_type}",
        *TINY_POLICY_ARGS[policy_type],
        "--dataset.repo_id=local/mw_test",
        f"--dataset.root={dataset_root}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--steps={steps}",
        "--batch_size=2",
        "--num_workers=0",
        f"--save_freq={save_freq}",
        "--log_freq=1",
        "--wandb.enable=false",
        f"--output_dir={output_dir}",
    ]


def read_step_log(log_base: Path | str, rank: int = 0) -> dict[int, dict]:
    """{step: record} of one rank's log written by this wrapper."""
    lines = Path(f"{log_base}.rank{rank}.jsonl").read_text().splitlines()
    return {r["step"]: r for r in map(json.loads, lines)}


if __name__ == "__main__":
    main()
