"""The harness's subprocess watchdog (bench/subproc.py) with real child processes: the deadline's
SIGINT -> SIGTERM -> SIGKILL ladder, the clean-up when the harness itself fails, and the progress feed.

Every assertion is on an outcome (the interrupted flag, the signal that ended the child, what the log
says was sent), never on how long something took; the deadlines are short, the children would run 60 s.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from lerobot_flowpolicies.bench.subproc import child_env, executable, run_command

SLEEP = ["sleep", "60"]


@contextlib.contextmanager
def _handled_in_this_process(handler, *signals: signal.Signals):
    """Sets ``handler`` for ``signals`` in the test process for the block; children started inside it
    inherit what exec keeps of it (an ignored disposition, or the default for a Python handler)."""
    saved = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield
    finally:
        for sig, previous in saved.items():
            signal.signal(sig, previous)


def ignored_by_children(*signals: signal.Signals):
    """Children started inside the block ignore ``signals`` from their first instruction on: an ignored
    disposition survives fork and exec, so there is no start-up window in which the signal still kills."""
    return _handled_in_this_process(signal.SIG_IGN, *signals)


def sigint_default_for_children():
    """Children started inside the block die on SIGINT, as under a foreground shell: a harness (and its
    tests) started with ``nohup ... &`` inherits SIGINT ignored, and an ignored disposition survives exec;
    a Python handler does not (exec resets it to the default)."""
    return _handled_in_this_process(signal.default_int_handler, signal.SIGINT)


def _sent(log: Path) -> list[str]:
    return [
        line.rsplit(" ", 1)[-1]
        for line in log.read_text().splitlines()
        if line.startswith("[bench] deadline")
    ]


def test_a_child_that_finishes_keeps_its_exit_code_and_output(tmp_path):
    log = tmp_path / "logs" / "ok.log"
    res = run_command(
        [sys.executable, "-S", "-c", "print('hello from the child'); raise SystemExit(3)"],
        log,
        deadline_s=600,
    )
    assert (res.returncode, res.interrupted, res.log_path) == (3, False, log)
    text = log.read_text()
    assert text.startswith(f"\n$ {sys.executable} -S -c ") and "hello from the child" in text
    assert _sent(log) == [] and res.tail(1) == "hello from the child"


def test_deadline_stops_a_child_with_sigint_first(tmp_path):
    log = tmp_path / "int.log"
    with sigint_default_for_children():
        res = run_command(SLEEP, log, deadline_s=1, grace_s=600)
    assert res.interrupted and res.returncode == -signal.SIGINT
    assert _sent(log) == ["SIGINT"]  # it obeyed: nothing harder was sent


def test_deadline_escalates_to_sigterm_when_sigint_is_ignored(tmp_path):
    log = tmp_path / "term.log"
    with ignored_by_children(signal.SIGINT):
        res = run_command(SLEEP, log, deadline_s=1, grace_s=0.5)
    assert res.interrupted and res.returncode == -signal.SIGTERM
    assert _sent(log) == ["SIGINT", "SIGTERM"]


def test_deadline_ends_with_sigkill_when_sigint_and_sigterm_are_ignored(tmp_path):
    log = tmp_path / "kill.log"
    with ignored_by_children(signal.SIGINT, signal.SIGTERM):
        res = run_command(SLEEP, log, deadline_s=1, grace_s=0.5)
    assert res.interrupted and res.returncode == -signal.SIGKILL
    assert _sent(log) == ["SIGINT", "SIGTERM", "SIGKILL"]
    assert "[bench] deadline 1s reached: sending SIGKILL" in log.read_text()


def test_the_whole_process_group_gets_the_signal(tmp_path):
    """lerobot-train's dataloader workers are grandchildren: a stuck one must not outlive the deadline."""
    pid_file = tmp_path / "grandchild.pid"
    log = tmp_path / "group.log"
    with ignored_by_children(signal.SIGINT, signal.SIGTERM):  # only the last rung, SIGKILL, ends them
        res = run_command(
            ["sh", "-c", f"sleep 60 & echo $! > {pid_file}; wait"], log, deadline_s=3, grace_s=0.5
        )
    assert (
        res.interrupted
        and res.returncode == -signal.SIGKILL
        and _sent(log) == ["SIGINT", "SIGTERM", "SIGKILL"]
    )
    # the grandchild is gone, or at most a zombie waiting for its reaper: never still sleeping. SIGKILL
    # reaches it asynchronously, so give the kernel up to 10 s to act on it (a bound, not a timing check).
    stat = Path(f"/proc/{int(pid_file.read_text())}/stat")
    for _ in range(100):
        state = _process_state(stat)
        if state in (None, "Z", "X"):
            break
        time.sleep(0.1)
    assert state in (None, "Z", "X"), f"grandchild still in state {state!r} after the group's SIGKILL"


