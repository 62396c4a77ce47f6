"""Discovery the way users meet it: LeRobot's own CLIs list our types; a broken plugin is loud."""

import sys
import textwrap

from lerobot_flowpolicies._registry import REGISTERING_MODULES
from tests.conftest import run_cli

OUR_ENV_TYPES = ("metaworld_3d",)


def _our_policy_types():
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_flowpolicies  # noqa: F401

    return [name for name, cls in PreTrainedConfig.get_known_choices().items() if cls.__module__.startswith("lerobot_flowpolicies")]


def test_lerobot_eval_help_lists_env_types():
    out = run_cli(["lerobot-eval", "--help"], timeout=300).stdout
    for env_type in OUR_ENV_TYPES:
        assert env_type in out


def test_lerobot_train_help_lists_policy_types():
    out = run_cli(["lerobot-train", "--help"], timeout=300).stdout
    for policy_type in _our_policy_types():
        assert policy_type in out


def test_import_is_light():
    code = "import sys, lerobot_flowpolicies; print(sorted(m for m in ('mujoco','metaworld','gym_aloha','diffusers','torchvision') if m in sys.modules))"
    import subprocess

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "mujoco" not in out and "metaworld" not in out and "gym_aloha" not in out


def test_registry_modules_exist():
    import importlib

    for name in REGISTERING_MODULES:
        importlib.import_module(name)


def test_broken_plugin_import_is_loud(tmp_path):
    """LeRobot logs and skips failing plugins; ours turns the failure into an exit with the cause."""
    fake = tmp_path / "lerobot_flowpolicies"
    fake.mkdir()
    (fake / "__init__.py").write_text(textwrap.dedent("raise ImportError('simulated broken install')\n"))
    proc = run_cli(["lerobot-eval", "--help"], check=False, timeout=300, env={"PYTHONPATH": str(tmp_path)})
    assert proc.returncode != 0
    assert "plugin failed to import" in proc.stderr and "simulated broken install" in proc.stderr
