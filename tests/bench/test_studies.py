"""The studies beside the harness: flow-error's held-out episodes through the one Bench, the import
boundary (the harness never imports a study, except the CLI's flow-error dispatch), every study's
``python -m`` entry, and the helpers the studies share."""

from __future__ import annotations

import ast
import dataclasses
import json
import re
import sys
from pathlib import Path

import pytest

from lerobot_flowpolicies.bench.configs import FlowErrorConfig, RunConfig
from lerobot_flowpolicies.bench.machine import REPO_ROOT
from lerobot_flowpolicies.bench.results import validate_row
from lerobot_flowpolicies.bench.runner import Bench, BenchError, plan_runs

PACKAGE = REPO_ROOT / "lerobot_flowpolicies"


def _no_subprocess(*a, **k):
    raise AssertionError(f"no subprocess expected, got {a[0] if a else k}")


def _cfg(tmp_path, cls=FlowErrorConfig, **kw):
    base = {
        "name": "t",
        "policies": ["3dfdp_cpu"],
        "tasks": ["reach-v3"],
        "seeds": [0],
        "n_demos": 2,
        "n_eval_episodes": 2,
        "work_dir": tmp_path / "work",
        "results_dir": tmp_path / "results",
        "report": False,
    }
    if cls is FlowErrorConfig:
        base.update(heldout_episodes=1, heldout_seed_start=200)
    return cls(**{**base, **kw})


def _recorded(bench: Bench, name: str, command: str, recording: dict) -> Path:
    """A finished recording as the harness leaves it: info.json, the recorder's report, the done marker."""
    root = bench.work / "datasets" / name
    (root / "meta").mkdir(parents=True)
    info = {"total_episodes": 2, "total_frames": 50, "features": {}}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "flowpolicies_recording.json").write_text(json.dumps(recording))
    marker = bench.work / "datasets" / f"{name}.done.json"
    marker.write_text(json.dumps({"command": command, "wall_s": 1.0}))
    return root


def _trained(run_dir: Path, steps: int = 5) -> Path:
    model = run_dir / "train" / "checkpoints" / f"{steps:06d}" / "pretrained_model"
    model.mkdir(parents=True)
    done = {
        "checkpoint": str(model),
        "steps": steps,
        "wall_s": 9.0,
        "commands": ["lerobot-train x"],
        "commit": "c0",
    }
    (run_dir / "train_done.json").write_text(json.dumps(done))
    return model


# -- the harness gives flow-error what it needs -------------------------------------------------------
def test_held_out_episodes_are_named_and_recorded_like_a_bench_whose_demos_they_are(tmp_path, capsys):
    """`ensure_dataset(n_demos=, seed_start=)` is the dataset a second Bench with those demo fields built."""
    cfg = _cfg(tmp_path, dry_run=True)
    bench = Bench(cfg, show_progress=False)
    run = plan_runs(cfg)[0]
    as_demos = Bench(
        RunConfig(
            **{
                **{f.name: getattr(cfg, f.name) for f in dataclasses.fields(RunConfig)},
                "n_demos": 1,
                "demo_seed_start": 200,
            }
        ),
        show_progress=False,
    )
    name = bench.dataset_name(run.env, run.task, n_demos=1, seed_start=200)
    assert name == as_demos.dataset_name(run.env, run.task) == "metaworld_3d_reach-v3_n1_s200"
    assert bench.dataset_name(run.env, run.task) == "metaworld_3d_reach-v3_n2_s0"  # the demos: unchanged

    heldout = bench.ensure_dataset(run.env, run.task, n_demos=1, seed_start=200)
    same = as_demos.ensure_dataset(run.env, run.task)
    assert (heldout.root, heldout.repo_id) == (same.root, same.repo_id)
    assert heldout.record_command == same.record_command
    assert "--num_episodes=1" in heldout.record_command and "--seed_start=200" in heldout.record_command
    demos = bench.ensure_dataset(run.env, run.task)
    assert "--num_episodes=2" in demos.record_command and "--seed_start=0" in demos.record_command
    assert capsys.readouterr().out.count("flowpolicies-record") == 3  # a dry run prints what it would record