def _process_state(stat: Path) -> str | None:
    """The one-letter state in /proc/<pid>/stat, None once the process is gone."""
    try:
        return stat.read_text().split(") ", 1)[1][0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None


def test_a_failing_harness_does_not_leave_its_child_running(tmp_path):
    """An error in the harness (here its line callback) interrupts the child before it propagates."""
    pids = []

    def on_line(line: str, _elapsed: float) -> None:
        pids.append(int(line))
        raise RuntimeError("the harness broke")

    with sigint_default_for_children(), pytest.raises(RuntimeError, match="the harness broke"):
        run_command(["sh", "-c", "echo $$; exec sleep 60"], tmp_path / "broken.log", on_line=on_line)
    (pid,) = pids
    assert not Path(f"/proc/{pid}").exists()  # interrupted and reaped, not orphaned
    assert _sent(tmp_path / "broken.log") == []  # not a deadline: the harness's own clean-up


class FakeBar:
    """What run_command uses of a tqdm bar."""

    def __init__(self):
        self.total, self.n, self.resets, self.refreshes = None, 0, [], 0

    def reset(self, total=None):
        self.total = total
        self.resets.append(total)

    def refresh(self):
        self.refreshes += 1


def test_tqdm_counters_drive_the_progress_bar_and_lines_reach_the_callback(tmp_path):
    code = (
        "import sys\n"
        "for i in range(1, 4):\n"
        "    sys.stdout.write(f'\\rTraining: {i}/3 [00:01<00:00]'); sys.stdout.flush()\n"
        "print()\n"
        "print('Eval 7/9 [00:00]')\n"
        "print('done')\n"
    )
    bar, lines = FakeBar(), []
    res = run_command(
        [sys.executable, "-S", "-c", code],
        tmp_path / "bar.log",
        progress=bar,
        progress_pattern=b"Training",
        on_line=lambda line, _t: lines.append(line),
    )
    assert res.returncode == 0 and not res.interrupted
    assert (bar.total, bar.n, bar.resets) == (3, 3, [3])  # the eval bar's 7/9 does not match the pattern
    assert bar.refreshes == 3
    assert lines == [
        "Training: 1/3 [00:01<00:00]",
        "Training: 2/3 [00:01<00:00]",
        "Training: 3/3 [00:01<00:00]",
        "Eval 7/9 [00:00]",
        "done",
    ]


def test_child_env_pins_threads_and_keeps_the_rest(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    env = child_env(num_threads=2)
    assert (env["OMP_NUM_THREADS"], env["MKL_NUM_THREADS"], env["OPENBLAS_NUM_THREADS"]) == ("2", "2", "2")
    assert env["MUJOCO_GL"] == "osmesa" and env["HF_HUB_OFFLINE"] == "1" and env["PYTHONUNBUFFERED"] == "1"
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    assert child_env()["OMP_NUM_THREADS"] == "7"  # 0: the caller's setting stays


def test_executable_prefers_the_interpreters_own_scripts():
    assert executable("flowpolicies-record") == str(Path(sys.executable).parent / "flowpolicies-record")
    with pytest.raises(FileNotFoundError, match="console script 'no-such-tool-xyz' not found next to"):
        executable("no-such-tool-xyz")
    assert os.path.isabs(executable("sh"))  # not next to the interpreter: PATH's
