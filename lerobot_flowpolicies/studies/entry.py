"""What every study script does around its measurement: the same process set-up, the command line it
records, the JSON report it prints. (The harness, ``bench/``, has its own result files and schema.)"""

from __future__ import annotations

import json
import os
import shlex
import sys
from pathlib import Path


def prepare_process(num_threads: int = 1) -> None:
    """Offscreen rendering, no Hub access, and pinned torch threads, so timings are per core and comparable
    across runs (a variable already set by the caller wins)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    torch.set_num_threads(num_threads)


def study_command(module: str, argv: list[str] | None) -> str:
    """The command a report says it came from, ready for a shell: ``python -m <module> <args>``.

    ``argv`` None is a run from the command line (``main()``), whose flags are ``sys.argv[1:]``; an
    ``LD_PRELOAD`` of the process comes first, as a shell would take it."""
    args = sys.argv[1:] if argv is None else argv
    # a preloaded library (the allocator, bench/allocator.py) changes the timings: the command keeps it
    preload = [f"LD_PRELOAD={os.environ['LD_PRELOAD']}"] if os.environ.get("LD_PRELOAD") else []
    return shlex.join([*preload, "python", "-m", module, *args])


def print_report(report: dict, out: str | Path | None = None) -> None:
    """Print a study's JSON report and, when ``out`` is given, also save it there."""
    text = json.dumps(report, indent=1, default=str)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
    print(text)
