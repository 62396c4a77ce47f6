"""The harness's malloc choice (bench/allocator.py): resolution, the child environment, and unchanged numbers."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys

import pytest

from lerobot_flowpolicies.bench.allocator import (
    describe,
    find_tcmalloc,
    loaded_allocator,
    resolve_allocator,
    with_preload,
)
from lerobot_flowpolicies.bench.configs import RunConfig
from lerobot_flowpolicies.bench.runner import Bench


def _fake_libs(tmp_path, *names):
    for name in names:
        (tmp_path / name).write_bytes(b"")
    return (str(tmp_path),)


def test_resolution_prefers_the_minimal_build_and_falls_back_to_the_system_malloc(tmp_path):
    dirs = _fake_libs(tmp_path, "libtcmalloc.so.4", "libtcmalloc_minimal.so.4")
    assert resolve_allocator("auto", dirs) == str(tmp_path / "libtcmalloc_minimal.so.4")
    assert resolve_allocator("tcmalloc", dirs) == str(tmp_path / "libtcmalloc_minimal.so.4")
    assert resolve_allocator("system", dirs) is None
    empty = (str(tmp_path / "none"),)
    assert resolve_allocator("auto", empty) is None
    assert describe(None) == "system"
    assert describe("/x/libtcmalloc.so.4") == "tcmalloc (/x/libtcmalloc.so.4)"


def test_a_required_tcmalloc_that_is_missing_says_what_to_install(tmp_path):
    with pytest.raises(
        ValueError, match=r"allocator='tcmalloc': no libtcmalloc_minimal.so.4 .*apt-get install"
    ):
        resolve_allocator("tcmalloc", (str(tmp_path),))
    with pytest.raises(
        ValueError, match=r"allocator: expected one of \['auto', 'tcmalloc', 'system'\], found 'jemalloc'"
    ):
        resolve_allocator("jemalloc")


def test_the_preload_goes_first_once_and_keeps_what_was_there():
    env = with_preload({"LD_PRELOAD": "/a/libx.so", "PATH": "/bin"}, "/t/libtcmalloc.so.4")
    assert env["LD_PRELOAD"] == "/t/libtcmalloc.so.4:/a/libx.so" and env["PATH"] == "/bin"
    assert with_preload(env, "/t/libtcmalloc.so.4")["LD_PRELOAD"] == env["LD_PRELOAD"]
    assert int(env["TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD"]) >= 1 << 40
    assert with_preload({"PATH": "/bin"}, None) == {"PATH": "/bin"}


def test_the_loaded_allocator_is_read_from_the_memory_map(tmp_path):
    maps = tmp_path / "maps"
    maps.write_text("7f00-7f01 r-xp 0 08:01 1 /usr/lib/x86_64-linux-gnu/libc.so.6\n")
    assert loaded_allocator(str(maps)) == "system"
    maps.write_text(
        maps.read_text() + "7f02-7f03 r-xp 0 08:01 2 /lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4\n"
    )
    assert loaded_allocator(str(maps)) == "tcmalloc"
    assert loaded_allocator(str(tmp_path / "missing")) == "unknown"


def test_the_harness_children_get_the_chosen_allocator(tmp_path):
    found = find_tcmalloc()
    auto = Bench(RunConfig(work_dir=tmp_path, results_dir=tmp_path), show_progress=False)
    system = Bench(
        RunConfig(work_dir=tmp_path, results_dir=tmp_path, allocator="system"), show_progress=False
    )
    assert auto.allocator_library == found
    assert (
        (found in auto.env.get("LD_PRELOAD", ""))
        if found
        else "tcmalloc" not in auto.env.get("LD_PRELOAD", "")
    )
    assert system.allocator_library is None
    assert os.environ.get("LD_PRELOAD", "") == system.env.get("LD_PRELOAD", "")


# Large activations through the ops a point encoder uses (Linear, LayerNorm, ReLU, max) and an Adam step:
# the allocations that tcmalloc serves differently. Prints the allocator and a hash of the weights.
_TRAINING = """
import hashlib, torch
from lerobot_flowpolicies.bench.allocator import loaded_allocator
torch.set_num_threads(1); torch.manual_seed(0)
net = torch.nn.Sequential(torch.nn.Linear(3, 64), torch.nn.LayerNorm(64), torch.nn.ReLU(),
                          torch.nn.Linear(64, 256), torch.nn.LayerNorm(256), torch.nn.ReLU())
opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
for _ in range(3):
    x = torch.randn(8, 8192, 3)
    loss = net(x).max(dim=1).values.pow(2).mean()
    loss.backward(); opt.step(); opt.zero_grad(set_to_none=True)
h = hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in net.parameters())).hexdigest()
print(loaded_allocator(), h)
"""


@pytest.mark.skipif(find_tcmalloc() is None, reason="tcmalloc is not installed (.ci/setup.sh installs it)")
def test_training_under_tcmalloc_gives_the_same_bits():
    outputs = {}
    for choice in ("system", "tcmalloc"):
        env = with_preload(
            {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}, resolve_allocator(choice)
        )
        proc = subprocess.run(
            [sys.executable, "-c", _TRAINING], env=env, capture_output=True, text=True, timeout=300
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        outputs[choice] = proc.stdout.split()
    assert outputs["system"][0] == "system" and outputs["tcmalloc"][0] == "tcmalloc"
    assert outputs["system"][1] == outputs["tcmalloc"][1]
    assert len(outputs["system"][1]) == len(hashlib.sha256().hexdigest())


def test_the_report_says_which_allocator_timed_a_row():
    from lerobot_flowpolicies.bench.report import provenance_lines

    def row(policy, allocator=None):
        r = {"policy": policy, "command": f"flowpolicies-bench latency --policies=[{policy}]"}
        r.update({"created": "2026-12-21T10:44:42+00:00", "commit": "63c5a1d76c0"})
        return {**r, "allocator": allocator} if allocator else r

    (ours,) = provenance_lines([row("a", "tcmalloc")])
    assert ours == (
        "- a: measured 2026-12-21 at commit 63c5a1d76c, under tcmalloc with `flowpolicies-bench latency --policies=[a]`"
    )
    # the system malloc, and rows from before the field existed, say nothing
    assert ", under" not in provenance_lines([row("b", "system")])[0]
    assert ", under" not in provenance_lines([row("c")])[0]
    assert "under tcmalloc" in provenance_lines([row("d", "tcmalloc (/usr/lib/libtcmalloc_minimal.so.4)")])[0]
