"""The model card's plugin section without a Hub: version, and the eval command from a recording's metadata.

The full card (LeRobot's fields, a real push) is checked by tests/production/test_hub.py; here the parts the
card reads from below the policies: the package version and ``integration/recording.py``.
"""

import json
import shlex
from types import SimpleNamespace

import pytest

import lerobot_flowpolicies
from lerobot_flowpolicies.integration.recording import RECORDING_META, env_config_from_recording
from lerobot_flowpolicies.policies.flow_diffusion.modeling_flow_diffusion import FlowDiffusion3DPolicy
from tests.policies.test_flow_diffusion import small_config

RECORDED = {
    "env": "metaworld_3d",
    "env_config": {
        "task": "door-open-v3",
        "image_height": 64,
        "num_points": 512,
        "a_field_this_version_dropped": 3,
    },
}


@pytest.fixture(scope="module")
def policy():
    return FlowDiffusion3DPolicy(small_config())


def _eval_line(text: str) -> list[str]:
    return shlex.split(next(line for line in text.splitlines() if line.startswith("lerobot-eval ")))


def test_recorded_env_config_drops_fields_this_version_lacks():
    env = env_config_from_recording(RECORDED)
    assert (env.type, env.task, env.image_height, env.num_points) == ("metaworld_3d", "door-open-v3", 64, 512)
    assert env.image_width == 128  # not recorded: the default
    assert not hasattr(env, "a_field_this_version_dropped")


def test_card_names_the_version_and_the_env_that_recorded_the_dataset(policy, tmp_path):
    (tmp_path / RECORDING_META).parent.mkdir(parents=True)
    (tmp_path / RECORDING_META).write_text(json.dumps(RECORDED))
    meta = SimpleNamespace(root=tmp_path, total_episodes=2, total_frames=30)
    text = policy._card_section("local/mw", "3dfdp", None, meta)
    assert RECORDING_META == "meta/flowpolicies_recording.json"  # where flowpolicies-record writes it
    assert f"(`lerobot_policy_flowpolicies` {lerobot_flowpolicies.__version__}, class " in text
    assert "`local/mw` (2 episodes, 30 frames)" in text
    args = _eval_line(text)
    assert args[:2] == ["lerobot-eval", "--policy.path=<hf_user>/<policy_repo_id>"]
    assert args[2:4] == ["--env.type=metaworld_3d", "--env.task=door-open-v3"]
    assert {"--env.image_height=64", "--env.num_points=512"} <= set(args)
    assert not any(a.startswith(("--env.image_width", "--env.a_field")) for a in args)


def test_card_without_a_recording_asks_for_the_env(policy, tmp_path):
    meta = SimpleNamespace(root=tmp_path, total_episodes=1, total_frames=5)  # no recording file
    text = policy._card_section("local/mw", "3dfdp", None, meta)
    assert _eval_line(text)[2:] == [
        "--env.type=<metaworld_3d|aloha_3d>",
        "--env.task=<task>",
        "--eval.n_episodes=10",
    ]
