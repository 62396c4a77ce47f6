"""Hub round trip, model card and strict loading for 3dfdp, 3dfa and h3dp.

The round trip runs LeRobot's real `lerobot-train --policy.push_to_hub=true` with only the network
calls replaced (tests/production/hub_capture.py): what would be uploaded lands in a local folder,
which must then load (strictly) to the same actions as the run's checkpoint and hold, byte for byte,
every file of that checkpoint, so `lerobot-eval --policy.path=<that folder>` runs what the policies'
end-to-end tests evaluate (the training is conftest's `tiny_training`, shared with those tests).
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import shutil
from pathlib import Path

import draccus
import pytest
import torch
from huggingface_hub import ModelCard
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from safetensors.torch import load_file, save_file

import lerobot_flowpolicies  # noqa: F401  (registers the policies)
from lerobot_flowpolicies.integration.pretrained import (
    CheckpointMismatchError,
    FlowPolicyPretrained,
    training_command,
)
from lerobot_flowpolicies.policies.flow_diffusion.modeling_flow_diffusion import FlowDiffusion3DPolicy
from lerobot_flowpolicies.policies.flowmatch_actor.modeling_flowmatch_actor import FlowMatchActor3DPolicy
from lerobot_flowpolicies.policies.h3dp.modeling_h3dp import H3DPPolicy
from tests.policies.test_flow_diffusion import obs_step, small_config

POLICY_CLASSES = {"3dfdp": FlowDiffusion3DPolicy, "3dfa": FlowMatchActor3DPolicy, "h3dp": H3DPPolicy}
# The papers' arXiv ids (docs/policies/*.md).
ARXIV = {"3dfdp": "2509.18676", "3dfa": "2508.11002", "h3dp": "2505.07819"}


def _actions(policy: PreTrainedPolicy, batch: dict, seed: int = 0) -> torch.Tensor:
    policy.eval()
    policy.reset()
    torch.manual_seed(seed)
    return policy.select_action(dict(batch))


# ---------------------------------------------------------------------------------------------
# lerobot-train --policy.push_to_hub=true -> captured repo -> from_pretrained, the checkpoint's bytes
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("policy_type", list(POLICY_CLASSES))
def test_push_to_hub_round_trip(policy_type, metaworld_dataset, tiny_training):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    policy_cls = POLICY_CLASSES[policy_type]
    run = tiny_training(policy_type)  # lerobot-train --policy.push_to_hub=true, 4 steps
    repo_id, capture, train_args = run.repo_id, run.capture, run.train_args

    # what was sent: three commits (policy, preprocessor, postprocessor) into one repo
    commits = [json.loads(line) for line in (capture / "commits.jsonl").read_text().splitlines()]
    assert [c["repo_id"] for c in commits] == [repo_id] * 3
    assert {"model.safetensors", "config.json", "train_config.json", "README.md"} <= set(commits[0]["files"])
    assert (
        "policy_preprocessor.json" in commits[1]["files"]
        and "policy_postprocessor.json" in commits[2]["files"]
    )
    pushed = capture / repo_id
    assert json.loads((pushed / "config.json").read_text())["type"] == policy_type
    train_cfg = json.loads((pushed / "train_config.json").read_text())
    assert train_cfg["policy"]["type"] == policy_type and train_cfg["dataset"]["repo_id"] == "local/mw_test"
    for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
        steps = json.loads((pushed / name).read_text())["steps"]
        assert any(
            s.get("registry_name") in ("normalizer_processor", "unnormalizer_processor") for s in steps
        )
    assert list(pushed.glob("policy_preprocessor_step_*.safetensors"))

    # the model card: LeRobot's fields plus policy type, paper, dataset, training command, how to load
    card = ModelCard.load(pushed / "README.md")
    assert card.data.license == "apache-2.0" and card.data.library_name == "lerobot"
    assert {policy_type, "lerobot", "robotics", f"arxiv:{ARXIV[policy_type]}"} <= set(card.data.tags)
    assert card.data.datasets in ("local/mw_test", ["local/mw_test"])
    text = card.text
    paper = policy_cls.paper
    assert f"--policy.type={policy_type}" in text and paper.title in text and paper.authors[0] in text
    assert f"https://arxiv.org/abs/{ARXIV[policy_type]}" in text and "`local/mw_test`" in text
    assert (
        "import lerobot_flowpolicies" in text
        and f'{policy_cls.__name__}.from_pretrained("{repo_id}")' in text
    )
    eval_line = next(line for line in text.splitlines() if line.startswith("lerobot-eval "))
    card_env_args = [a for a in shlex.split(eval_line) if a.startswith("--env.")]
    # the env that recorded the dataset, with the sizes the policy's inputs were built for
    assert f"--policy.path={repo_id}" in eval_line and {
        "--env.type=metaworld_3d",
        "--env.task=drawer-open-v3",
        "--env.image_height=64",
        "--env.num_points=512",
    } <= set(card_env_args)
    command = text.split("trained with (the command line as run):\n\n```bash\n", 1)[1].split("\n```", 1)[0]
    assert shlex.split(command.replace("\\\n", " ")) == ["lerobot-train", *train_args]

    # the pushed folder loads strictly to the checkpoint's weights and actions
    ckpt = run.checkpoint
    from_hub, from_ckpt = policy_cls.from_pretrained(pushed), policy_cls.from_pretrained(ckpt)
    hub_sd, ckpt_sd = from_hub.state_dict(), from_ckpt.state_dict()
    assert hub_sd.keys() == ckpt_sd.keys() == load_file(str(pushed / "model.safetensors")).keys()
    assert all(torch.equal(hub_sd[k], ckpt_sd[k]) for k in hub_sd)
    pre, _ = make_pre_post_processors(from_hub.config, pretrained_path=str(pushed))
    frame = LeRobotDataset("local/mw_test", root=metaworld_dataset)[5]
    batch = pre({k: frame[k][None] for k in from_hub.config.input_features})
    hub_action = _actions(from_hub, batch)
    assert hub_action.shape == (1, from_hub.config.output_features["action"].shape[0])
    assert torch.isfinite(hub_action).all()
    assert torch.equal(hub_action, _actions(from_ckpt, batch))

    # every file lerobot-eval reads from a policy path (config, weights, processors) is the checkpoint's,
    # byte for byte: evaluating the pushed folder is evaluating the checkpoint (the end-to-end tests do)
    ckpt_files = sorted(p.name for p in ckpt.iterdir())
    assert {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= set(ckpt_files)
    differ = [name for name in ckpt_files if (pushed / name).read_bytes() != (ckpt / name).read_bytes()]
    assert not differ, f"pushed files that differ from the checkpoint's: {differ}"
    assert sorted(p.name for p in pushed.iterdir()) == sorted([*ckpt_files, "README.md"])


# ---------------------------------------------------------------------------------------------
# strict loading
# ---------------------------------------------------------------------------------------------
@pytest.fixture
def saved_policy(tmp_path) -> tuple[FlowDiffusion3DPolicy, Path]:
    torch.manual_seed(0)
    policy = FlowDiffusion3DPolicy(small_config())
    policy.save_pretrained(tmp_path / "ok")
    return policy, tmp_path / "ok"


def _tampered(src: Path, dest: Path, edit_weights=None, edit_config=None) -> Path:
    shutil.copytree(src, dest)
    if edit_weights is not None:
        weights = load_file(str(dest / "model.safetensors"))
        edit_weights(weights)
        save_file(weights, str(dest / "model.safetensors"))
    if edit_config is not None:
        cfg = json.loads((dest / "config.json").read_text())
        edit_config(cfg)
        (dest / "config.json").write_text(json.dumps(cfg))
    return dest


def test_correct_checkpoint_loads_strictly_with_identical_outputs(saved_policy):
    policy, path = saved_policy
    loaded = FlowDiffusion3DPolicy.from_pretrained(path)
    assert all(torch.equal(t, loaded.state_dict()[k]) for k, t in policy.state_dict().items())
    assert torch.equal(_actions(policy, obs_step(3)), _actions(loaded, obs_step(3)))


def test_renamed_key_is_refused_naming_both_names(saved_policy, tmp_path):
    _, path = saved_policy
    key = "model.action_unet.final.1.weight"

    def rename(weights):
        weights["model.action_unet.final.1.weight_v2"] = weights.pop(key)

    bad = _tampered(path, tmp_path / "renamed", edit_weights=rename)
    with pytest.raises(CheckpointMismatchError) as err:
        FlowDiffusion3DPolicy.from_pretrained(bad)
    msg = str(err.value)
    assert str(bad / "model.safetensors") in msg
    assert f"1 missing key(s) (in the model, not in the file): {key}\n" in msg
    assert f"1 unexpected key(s) (in the file, not in the model): {key}_v2\n" in msg


def test_dropped_keys_are_refused_with_count_and_first_few(saved_policy, tmp_path):
    _, path = saved_policy
    dropped = sorted(k for k in load_file(str(path / "model.safetensors")) if k.startswith("ema.averaged."))
    assert len(dropped) > 5

    def drop(weights):
        for k in dropped:
            del weights[k]

    bad = _tampered(path, tmp_path / "dropped", edit_weights=drop)
    with pytest.raises(CheckpointMismatchError, match=rf"{len(dropped)} missing key\(s\)") as err:
        FlowDiffusion3DPolicy.from_pretrained(bad)
    msg = str(err.value)
    listed = [k for k in dropped if k in msg]
    assert len(listed) == 5 and f"(+{len(dropped) - 5} more)" in msg and "unexpected" not in msg


def test_config_that_changes_a_shape_is_refused_naming_key_and_shapes(saved_policy, tmp_path):
    _, path = saved_policy
    bad = _tampered(path, tmp_path / "shape", edit_config=lambda c: c.update(encoder_output_dim=24))
    with pytest.raises(CheckpointMismatchError, match=r"shape mismatch\(es\)") as err:
        FlowDiffusion3DPolicy.from_pretrained(bad)
    # the PointNet projection writes encoder_output_dim features: saved 16, config now asks for 24
    assert "model.point_encoder.projection.0.weight: file [16, 64] vs model [24, 64]" in str(err.value)


def test_every_policy_names_its_paper_and_a_policy_without_one_is_rejected():
    assert {cls.name: cls.paper.arxiv_id for cls in POLICY_CLASSES.values()} == ARXIV
    with pytest.raises(TypeError, match="must define `paper = PaperInfo"):
        type(
            "NoPaperPolicy",
            (FlowPolicyPretrained, PreTrainedPolicy),
            {"config_class": FlowDiffusion3DPolicy.config_class, "name": "no_paper"},
        )


# ---------------------------------------------------------------------------------------------
# the training command in the card
# ---------------------------------------------------------------------------------------------
def _train_cfg() -> TrainPipelineConfig:
    return TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/mw_test", root="/data/mw_test"),
        policy=small_config(repo_id="user/x", down_dims=(16, 32)),
        steps=7,
        batch_size=3,
        num_workers=0,
    )


def test_training_command_is_argv_inside_lerobot_train():
    argv = ["/venv/bin/lerobot-train", "--policy.type=3dfdp", "--dataset.repo_id=a b/c"]
    command, source = training_command(_train_cfg(), argv=argv)
    assert source == "the command line as run"
    assert command == "lerobot-train \\\n  --policy.type=3dfdp \\\n  '--dataset.repo_id=a b/c'"


def test_training_command_rebuilt_from_config_parses_back_to_the_same_config():
    cfg = _train_cfg()
    command, source = training_command(cfg, argv=["pytest"])
    assert source == "rebuilt from the training config" and "--policy.type=3dfdp" in command
    assert "'--policy.down_dims=[16,32]'" in command and "--steps=7" in command
    back = draccus.parse(TrainPipelineConfig, args=shlex.split(command.replace("\\\n", " "))[1:])
    assert (back.steps, back.batch_size, back.num_workers) == (7, 3, 0)
    assert (back.dataset.repo_id, back.dataset.root) == ("local/mw_test", "/data/mw_test")
    for f in dataclasses.fields(cfg.policy):
        if f.name not in ("input_features", "output_features"):
            assert getattr(back.policy, f.name) == getattr(cfg.policy, f.name), f.name
