"""aloha_3d through LeRobot's own tools: record -> LeRobotDataset -> built-in ACT -> lerobot-eval."""

import json

import pytest

from lerobot_flowpolicies.integration import keys
from tests.conftest import TWO_STEP_TRAIN_ARGS, eval_one_episode, run_cli

ALOHA_SMALL = [
    "--env.type=aloha_3d",
    "--env.task=AlohaTransferCube-v0",
    "--env.image_height=48",
    "--env.image_width=64",
    "--env.num_points=128",
]


@pytest.mark.slow
def test_record_train_act_and_eval_aloha_3d(tmp_path, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "aloha_joint"
    run_cli(
        [
            "flowpolicies-record",
            *ALOHA_SMALL,
            "--env.control=joint",
            "--num_episodes=1",
            "--dataset.repo_id=local/aloha_joint",
            f"--dataset.root={root}",
            "--scene_flow=true",
        ]
    )
    ds = LeRobotDataset("local/aloha_joint", root=root)
    assert ds.num_episodes == 1 and ds[0][keys.ACTION].shape == (14,)
    assert ds[0][keys.FLOW_DISPLACEMENTS].shape == (16, 100, 3)
    # the carried cube moves: some query points have non-zero labelled flow during the episode
    moving = max(float(ds[i][keys.FLOW_DISPLACEMENTS].abs().sum()) for i in range(100, len(ds), 40))
    assert moving > 0
    viz = tmp_path / "viz"  # the viewer handles the bimanual recording (two ee poses, carried-cube flow)
    from lerobot_flowpolicies.tools.viz import main as viz_main

    viz_args = ["--repo_id=local/aloha_joint", f"--root={root}", "--episode=0", "--snapshot_frame=150"]
    monkeypatch.setattr("sys.argv", ["flowpolicies-viz", *viz_args, f"--output_dir={viz}"])
    viz_main()  # the console script's main, in process (one LeRobot import fewer)
    assert (viz / "episode_0.rrd").stat().st_size > 10_000
    assert (viz / "episode_0_frame_150.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    features = json.dumps(
        {
            keys.OBS_STATE: {"type": "STATE", "shape": [14]},
            keys.rgb_key("top"): {"type": "VISUAL", "shape": [3, 48, 64]},
        }
    )
    out = tmp_path / "act"
    run_cli(
        [
            "lerobot-train",
            "--policy.type=act",
            "--policy.pretrained_backbone_weights=null",
            "--dataset.repo_id=local/aloha_joint",
            f"--dataset.root={root}",
            *TWO_STEP_TRAIN_ARGS,
            f"--output_dir={out}",
            "--policy.dim_model=64",
            "--policy.n_heads=2",
            "--policy.dim_feedforward=128",
            "--policy.chunk_size=8",
            "--policy.n_action_steps=8",
            f"--policy.input_features={features}",
        ]
    )
    eval_one_episode(
        out / "checkpoints/last/pretrained_model", [*ALOHA_SMALL, "--env.episode_length=8"], tmp_path / "eval"
    )
