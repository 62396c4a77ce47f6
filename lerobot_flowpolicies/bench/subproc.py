"""Run the real CLIs (flowpolicies-record, lerobot-train, lerobot-eval) as subprocesses.

Output goes to a log file (kept next to the run for debugging); tqdm-style ``n/total`` updates found
in it drive our own progress bar; an optional deadline interrupts the process group gracefully
(SIGINT, then SIGTERM, then SIGKILL), so a wall-clock budget cannot hang the harness.
"""

from __future__ import annotations

import contextlib
import os
import re
import selectors
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

_TQDM = re.compile(rb"(\d+)/(\d+) \[")


def executable(name: str) -> str:
    """The console script installed next to this interpreter (the venv's), else whatever PATH has."""
    local = Path(sys.executable).parent / name
    if local.exists():
        return str(local)
    import shutil

    found = shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"console script {name!r} not found next to {sys.executable} nor on PATH")
    return found


def child_env(num_threads: int = 0) -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("HF_HUB_OFFLINE", "1")
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("WANDB_MODE", "disabled")
    if num_threads > 0:
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            env[var] = str(num_threads)
    return env


@dataclass
class CommandResult:
    returncode: int
    wall_s: float
    interrupted: bool  # stopped by the deadline
    log_path: Path

    def tail(self, n: int = 40) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").replace("\r", "\n").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


def run_command(
    cmd: list[str],
    log_path: Path,
    *,
    env: dict[str, str] | None = None,
    progress=None,
    progress_pattern: bytes | None = None,
    on_line: Callable[[str, float], None] | None = None,
    deadline_s: float | None = None,
    grace_s: float = 60.0,
    cwd: Path | None = None,
) -> CommandResult:
    """Run ``cmd``; ``progress`` (a tqdm bar) follows the child's tqdm counters (in lines containing
    ``progress_pattern`` when given, e.g. b"Training", so nested bars do not fight)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    interrupted = False
    with open(log_path, "ab") as log:
        log.write(f"\n$ {shlex.join(cmd)}\n".encode())
        log.flush()
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=cwd, start_new_session=True
        )
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        pending = b""
        stop_sent_at = None
        signals = [signal.SIGINT, signal.SIGTERM, signal.SIGKILL]
        try:
            while True:
                events = sel.select(timeout=1.0)
                if events:
                    chunk = os.read(proc.stdout.fileno(), 65536)
                    if not chunk:
                        break
                    log.write(chunk)
                    pending += chunk
                    *segments, pending = re.split(rb"[\r\n]", pending)
                    now = time.monotonic() - start
                    for seg in segments:
                        if progress is not None and (progress_pattern is None or progress_pattern in seg):
                            matches = list(_TQDM.finditer(seg))
                            if matches:  # the segment's last bar update
                                n, total = int(matches[-1].group(1)), int(matches[-1].group(2))
                                if total and progress.total != total:
                                    progress.reset(total=total)
                                progress.n = n
                                progress.refresh()
                        if on_line is not None and seg.strip():
                            on_line(seg.decode(errors="replace"), now)
                elif proc.poll() is not None:
                    break
                elapsed = time.monotonic() - start
                if (
                    deadline_s is not None
                    and elapsed > deadline_s
                    and proc.poll() is None
                    and (stop_sent_at is None or (elapsed - stop_sent_at > grace_s and signals))
                ):
                    sig = signals.pop(0) if signals else signal.SIGKILL
                    interrupted = True
                    stop_sent_at = elapsed
                    log.write(f"\n[bench] deadline {deadline_s:.0f}s reached: sending {sig.name}\n".encode())
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, sig)
        finally:
            if proc.poll() is None and not interrupted:
                # The harness itself is exiting (Ctrl-C, error): do not leave the child running.
                try:
                    os.killpg(proc.pid, signal.SIGINT)
                    proc.wait(timeout=30)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            sel.close()
    return CommandResult(proc.returncode, time.monotonic() - start, interrupted, log_path)
