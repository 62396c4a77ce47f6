"""The plugin as a package index installs it: `python -m build` makes an sdist and a wheel, and the wheel,
installed (not editable) into a fresh venv, finds its presets and protocols, registers with LeRobot and
prints `flowpolicies-bench flags` for every shipped preset.

The fresh venv reuses the dependencies already installed (a path line to this interpreter's
site-packages, after the venv's own), so nothing is downloaded; it runs from a folder outside the
repository, so nothing is imported from the source tree.
"""

from __future__ import annotations

import json
import subprocess
import sys
import sysconfig
import tarfile
import textwrap
import zipfile
from pathlib import Path

import pytest

from lerobot_flowpolicies.bench.machine import REPO_ROOT

CONFIGS = REPO_ROOT / "configs"
SHIPPED = sorted(p.relative_to(CONFIGS).as_posix() for p in CONFIGS.rglob("*") if p.is_file())


def _run(cmd: list[str], cwd: Path, timeout: float = 600, env: dict | None = None) -> str:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, (
        f"{cmd} exited {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    )
    return proc.stdout


@pytest.fixture(scope="module")
def dists(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("dist")
    # no isolation: the build backend (setuptools) is the one installed, so nothing is downloaded
    _run(
        [
            sys.executable,
            "-m",
            "build",
            "--no-isolation",
            "--sdist",
            "--wheel",
            "--outdir",
            str(out),
            str(REPO_ROOT),
        ],
        cwd=out,
    )
    (sdist,) = out.glob("*.tar.gz")
    (wheel,) = out.glob("*.whl")
    return {"sdist": sdist, "wheel": wheel}


@pytest.fixture(scope="module")
def installed(dists, tmp_path_factory) -> Path:
    """A fresh venv with the wheel installed normally; its own site-packages come before the deps'."""
    root = tmp_path_factory.mktemp("wheel_venv")
    venv = root / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=root)
    python = venv / "bin" / "python"
    # --ignore-installed: never look at (let alone uninstall) the editable install the deps' path holds
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(python),
            "install",
            "--no-deps",
            "--no-index",
            "--ignore-installed",
            "--quiet",
            str(dists["wheel"]),
        ],
        cwd=root,
    )
    site = Path(
        _run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], cwd=root).strip()
    )
    (site / "zz_reuse_dependencies.pth").write_text(sysconfig.get_path("purelib") + "\n")
    return venv


def test_sdist_and_wheel_ship_the_presets_and_protocols_unchanged(dists):
    with tarfile.open(dists["sdist"]) as sdist:
        top = sdist.getnames()[0].split("/")[0]
        in_sdist = {
            n.removeprefix(f"{top}/configs/") for n in sdist.getnames() if n.startswith(f"{top}/configs/")
        }
        assert set(SHIPPED) <= in_sdist
        assert {f"{top}/setup.py", f"{top}/_flowpolicies_startup.py", f"{top}/MANIFEST.in"} <= set(
            sdist.getnames()
        )
    with zipfile.ZipFile(dists["wheel"]) as wheel:
        for rel in SHIPPED:
            assert wheel.read(f"lerobot_flowpolicies/configs/{rel}") == (CONFIGS / rel).read_bytes(), rel
        names = set(wheel.namelist())
        assert {"_flowpolicies_startup.py", "lerobot_policy_flowpolicies.pth"} <= names
        assert (
            wheel.read("lerobot_policy_flowpolicies.pth").decode().startswith("import _flowpolicies_startup;")
        )
        assert not any(n.startswith(("tests/", "configs/", "docs/")) for n in names)


def test_installed_wheel_registers_and_prints_every_presets_flags(installed, tmp_path):
    presets = sorted(Path(p).stem for p in SHIPPED if p.startswith("policies/") and p.endswith(".json"))
    protocols = sorted(Path(p).stem for p in SHIPPED if p.startswith("protocols/") and p.endswith(".json"))
    script = textwrap.dedent("""
        import contextlib, io, json, sys
        import lerobot.policies  # LeRobot's own policy types, as lerobot-train imports them
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.envs.configs import EnvConfig
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()  # LeRobot's discovery: finds the installed distribution by name
        import lerobot_flowpolicies
        from lerobot_flowpolicies.bench import cli
        from lerobot_flowpolicies.bench.configs import RunConfig
        from lerobot_flowpolicies.bench.presets import PRESET_DIR, resolve_preset

        flags = {}
        for name in json.loads(sys.argv[1]):
            out = io.StringIO()
            with contextlib.redirect_stdout(out):
                assert cli.main(["flags", name]) == 0, name
            flags[name] = out.getvalue().strip()
        protocols = {}
        for name in json.loads(sys.argv[2]):
            protocols[name] = cli._parse(RunConfig, [f"--config_path=configs/protocols/{name}.json"]).name
        print(json.dumps({
            "package": lerobot_flowpolicies.__file__, "preset_dir": str(PRESET_DIR),
            "policies": sorted(PreTrainedConfig.get_known_choices()), "envs": sorted(EnvConfig.get_known_choices()),
            "config": resolve_preset("3dfa_cpu").config, "flags": flags, "protocols": protocols,
        }))
    """)
    python = installed / "bin" / "python"
    env = {
        "PATH": f"{installed / 'bin'}:/usr/bin:/bin",
        "HF_HUB_OFFLINE": "1",
        "MUJOCO_GL": "egl",
        "HOME": str(tmp_path),
    }
    got = json.loads(
        _run([str(python), "-c", script, json.dumps(presets), json.dumps(protocols)], cwd=tmp_path, env=env)
        .strip()
        .splitlines()[-1]
    )
    site = str(installed)
    assert got["package"].startswith(site) and got["preset_dir"].startswith(site), got["package"]
    assert {"3dfdp", "3dfa", "h3dp", "act", "diffusion"} <= set(got["policies"]) and "metaworld_3d" in got[
        "envs"
    ]
    assert got["config"] == "configs/policies/3dfa_cpu.json"  # rows name the user-visible path
    assert sorted(got["flags"]) == presets
    for name, line in got["flags"].items():
        assert line.startswith("--policy.type="), (name, line)
    assert got["protocols"]["cpu"] == "cpu" and sorted(got["protocols"]) == protocols
    # the console script, as a user types it
    line = _run([str(installed / "bin" / "flowpolicies-bench"), "flags", "3dfa_cpu"], cwd=tmp_path, env=env)
    assert line.strip() == got["flags"]["3dfa_cpu"]
