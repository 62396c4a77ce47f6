"""A faster malloc for the processes the harness starts (tcmalloc, preloaded), without changing a number.

PyTorch on CPU has no caching allocator: every activation of a few tens of MB is a fresh ``mmap`` from
glibc, paid for in page faults each time it is touched, and handed back with ``munmap`` when freed.
3dfdp's point encoder makes such tensors by the dozen per training step (65k points x 256 channels),
so glibc's allocator costs it ~30% of a step (docs/speed.md, "The allocator"). tcmalloc keeps freed
pages for the next tensor. It changes where memory lives, never an arithmetic operation: losses and
weights stay bit-identical (tests/bench/test_allocator.py).

It can only be chosen when a process starts (``LD_PRELOAD``), so the harness sets it in the
environment of its children (``flowpolicies-record``, ``lerobot-train``, ``lerobot-eval``), and
``flowpolicies-bench latency`` restarts itself with it, so ours and LeRobot's policies are timed
under the same allocator.
"""

from __future__ import annotations

import os
from pathlib import Path

CHOICES = ("auto", "tcmalloc", "system")
# Debian/Ubuntu `libtcmalloc-minimal4` (gperftools), then the full gperftools build; most-specific first.
TCMALLOC_NAMES = ("libtcmalloc_minimal.so.4", "libtcmalloc.so.4", "libtcmalloc_minimal.so", "libtcmalloc.so")
LIBRARY_DIRS = (
    "/lib/x86_64-linux-gnu",
    "/usr/lib/x86_64-linux-gnu",
    "/lib/aarch64-linux-gnu",
    "/usr/lib/aarch64-linux-gnu",
    "/usr/lib64",
    "/usr/lib",
    "/usr/local/lib",
)
# tcmalloc reports every allocation above 1 GiB on stderr; a replay buffer or a dataset column can be one.
QUIET_LARGE_ALLOCATIONS = {"TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD": str(1 << 40)}


def find_tcmalloc(dirs: tuple[str, ...] = LIBRARY_DIRS) -> str | None:
    """Path of an installed tcmalloc shared library, or None."""
    for name in TCMALLOC_NAMES:
        for d in dirs:
            path = Path(d) / name
            if path.is_file():
                return str(path)
    return None


def resolve_allocator(choice: str, dirs: tuple[str, ...] = LIBRARY_DIRS) -> str | None:
    """The library to preload for ``choice``: a path, or None for the system allocator.

    ``auto`` takes tcmalloc when it is installed and the system allocator otherwise; ``tcmalloc``
    insists on it, so a benchmark that must compare like with like fails loudly instead of quietly
    timing something else.
    """
    if choice not in CHOICES:
        raise ValueError(f"allocator: expected one of {list(CHOICES)}, found {choice!r}")
    if choice == "system":
        return None
    found = find_tcmalloc(dirs)
    if found is None and choice == "tcmalloc":
        raise ValueError(
            f"allocator='tcmalloc': no {' or '.join(TCMALLOC_NAMES[:2])} in {list(dirs)}; install it "
            "(Debian/Ubuntu: apt-get install libtcmalloc-minimal4) or pass --allocator=system"
        )
    return found


def with_preload(env: dict[str, str], library: str | None) -> dict[str, str]:
    """A copy of ``env`` whose ``LD_PRELOAD`` starts with ``library`` (unchanged when None)."""
    env = dict(env)
    if library is None:
        return env
    preloaded = [p for p in env.get("LD_PRELOAD", "").replace(" ", ":").split(":") if p]
    if library not in preloaded:
        env["LD_PRELOAD"] = ":".join([library, *preloaded])
    for key, value in QUIET_LARGE_ALLOCATIONS.items():
        env.setdefault(key, value)
    return env


def loaded_allocator(maps_path: str = "/proc/self/maps") -> str:
    """Which malloc this process runs on, read from its memory map: 'tcmalloc', 'jemalloc' or 'system'."""
    try:
        maps = Path(maps_path).read_text()
    except OSError:
        return "unknown"
    for name in ("tcmalloc", "jemalloc"):
        if f"lib{name}" in maps:
            return name
    return "system"


def describe(library: str | None) -> str:
    """The label a result row records: 'tcmalloc (<path>)' or 'system'."""
    return f"tcmalloc ({library})" if library else "system"


def reexec_with(library: str | None, argv: list[str]) -> None:
    """Restart this Python process on ``argv`` with ``library`` preloaded, unless it already is loaded.

    The marker variable stops a loop where the preload does not take (a static binary, a sanitiser).
    """
    marker = "FLOWPOLICIES_ALLOCATOR_REEXEC"
    if library is None or loaded_allocator() == "tcmalloc" or os.environ.get(marker):
        return
    import sys

    env = with_preload(dict(os.environ), library)
    env[marker] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *argv], env)