def test_finished_training_is_read_from_the_runs_training_folder(tmp_path):
    cfg = _cfg(tmp_path, cls=RunConfig, tasks=["reach-v3", "button-press-v3"], multitask=True)
    bench = Bench(cfg, show_progress=False)
    run = plan_runs(cfg)[1]
    assert bench.finished_training(run) is None
    _trained(bench.work / "runs" / run.run_id("t"))  # a multitask run trains under its shared train id
    assert bench.finished_training(run) is None
    model = _trained(bench.train_run_dir(run), steps=7)
    assert bench.train_run_dir(run).name == run.train_id("t") != run.run_id("t")
    done = bench.finished_training(run)
    assert (done.checkpoint, done.steps, done.commit, done.commands) == (model, 7, "c0", ["lerobot-train x"])
    model.rename(model.with_name("gone"))  # train_done.json without its checkpoint: not finished
    assert bench.finished_training(run) is None


def _measure_setup(tmp_path, monkeypatch, heldout_recording: dict):
    from lerobot_flowpolicies.studies import flow_error

    monkeypatch.setattr("lerobot_flowpolicies.bench.runner.run_command", _no_subprocess)
    cfg = _cfg(tmp_path)
    bench = Bench(cfg, show_progress=False)
    run = plan_runs(cfg)[0]
    _recorded(bench, bench.dataset_name(run.env, run.task), "record demos", {"episode_seeds": [0, 1]})
    _recorded(bench, "metaworld_3d_reach-v3_n1_s200", "record held-out", heldout_recording)
    calls = []

    def fake_epe(checkpoint, root, repo_id, **kw):
        calls.append((checkpoint, root, repo_id, kw))
        return {
            "frames": 7,
            "valid_entries": 70,
            "flow_epe_mm": 1.5,
            "zero_flow_epe_mm": 3.0,
            "num_inference_steps": 10,
            "per_frame": [1.0] * 7,
        }

    monkeypatch.setattr("lerobot_flowpolicies.tools.flow_eval.flow_endpoint_error", fake_epe)
    return flow_error, cfg, bench, run, calls


def test_flow_error_measures_the_held_out_episodes_of_a_finished_run(tmp_path, monkeypatch):
    flow_error, cfg, bench, run, calls = _measure_setup(tmp_path, monkeypatch, {"episode_seeds": [200]})
    with pytest.raises(
        BenchError,
        match=r"no finished training under .*/runs/t__3dfdp_cpu__metaworld_3d__"
        r"reach-v3__seed0 .*train it first with `flowpolicies-bench run "
        r"--config_path=configs/protocols/t.json "
        r"--policies='\[3dfdp_cpu\]'",
    ):
        flow_error.measure(cfg, run, [])
    assert not calls
    model = _trained(bench.train_run_dir(run))
    row = flow_error.measure(cfg, run, ["--policies=[3dfdp_cpu]"])
    root = bench.work / "datasets" / "metaworld_3d_reach-v3_n1_s200"
    assert calls == [
        (
            model,
            root,
            "local/metaworld_3d_reach-v3_n1_s200",
            {"batch_size": 32, "seed": 0, "device": "cpu", "plan_sources": False},
        )
    ]
    assert row["kind"] == "flow_error" and row["dataset"] == "local/metaworld_3d_reach-v3_n1_s200"
    assert row["heldout_seeds"] == [200] and row["train_steps"] == 5 and row["run_id"] == run.run_id("t")
    measured = ("frames", "valid_entries", "flow_epe_mm", "zero_flow_epe_mm")
    assert [row[k] for k in measured] == [7, 70, 1.5, 3.0]
    assert "per_frame" not in row and "action_l1_by_plan" not in row
    assert row["commands"] == ["record held-out", "flowpolicies-bench flow-error '--policies=[3dfdp_cpu]'"]
    assert row["trained_by"].endswith("results/t__3dfdp_cpu__metaworld_3d__reach-v3__seed0.json")
    validate_row(row)
    assert flow_error.flow_error_path(cfg, run) == (
        tmp_path / "results" / "flow" / "flow_error__t__3dfdp_cpu__metaworld_3d__reach-v3__seed0.json"
    )


