"""Shared fixtures: tests record their own small datasets; nothing touches the Hub."""

import atexit
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "disabled")
# LeRobot loads parquet through `datasets`, which caches an Arrow copy of every dataset it reads;
# the tests' datasets are throwaway, so their cache goes with the test run instead of ~/.cache.
if "HF_DATASETS_CACHE" not in os.environ:
    os.environ["HF_DATASETS_CACHE"] = tempfile.mkdtemp(prefix="flowpolicies-test-hf-datasets-")
    atexit.register(shutil.rmtree, os.environ["HF_DATASETS_CACHE"], ignore_errors=True)

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]

# Small but real: drawer-open moves a body (the drawer), so scene flow is non-trivial.
METAWORLD_TEST_TASK = "drawer-open-v3"
METAWORLD_TEST_ENV_ARGS = [
    "--env.type=metaworld_3d",
    f"--env.task={METAWORLD_TEST_TASK}",
    "--env.image_height=64",
    "--env.image_width=64",
    "--env.num_points=512",
    "--env.episode_length=150",
]


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (`-n 2 --dist loadgroup`, what .ci/test.sh runs) each test module runs in one
    worker, so its module-scoped fixtures (a recording, a server, a DDP run) are built once, and the tests
    that share the session's 2-step trainings (`tiny_training`) run in one worker, so none is trained twice."""
    for item in items:
        if item.get_closest_marker("xdist_group") is not None:
            continue
        group = (
            "tiny_training" if "tiny_training" in getattr(item, "fixturenames", ()) else item.module.__name__
        )
        item.add_marker(pytest.mark.xdist_group(group))


def free_port() -> int:
    """A TCP port nothing listens on now (servers and DDP rendezvous of parallel tests never collide)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def optimizer_step(policy, batch: dict, optimizer) -> float:
    """One step the way lerobot-train takes it: loss, backward, optimizer step, then ``policy.update()`` (the EMA)."""
    loss, _ = policy.forward(batch)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    policy.update()
    return loss.item()


# A 2-step lerobot-train on CPU that saves its checkpoint: the end-to-end tests' common flags.
TWO_STEP_TRAIN_ARGS = [
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--steps=2",
    "--batch_size=2",
    "--num_workers=0",
    "--save_freq=2",
    "--wandb.enable=false",
]


def run_cli(args: list[str], timeout: float = 900, check: bool = True, env: dict | None = None):
    """Run one of the installed console scripts (lerobot-train, flowpolicies-record, ...) as users do.

    The command gets a process group of its own, and a timeout ends the whole group: a launcher
    (`accelerate launch`) that hangs would otherwise leave its ranks running after the test failed.
    """
    cmd = [str(BIN / args[0]), *args[1:]]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        end_process_group(proc)
        stdout, stderr = proc.communicate()
        raise AssertionError(
            f"{' '.join(cmd)} still running after {timeout:.0f} s; its process group was ended\n"
            f"--- stdout ---\n{stdout[-4000:]}\n--- stderr ---\n{stderr[-8000:]}"
        ) from None
    end_process_group(proc)  # whatever it started and left behind
    if check and proc.returncode != 0:
        raise AssertionError(
            f"{' '.join(cmd)} exited {proc.returncode}\n--- stdout ---\n{stdout[-4000:]}\n"
            f"--- stderr ---\n{stderr[-8000:]}"
        )
    return subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)


def end_process_group(proc: subprocess.Popen, grace: float = 10.0) -> None:
    """SIGTERM every process left in ``proc``'s group, then SIGKILL those still there after ``grace`` s."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:  # nothing left in the group
        return
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline:
        proc.poll()  # reap the leader, so that a dead one does not keep the group alive
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)


def eval_one_episode(
    policy_path, env_args: list[str], out_dir: Path, *extra: str, timeout: float = 900
) -> dict:
    """`lerobot-eval` one episode of ``policy_path`` on CPU; returns eval_info.json after checking it counted it."""
    run_cli(
        [
            "lerobot-eval",
            f"--policy.path={policy_path}",
            *env_args,
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--policy.device=cpu",
            f"--output_dir={out_dir}",
            *extra,
        ],
        timeout=timeout,
    )
    info = json.loads(next(Path(out_dir).rglob("eval_info.json")).read_text())
    assert info["overall"]["n_episodes"] == 1
    return info


@pytest.fixture(scope="session")
def metaworld_dataset(tmp_path_factory) -> Path:
    """2 scripted drawer-open episodes at 64x64 with 512-point clouds and scene flow (repo local/mw_test)."""
    root = tmp_path_factory.mktemp("datasets") / "mw_test"
    run_cli(
        [
            "flowpolicies-record",
            *METAWORLD_TEST_ENV_ARGS,
            "--num_episodes=2",
            "--seed_start=0",
            "--dataset.repo_id=local/mw_test",
            f"--dataset.root={root}",
            "--scene_flow=true",
        ]
    )
    return root


@pytest.fixture(scope="session")
def tiny_training(metaworld_dataset, tmp_path_factory):
    """policy type -> its one 4-step `lerobot-train` on `metaworld_dataset` (checkpoints at steps 2 and 4),
    run once per session.

    LeRobot's own train entry point with ``--policy.push_to_hub=true``, the Hub's three network calls
    replaced by a local folder (tests/production/hub_capture.py), every step's exact loss and weight hash
    recorded (tests/production/record_train.py): the policies' end-to-end tests evaluate and reload its
    checkpoint, the Hub round trip checks what it pushed, the resume tests continue it from step 2, so
    none of them trains a second time. Returns a namespace: train_args, repo_id, output_dir, checkpoint
    (checkpoints/last/pretrained_model), steps ({step: record}), pushed (the captured repo), capture (its
    commits.jsonl folder).
    """
    from tests.production.record_train import read_step_log, train_args

    cache: dict[str, SimpleNamespace] = {}

    def get(policy_type: str) -> SimpleNamespace:
        if policy_type not in cache:
            base = tmp_path_factory.mktemp(f"tiny_{policy_type}")
            repo_id = f"user/{policy_type}_hub_test"
            args = [
                a
                for a in train_args(policy_type, metaworld_dataset, base / "train", steps=4, save_freq=2)
                if a != "--policy.push_to_hub=false"
            ] + ["--policy.push_to_hub=true", f"--policy.repo_id={repo_id}"]
            capture = base / "hub"
            run_cli(
                ["python", "-m", "tests.production.hub_capture", str(capture), *args],
                timeout=600,
                env={"PYTHONPATH": str(REPO), "FLOWPOLICIES_STEP_LOG": str(base / "steps")},
            )
            steps = read_step_log(base / "steps")
            assert sorted(steps) == [1, 2, 3, 4], sorted(steps)
            cache[policy_type] = SimpleNamespace(
                train_args=args,
                repo_id=repo_id,
                capture=capture,
                pushed=capture / repo_id,
                output_dir=base / "train",
                checkpoint=base / "train" / "checkpoints" / "last" / "pretrained_model",
                steps=steps,
            )
        return cache[policy_type]

    return get
