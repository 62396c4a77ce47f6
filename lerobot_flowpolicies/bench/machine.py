"""What a result was measured on: machine, git commit, package versions.

Absolute times on shared machines are noise; these fields let a reader judge which rows are
comparable (same CPU model, core count, commit and library versions).
"""

from __future__ import annotations

import os
import platform
import subprocess
from functools import cache
from importlib import metadata
from pathlib import Path

# Versions that change what a policy learns or how fast it runs.
TRACKED_PACKAGES = (
    "lerobot",
    "lerobot_policy_flowpolicies",
    "torch",
    "torchvision",
    "diffusers",
    "mujoco",
    "metaworld",
    "gym-aloha",
    "gymnasium",
    "numpy",
)

_PACKAGE_PARENT = Path(__file__).resolve().parents[2]
# A checkout (a clone, an editable install) has pyproject.toml beside the package and keeps outputs/ and
# docs/results/ there; an installed wheel sits in site-packages, where they do not belong: there the
# working directory stands in for the repository root.
IN_CHECKOUT = (_PACKAGE_PARENT / "pyproject.toml").is_file()
REPO_ROOT = _PACKAGE_PARENT if IN_CHECKOUT else Path.cwd()


def repo_relative(path) -> str:
    """Paths in result JSONs are repo-relative so that rows read the same on every clone (and install)."""
    from lerobot_flowpolicies.bench.shipped import as_configs_relative

    shipped = as_configs_relative(path)
    if shipped is not None:
        return shipped
    try:
        return str(Path(path).resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _memory_gb() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                return round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    return None


def _gpus() -> list[dict]:
    """GPUs torch can see (empty list on CPU-only machines; never initialises CUDA if torch is absent)."""
    try:
        import torch
    except ImportError:
        return []
    if not torch.cuda.is_available():
        return []
    out = []
    for i in range(torch.cuda.device_count()):
        props = torch.cuda.get_device_properties(i)
        out.append({"name": props.name, "memory_gb": round(props.total_memory / 1024**3, 1)})
    return out


@cache
def machine_info() -> dict:
    gpus = _gpus()
    return {
        "cpu": _cpu_model(),
        "cores": _usable_cores(),
        "memory_gb": _memory_gb(),
        "gpu": gpus[0]["name"] if gpus else None,
        "gpus": gpus,
        "hostname": platform.node(),
        "os": platform.platform(),
        "python": platform.python_version(),
    }


def machine_label(machine: dict) -> str:
    """Short human label for tables: '2x AMD EPYC' or 'NVIDIA H100 (16 cores)'."""
    if machine.get("gpu"):
        return f"{machine['gpu']} ({machine.get('cores', '?')} cores)"
    return f"{machine.get('cores', '?')}-core {machine.get('cpu', '?')}"


def git_commit(repo: Path | None = None) -> str:
    """HEAD commit, suffixed '-dirty' when tracked files differ from it (the numbers may not match HEAD).

    Edits under ``docs/`` and to the top-level README do not count: the harness regenerates the results
    pages and the README's headline table after every row, so the next row of the same run would
    otherwise be marked dirty by its predecessor's report.

    'unknown' for an installed package (the row's ``versions`` name its release): the working
    directory's repository, if any, is the user's, not ours.
    """
    if repo is None and not IN_CHECKOUT:
        return "unknown"
    repo = REPO_ROOT if repo is None else repo
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", "."]
            + [":(exclude)docs", ":(exclude,top)README.md"],
            cwd=repo,
            capture_output=True,
            text=True,
        ).stdout.strip()
        return f"{sha}-dirty" if dirty else sha
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


@cache
def package_versions() -> dict[str, str | None]:
    out = {}
    for name in TRACKED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out