def test_flow_error_refuses_held_out_seeds_the_demos_tried(tmp_path, monkeypatch):
    flow_error, cfg, bench, run, calls = _measure_setup(
        tmp_path, monkeypatch, {"episode_seeds": [200], "rejected_seeds": [1]}
    )
    _trained(bench.train_run_dir(run))
    with pytest.raises(
        BenchError,
        match=r"held-out seeds \[1\] were also tried for the demos of .*"
        r"metaworld_3d_reach-v3_n2_s0: raise --heldout_seed_start",
    ):
        flow_error.measure(cfg, run, [])
    assert not calls


# -- the boundary and the entries ---------------------------------------------------------------------
def _study_imports(path: Path) -> list[tuple[str | None, str]]:
    """(enclosing top-level function or None, module) of every import of lerobot_flowpolicies.studies."""
    found = []
    for top in ast.parse(path.read_text()).body:
        where = top.name if isinstance(top, (ast.FunctionDef, ast.ClassDef)) else None
        for node in ast.walk(top):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            found += [(where, n) for n in names if n.startswith("lerobot_flowpolicies.studies")]
    return found


def test_the_harness_imports_no_study_but_the_cli_dispatch_of_flow_error():
    imports = {p.name: _study_imports(p) for p in sorted((PACKAGE / "bench").glob("*.py"))}
    assert {k: v for k, v in imports.items() if v} == {
        "cli.py": [("cmd_flow_error", "lerobot_flowpolicies.studies.flow_error")]
    }
    # flow_error reaches the harness, not other studies
    assert _study_imports(PACKAGE / "studies" / "flow_error.py") == []


def test_the_import_scan_finds_module_level_and_nested_imports(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        "import lerobot_flowpolicies.studies.a\n"
        "def f():\n    if True:\n        from lerobot_flowpolicies.studies.b import x\n"
        "from lerobot_flowpolicies.bench import runner\n"
    )
    assert _study_imports(src) == [
        (None, "lerobot_flowpolicies.studies.a"),
        ("f", "lerobot_flowpolicies.studies.b"),
    ]


def _has_main_entry(path: Path) -> bool:
    tree = ast.parse(path.read_text())
    guard = any(isinstance(n, ast.If) and ast.unparse(n.test) == "__name__ == '__main__'" for n in tree.body)
    return guard and any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in tree.body)


def test_every_study_runs_as_python_dash_m_and_the_docs_name_existing_entries():
    studies = {p.stem for p in (PACKAGE / "studies").glob("*.py") if p.stem != "__init__"}
    # entry: the studies' shared set-up; flow_error: run by `flowpolicies-bench flow-error`
    without = {s for s in studies if not _has_main_entry(PACKAGE / "studies" / f"{s}.py")}
    assert without == {"entry", "flow_error"}
    pages = [
        REPO_ROOT / "README.md",
        *sorted((REPO_ROOT / "docs").rglob("*.md")),
        *sorted(REPO_ROOT.glob("examples/*")),
    ]
    command = re.compile(r"python -m (lerobot_flowpolicies(?:\.\w+)+)(?![\w.<])")  # not `studies.<name>`
    named = {m for page in pages if page.is_file() for m in command.findall(page.read_text())}
    assert {m for m in named if m.startswith("lerobot_flowpolicies.studies.")}, "the docs run no study?"
    stale = sorted(
        m
        for m in named
        if not (REPO_ROOT / (m.replace(".", "/") + ".py")).is_file()
        or not _has_main_entry(REPO_ROOT / (m.replace(".", "/") + ".py"))
    )
    assert not stale, f"docs run modules that do not exist or have no main: {stale}"


