"""Discovery the way users meet it: LeRobot's own CLIs list our types; a broken plugin is loud."""

import json
import subprocess
import sys
import textwrap

import pytest

from lerobot_flowpolicies._registry import REGISTERING_MODULES
from tests.conftest import run_cli

# What a user's `lerobot-train` / `lerobot-eval` must find, spelled out: a registration that breaks
# (a renamed type, a module dropped from the registry list) fails here instead of shrinking a loop.
OUR_POLICY_TYPES = {"3dfdp", "3dfa", "h3dp"}
OUR_ENV_TYPES = {"metaworld_3d", "aloha_3d"}

# LeRobot's CLIs call register_third_party_plugins() first, then parse against the config registries;
# a fresh interpreter, so nothing the test process imported can stand in for the plugin discovery.
DISCOVER = textwrap.dedent("""
    import json, sys
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import EnvConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    before = "lerobot_flowpolicies" in sys.modules
    register_third_party_plugins()

    def ours(registry):
        return sorted(name for name, cls in registry.get_known_choices().items()
                      if cls.__module__.startswith("lerobot_flowpolicies."))

    heavy = sorted(m for m in ("mujoco", "metaworld", "gym_aloha") if m in sys.modules)
    print(json.dumps({"imported_before": before, "policies": ours(PreTrainedConfig), "envs": ours(EnvConfig),
                      "heavy_modules": heavy}))
""")


@pytest.fixture(scope="module")
def discovered(tmp_path_factory) -> dict:
    """What a fresh interpreter finds, run outside the checkout (the installed package, as a user has it)."""
    proc = subprocess.run(
        [sys.executable, "-c", DISCOVER],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path_factory.mktemp("discovery"),
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_lerobots_plugin_discovery_registers_exactly_our_types_in_a_fresh_process(discovered):
    found = discovered
    assert found["imported_before"] is False  # the registration below is the plugin discovery's doing
    assert set(found["policies"]) == OUR_POLICY_TYPES, (
        f"policy types: expected {OUR_POLICY_TYPES}, found {found}"
    )
    assert set(found["envs"]) == OUR_ENV_TYPES, f"env types: expected {OUR_ENV_TYPES}, found {found}"


def test_lerobot_eval_help_lists_env_types():
    out = run_cli(["lerobot-eval", "--help"], timeout=300).stdout
    missing = [env_type for env_type in sorted(OUR_ENV_TYPES) if env_type not in out]
    assert not missing, f"lerobot-eval --help does not list {missing}"


def test_lerobot_train_help_lists_policy_types():
    out = run_cli(["lerobot-train", "--help"], timeout=300).stdout
    missing = [policy_type for policy_type in sorted(OUR_POLICY_TYPES) if policy_type not in out]
    assert not missing, f"lerobot-train --help does not list {missing}"


def test_import_is_light(discovered):
    """Registering imports no simulator (the same fresh process: the plugin import is all that ran)."""
    assert discovered["heavy_modules"] == []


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
