"""The tests' CLI runner: a command that overruns its timeout is ended with everything it started."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from tests.conftest import run_cli

# A parent that starts a child and both hang, as `accelerate launch` and its ranks do when a launch stalls.
HANGING_LAUNCHER = (
    "import subprocess, sys, time\n"
    "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)'])\n"
    "print('child', child.pid, flush=True)\n"
    "time.sleep(600)\n"
)


def is_running(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie (an orphan's zombie may wait for a reaper here)."""
    stat = Path(f"/proc/{pid}/stat")
    try:
        state = stat.read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def test_a_timed_out_command_is_ended_with_the_processes_it_started():
    with pytest.raises(AssertionError, match=r"still running after 3 s") as failure:
        run_cli([Path(sys.executable).name, "-c", HANGING_LAUNCHER], timeout=3)
    child = int(re.search(r"child (\d+)", str(failure.value)).group(1))
    assert not is_running(child), f"child {child} of the timed-out command is still running"


def test_a_command_that_exits_returns_its_output():
    proc = run_cli([Path(sys.executable).name, "-c", "print('hello')"])
    assert proc.returncode == 0 and proc.stdout == "hello\n"