@pytest.mark.parametrize(
    "name",
    [
        "aloha_data_stack",
        "aloha_expert_acceptance",
        "data_stack",
        "env_profile",
        "env_step_time",
        "model_profile",
    ],
)
def test_a_studys_main_parses_its_flags_without_measuring(name, capsys):
    import importlib

    module = importlib.import_module(f"lerobot_flowpolicies.studies.{name}")
    with pytest.raises(SystemExit) as exit_:
        module.main(["--help"])
    assert exit_.value.code == 0
    assert module.__doc__.splitlines()[0].strip() in " ".join(capsys.readouterr().out.split())


# -- shared helpers -------------------------------------------------------------------------------------
class _CountingEnv:
    def __init__(self):
        self.actions = []

    def step(self, action):
        self.actions.append(action)


def test_step_ms_warms_up_with_the_first_action_then_times_each_action_once():
    from lerobot_flowpolicies.studies.env_step_time import step_ms

    env = _CountingEnv()
    assert step_ms(env, ["a", "b", "c"], warmup=2) >= 0
    assert env.actions == ["a", "a", "a", "b", "c"]


def test_flow_label_accuracy_summarises_the_label_errors_of_the_first_episodes(monkeypatch):
    import numpy as np

    from lerobot_flowpolicies.studies.data_stack import flow_label_accuracy

    errors = {0: np.array([0.001, 0.003]), 1: np.array([0.0015]), 2: np.array([0.5])}
    seen = []

    def fake(root, repo_id, episode):
        seen.append((root, repo_id, episode))
        return errors[episode]

    monkeypatch.setattr("lerobot_flowpolicies.data.flow_check.scene_flow_label_errors", fake)
    out = flow_label_accuracy(Path("r"), "local/x", 2)
    assert seen == [(Path("r"), "local/x", 0), (Path("r"), "local/x", 1)]
    assert out == {
        "flow_points_checked": 3,
        "flow_error_median_mm": pytest.approx(1.5),
        "flow_within_2mm": pytest.approx(2 / 3),
    }


def test_a_studys_command_and_report(tmp_path, capsys, monkeypatch):
    from lerobot_flowpolicies.studies.entry import print_report, study_command

    monkeypatch.delenv("LD_PRELOAD", raising=False)
    assert study_command("m", ["--a=1", "--b"]) == "python -m m --a=1 --b"
    assert study_command("m", []) == "python -m m"
    # a shell must get the flags back as they were given (';' and spaces included)
    assert (
        study_command("m", ["--variants=a;b@bf16", "--x=[1, 2]"])
        == "python -m m '--variants=a;b@bf16' '--x=[1, 2]'"
    )
    monkeypatch.setattr(sys, "argv", ["/venv/lib/x.py", "--rounds=5"])  # main() run from the command line
    assert (
        study_command("lerobot_flowpolicies.studies.x", None)
        == "python -m lerobot_flowpolicies.studies.x --rounds=5"
    )
    # timed under a preloaded allocator: the command says so
    monkeypatch.setenv("LD_PRELOAD", "/usr/lib/libtcmalloc_minimal.so.4")
    assert study_command("m", ["--a=1"]) == "LD_PRELOAD=/usr/lib/libtcmalloc_minimal.so.4 python -m m --a=1"
    print_report({"a": 1, "p": Path("q")}, tmp_path / "sub" / "r.json")
    assert json.loads(capsys.readouterr().out) == {"a": 1, "p": "q"}
    assert json.loads((tmp_path / "sub" / "r.json").read_text()) == {"a": 1, "p": "q"}
