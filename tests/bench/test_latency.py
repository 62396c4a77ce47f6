"""flowpolicies-bench latency: round-robin timing, and one tiny real run through the CLI."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_flowpolicies.bench.allocator import find_tcmalloc
from lerobot_flowpolicies.bench.configs import LatencyConfig
from lerobot_flowpolicies.bench.latency import Prepared, measure_policies
from lerobot_flowpolicies.bench.machine import REPO_ROOT
from lerobot_flowpolicies.bench.presets import PolicyPreset

BIN = Path(sys.executable).parent


class _RecordingPolicy:
    """select_action logs (name, call) so the test sees the order the policies were timed in."""

    def __init__(self, name, log, n_action_steps):
        self.name, self.log, self.n, self.queue = name, log, n_action_steps, 0

    def reset(self):
        self.queue = 0

    def select_action(self, obs):
        self.log.append((self.name, "chunk" if self.queue == 0 else "queued"))
        self.queue = (self.queue + 1) % self.n
        return torch.zeros(1, 4)


def _prepared(name, log, n_action_steps=4):
    preset = PolicyPreset(
        spec=name,
        label=name,
        policy_type="x",
        variant=None,
        config=f"{name}.json",
        policy_overrides={},
        train_overrides={},
    )
    return Prepared(
        preset,
        None,
        _RecordingPolicy(name, log, n_action_steps),
        None,
        lambda a: a,
        None,
        {1: [{"o": torch.zeros(1)}]},
        {1: [1.0, 2.0]},
        n_action_steps,
        10,
        10,
    )


def test_policies_are_timed_round_robin_in_rotating_order():
    log = []
    prepared = [_prepared(n, log) for n in ("a", "b", "c")]
    measured = measure_policies(prepared, "cpu", [1], LatencyConfig(warmup=1, iters=4))
    chunk_calls = [name for name, kind in log if kind == "chunk"]
    # 5 rounds (1 warm-up + 4 timed), each policy once per round, the starting policy rotating
    assert chunk_calls[:15] == ["a", "b", "c", "b", "c", "a", "c", "a", "b", "a", "b", "c", "b", "c", "a"]
    assert [m.label for m in measured] == ["a", "b", "c"]
    assert all(len(m.chunk_ms) == 4 and m.select_ms_mean > 0 for m in measured)
    assert all(m.preprocess_ms == [2.0] for m in measured)  # the first (cold) preprocessing is dropped


@pytest.mark.slow
def test_latency_cli_writes_rows_with_speedups_against_the_reference(tmp_path):
    args = [
        str(BIN / "flowpolicies-bench"),
        "latency",
        "--policies=[3dfa_cpu]",
        "--baselines=[act_cpu]",
        "--reference=act_cpu",
        "--task=button-press-v3",
        "--n_demos=1",
        "--warmup=1",
        "--iters=3",
        "--train_iters=0",
        "--num_threads=1",
        "--devices=[cpu]",
        '--env_args=["--env.episode_length=60","--env.image_height=64","--env.image_width=64","--env.num_points=256"]',
        f"--results_dir={tmp_path / 'latency'}",
        f"--work_dir={tmp_path / 'work'}",
    ]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=900, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    rows = {
        json.loads(p.read_text())["policy_label"]: json.loads(p.read_text())
        for p in (tmp_path / "latency").glob("latency__*.json")
    }
    assert sorted(rows) == ["3dfa_cpu", "act_cpu"]
    ours, ref = rows["3dfa_cpu"], rows["act_cpu"]
    assert ref["speedup"] == 1.0 and len(ours["chunk_ms_all"]) == 3
    assert ours["baseline_chunk_ms_median"] == ref["chunk_ms_median"]
    assert ours["speedup"] == pytest.approx(ref["chunk_ms_median"] / ours["chunk_ms_median"], rel=1e-3)
    # the CLI restarted itself under tcmalloc where it is installed (--allocator=auto), both policies alike
    expected = "tcmalloc" if find_tcmalloc() else "system"
    assert ours["allocator"] == ref["allocator"] == expected
    assert "--allocator=auto" in ours["command"]


def test_training_rounds_interleave_the_policies():
    """Each round makes one update of every policy, in a rotating order; the rate is the median of the rounds."""
    from lerobot_flowpolicies.bench.latency import train_throughputs

    calls = []

    class Loop:
        def __init__(self, name, rates):
            self.name, self.rates = name, list(rates)

        def next_batch(self):
            return None

        def step(self, batch):
            calls.append(("warm-up", self.name))

        def timed_step(self):
            calls.append(("timed", self.name))
            return self.rates.pop(0)

    loops = [Loop("a", [10.0, 1.0, 12.0]), Loop("b", [5.0, 6.0, 100.0])]
    assert train_throughputs(loops, rounds=3) == [10.0, 6.0]
    assert calls == [
        ("warm-up", "a"),
        ("warm-up", "b"),
        ("timed", "a"),
        ("timed", "b"),
        ("timed", "b"),
        ("timed", "a"),
        ("timed", "a"),
        ("timed", "b"),
    ]
