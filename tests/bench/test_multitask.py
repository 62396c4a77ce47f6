"""Multitask protocols: the tasks' demos merged once, one training, one evaluation and one row per task."""

from __future__ import annotations

import shlex

from lerobot_flowpolicies.bench.configs import RunConfig
from lerobot_flowpolicies.bench.runner import Bench, plan_runs


def _commands(out: str) -> list[list[str]]:
    return [
        shlex.split(line) for line in out.splitlines() if line.startswith("/") or line.startswith("lerobot")
    ]


def test_multitask_dry_run_merges_the_demos_trains_once_and_evaluates_each_task(tmp_path, capsys):
    tasks = ["button-press-v3", "drawer-open-v3"]
    cfg = RunConfig(
        name="mt",
        policies=["3dfa_cpu_multitask"],
        env="metaworld_3d",
        tasks=tasks,
        multitask=True,
        n_demos=2,
        train_steps=10,
        train_wall_s=None,
        n_eval_episodes=3,
        dry_run=True,
        report=False,
        work_dir=tmp_path / "work",
        results_dir=tmp_path / "results",
    )
    runs = plan_runs(cfg)
    assert [r.task for r in runs] == tasks and all(r.train_tasks == tuple(tasks) for r in runs)
    assert len({r.run_id("mt") for r in runs}) == 2 and len({r.train_id("mt") for r in runs}) == 1
    rows = Bench(cfg, show_progress=False).run_all()
    cmds = _commands(capsys.readouterr().out)
    tool = [c[0].rsplit("/", 1)[-1] for c in cmds]
    merges = [c for c in cmds if "--operation.type=merge" in c]
    assert merges and all(
        tool.count(t) >= 1 for t in ("flowpolicies-record", "lerobot-edit-dataset", "lerobot-train")
    )
    roots = next(a for a in merges[0] if a.startswith("--operation.roots="))
    assert all(f"metaworld_3d_{t}_n2_s0" in roots for t in tasks)  # the single-task recordings, merged
    trains = [c for c in cmds if c[0].endswith("lerobot-train")]
    merged_root = next(a for a in merges[0] if a.startswith("--new_root=")).split("=", 1)[1]
    assert all(f"--dataset.root={merged_root}" in c for c in trains)  # trained on the merged demos
    assert "--policy.use_language=true" in trains[0]
    evals = [c for c in cmds if c[0].endswith("lerobot-eval")]
    assert [next(a for a in c if a.startswith("--env.task=")) for c in evals] == [
        f"--env.task={t}" for t in tasks
    ]
    assert [r["task"] for r in rows] == tasks and all(r["train_tasks"] == tasks for r in rows)
    assert all(r["protocol_key"]["train_tasks"] == tasks for r in rows)


def test_single_task_runs_train_on_their_own_task():
    cfg = RunConfig(policies=["3dfa_cpu"], env="metaworld_3d", tasks=["button-press-v3", "drawer-open-v3"])
    runs = plan_runs(cfg)
    assert all(r.train_tasks == () and r.train_id("p") == r.run_id("p") for r in runs)
