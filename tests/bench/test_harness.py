"""flowpolicies-bench: result schema, presets, resume logic, table/plot generation, and a tiny real run."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from lerobot_flowpolicies.bench import report
from lerobot_flowpolicies.bench.cli import main as bench_main
from lerobot_flowpolicies.bench.configs import RunConfig
from lerobot_flowpolicies.bench.machine import REPO_ROOT
from lerobot_flowpolicies.bench.presets import (
    cli_value,
    load_preset_file,
    resolve_preset,
    select_input_features,
)
from lerobot_flowpolicies.bench.results import (
    REQUIRED,
    ResultSchemaError,
    load_results,
    validate_row,
    write_result,
)
from lerobot_flowpolicies.bench.runner import (
    Bench,
    BenchError,
    Dataset,
    parse_train_metrics,
    plan_runs,
)
from lerobot_flowpolicies.policies.flowmatch_actor.configuration_flowmatch_actor import FlowMatchActor3DConfig

BIN = Path(sys.executable).parent


def success_row(**kw) -> dict:
    row = {
        "kind": "success",
        "policy": "diffusion",
        "variant": None,
        "config": "configs/policies/diffusion_cpu.json",
        "policy_label": "diffusion_cpu",
        "env": "metaworld_3d",
        "task": "reach-v3",
        "preset": "cpu",
        "seed": 0,
        "n_demos": 10,
        "n_eval_episodes": 50,
        "success_rate": 0.5,
        "train_steps": 100,
        "train_wall_s": 60.0,
        "commit": "abc1234",
        "machine": {"cpu": "Test CPU", "cores": 2, "gpu": None},
        "commands": ["lerobot-train ..."],
    }
    row.update(kw)
    return row


def latency_row(**kw) -> dict:
    row = {
        "kind": "latency",
        "policy": "3dfdp",
        "variant": None,
        "policy_label": "3dfdp_cpu",
        "device": "cpu",
        "batch_size": 1,
        "chunk_ms_median": 50.0,
        "chunk_ms_p90": 60.0,
        "baseline": "diffusion_cpu",
        "baseline_chunk_ms_median": 100.0,
        "speedup": 2.0,
        "commit": "abc1234",
        "machine": {"cpu": "Test CPU", "cores": 2, "gpu": None},
        "params": 2_500_000,
        "select_action_ms_mean": 7.0,
        "train_samples_per_s": 40.0,
        "train_batch_size": 32,
    }
    row.update(kw)
    return row


# -- schema ------------------------------------------------------------------------------------------
def test_required_fields_are_the_contract():
    """The fields every row promises readers of docs/results (the harness may add more, never fewer)."""
    assert set(REQUIRED) == {"success", "latency"}
    assert set(REQUIRED["success"]) == {
        "policy",
        "variant",
        "config",
        "env",
        "task",
        "preset",
        "seed",
        "n_demos",
        "n_eval_episodes",
        "success_rate",
        "train_steps",
        "train_wall_s",
        "commit",
        "machine",
        "commands",
    }
    assert set(REQUIRED["latency"]) == {
        "policy",
        "variant",
        "device",
        "batch_size",
        "chunk_ms_median",
        "chunk_ms_p90",
        "baseline",
        "baseline_chunk_ms_median",
        "speedup",
        "commit",
        "machine",
    }


def test_validate_row_names_missing_fields_and_bad_rates(tmp_path):
    validate_row(success_row())
    validate_row(latency_row())
    bad = success_row()
    del bad["train_wall_s"], bad["commit"]
    with pytest.raises(ResultSchemaError, match="success row lacks train_wall_s, commit"):
        validate_row(bad)
    with pytest.raises(ResultSchemaError, match=r"success_rate must be a fraction in \[0, 1\], found 50"):
        validate_row(success_row(success_rate=50))
    with pytest.raises(ResultSchemaError, match="'kind' must be one of"):
        validate_row({"kind": "speed"})
    with pytest.raises(ResultSchemaError, match="commands must be a list"):
        validate_row(success_row(commands="lerobot-train"))
    # write_result validates before touching the disk
    with pytest.raises(ResultSchemaError):
        write_result(bad, tmp_path / "x.json")
    assert not (tmp_path / "x.json").exists()


def test_written_results_load_back(tmp_path):
    write_result(success_row(), tmp_path / "a.json")
    write_result(latency_row(), tmp_path / "lat" / "b.json")
    rows = load_results(tmp_path)
    assert [(r["kind"], Path(r["_path"]).name) for r in rows] == [
        ("success", "a.json"),
        ("latency", "b.json"),
    ]
    assert {k: v for k, v in rows[0].items() if k != "_path"} == success_row()


# -- presets -----------------------------------------------------------------------------------------
def test_baseline_presets_resolve_to_offline_lerobot_flags():
    d = resolve_preset("diffusion_cpu")
    assert (
        d.policy_type == "diffusion"
        and d.variant is None
        and d.config == "configs/policies/diffusion_cpu.json"
    )
    args = d.policy_args()
    assert "--policy.pretrained_backbone_weights=null" in args
    assert "--policy.down_dims=[128,256,512]" in args
    assert not any(a.startswith("--policy.input_keys") or a.startswith("--policy.train") for a in args)
    a = resolve_preset("act_cpu")
    assert a.policy_type == "act" and "--policy.pretrained_backbone_weights=null" in a.policy_args()
    # a bare policy type is passed through untouched
    t = resolve_preset("diffusion")
    assert t.policy_type == "diffusion" and t.policy_overrides == {} and t.config == "diffusion"


def test_preset_file_rules(tmp_path):
    p = tmp_path / "3dfdp_tiny.json"
    p.write_text(
        json.dumps({"_comment": "x", "variant": "noflow", "train": {"batch_size": 4}, "use_flow": False})
    )
    preset = load_preset_file(p)
    assert preset.policy_type == "3dfdp"  # from the file-name stem
    assert preset.variant == "noflow" and preset.train_overrides == {"batch_size": 4}
    assert preset.policy_args() == ["--policy.use_flow=false"]
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    with pytest.raises(ValueError, match="expected a JSON object"):
        load_preset_file(bad)
    with pytest.raises(FileNotFoundError, match="available presets"):
        resolve_preset("nonexistent_cpu")
    assert cli_value(None) == "null" and cli_value(True) == "true" and cli_value([1, 2]) == "[1,2]"
    assert cli_value({"a": 1}) == '{"a":1}' and cli_value(0.5) == "0.5"


def test_preset_extends_merges_parent_then_child(tmp_path):
    (tmp_path / "h3dp_base.json").write_text(
        json.dumps(
            {
                "_comment": "base",
                "variant": None,
                "train": {"batch_size": 32, "num_workers": 0},
                "horizon": 16,
                "lr": 1e-4,
            }
        )
    )
    (tmp_path / "h3dp_mid.json").write_text(
        json.dumps({"extends": "h3dp_base", "variant": "mid", "train": {"batch_size": 8}, "lr": 3e-4})
    )
    (tmp_path / "h3dp_leaf.json").write_text(
        json.dumps({"extends": "h3dp_mid", "variant": "leaf", "depth": 2})
    )
    leaf = load_preset_file(tmp_path / "h3dp_leaf.json")
    assert leaf.variant == "leaf" and leaf.label == "h3dp_leaf" and leaf.policy_type == "h3dp"
    # parent keys keep their order, overridden in place; new keys come last; train merged key by key
    assert leaf.policy_args() == ["--policy.horizon=16", "--policy.lr=0.0003", "--policy.depth=2"]
    assert leaf.train_overrides == {"batch_size": 8, "num_workers": 0}
    (tmp_path / "h3dp_a.json").write_text(json.dumps({"extends": "h3dp_b"}))
    (tmp_path / "h3dp_b.json").write_text(json.dumps({"extends": "h3dp_a"}))
    with pytest.raises(ValueError, match="'extends' loops"):
        load_preset_file(tmp_path / "h3dp_a.json")
    (tmp_path / "h3dp_orphan.json").write_text(json.dumps({"extends": "h3dp_missing"}))
    with pytest.raises(FileNotFoundError, match="'extends' must name a policy preset.*found 'h3dp_missing'"):
        load_preset_file(tmp_path / "h3dp_orphan.json")


def test_variant_presets_differ_from_their_base_only_where_they_say():
    """The shipped ablation presets resolve to their base's flags plus their own keys."""
    for child, base in (
        ("h3dp_cpu_no_layering", "h3dp_cpu"),
        ("3dfdp_cpu_flowdetach", "3dfdp_cpu"),
        ("3dfa_cpu_ddpm", "3dfa_cpu"),
        ("diffusion_cpu_ddpm100", "diffusion_cpu"),
    ):
        c, b = resolve_preset(child), resolve_preset(base)
        own = json.loads(c.path.read_text())
        changed = {k for k in c.policy_overrides if c.policy_overrides[k] != b.policy_overrides.get(k)}
        assert changed and changed <= set(own), (child, changed)
        assert c.variant is not None and c.train_overrides == b.train_overrides


def test_an_inference_only_preset_is_evaluated_on_its_parents_training(tmp_path):
    """3dfa_cpu_euler2 changes only lerobot-eval's flags: same training folder, steps and command as
    3dfa_cpu, its own run id, result file and protocol key; a preset that also changes training trains its own."""
    child, parent = resolve_preset("3dfa_cpu_euler2"), resolve_preset("3dfa_cpu")
    assert (child.label, child.train_label, parent.train_label) == ("3dfa_cpu_euler2", "3dfa_cpu", "3dfa_cpu")
    assert child.training_fields() == parent.training_fields() and child.policy_args() == parent.policy_args()
    assert child.inference_args() == ["--policy.num_inference_steps=2"] and parent.inference_args() == []
    cfg = _cfg(
        tmp_path,
        policies=["3dfa_cpu", "3dfa_cpu_euler2"],
        tasks=["reach-v3"],
        policy_train_steps={"3dfa_cpu": 700},
    )
    bench = Bench(cfg, show_progress=False)
    base_run, fast_run = plan_runs(bench.cfg)
    assert bench.train_run_dir(fast_run) == bench.train_run_dir(base_run)
    assert bench.train_run_dir(base_run) == bench.work / "runs" / base_run.run_id("t")  # as before the option
    assert fast_run.run_id("t") != base_run.run_id("t")
    assert bench.result_path(fast_run) != bench.result_path(base_run)
    assert bench.fixed_steps(fast_run) == bench.fixed_steps(base_run) == 700
    listed_by_own_label = Bench(
        _cfg(
            tmp_path,
            policies=["3dfa_cpu_euler2"],
            tasks=["reach-v3"],
            policy_train_steps={"3dfa_cpu_euler2": 90},
        ),
        show_progress=False,
    )
    with pytest.raises(
        ValueError, match="lists '3dfa_cpu_euler2', an evaluation-only preset.*under '3dfa_cpu'"
    ):
        listed_by_own_label.fixed_steps(plan_runs(listed_by_own_label.cfg)[0])
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    fast_cmd = bench.eval_command(fast_run, ckpt, tmp_path / "eval", 2)
    assert fast_cmd.index("--policy.num_inference_steps=2") == fast_cmd.index(f"--policy.path={ckpt}") + 1
    assert not any("num_inference_steps" in a for a in bench.eval_command(base_run, ckpt, tmp_path / "e", 2))
    assert bench.protocol_key(fast_run)["inference_overrides"] == {"num_inference_steps": 2}
    assert "inference_overrides" not in bench.protocol_key(base_run)

    (tmp_path / "3dfa_x.json").write_text(json.dumps({"horizon": 16}))
    (tmp_path / "3dfa_y.json").write_text(
        json.dumps({"extends": "3dfa_x", "inference": {"num_inference_steps": 2}})
    )
    (tmp_path / "3dfa_z.json").write_text(
        json.dumps({"extends": "3dfa_x", "horizon": 8, "inference": {"num_inference_steps": 2}})
    )
    assert load_preset_file(tmp_path / "3dfa_y.json").train_label == "3dfa_x"
    assert load_preset_file(tmp_path / "3dfa_z.json").train_label == "3dfa_z"
    (tmp_path / "3dfa_bad.json").write_text(json.dumps({"inference": ["--policy.num_inference_steps=2"]}))
    with pytest.raises(ValueError, match="'inference' must be an object of lerobot-eval --policy overrides"):
        load_preset_file(tmp_path / "3dfa_bad.json")


def test_protocol_extends_overrides_the_parent_and_rejects_loops(tmp_path):
    from lerobot_flowpolicies.bench.cli import _parse

    (tmp_path / "base.json").write_text(
        json.dumps(
            {
                "name": "base",
                "env": "aloha_3d",
                "tasks": ["AlohaTransferCube-v0", "AlohaInsertion-v0"],
                "n_demos": 50,
                "env_args": ["--env.control=ee"],
                "train_wall_s": 7200,
            }
        )
    )
    (tmp_path / "child.json").write_text(
        json.dumps(
            {
                "extends": "base",
                "_comment": "only what changes",
                "name": "child",
                "tasks": ["AlohaTransferCube-v0"],
                "env_args": ["--env.control=ee", "--env.top_fovy=40"],
            }
        )
    )
    cfg = _parse(RunConfig, [f"--config_path={tmp_path / 'child.json'}", "--n_demos=3"])
    assert cfg.name == "child" and cfg.env == "aloha_3d" and cfg.train_wall_s == 7200  # inherited
    assert cfg.tasks == ["AlohaTransferCube-v0"]  # lists are replaced, not appended
    assert cfg.env_args == ["--env.control=ee", "--env.top_fovy=40"]
    assert cfg.n_demos == 3  # the command line still wins
    (tmp_path / "a.json").write_text(json.dumps({"extends": "b", "name": "a"}))
    (tmp_path / "b.json").write_text(json.dumps({"extends": "a", "name": "b"}))
    with pytest.raises(ValueError, match=r"protocol .*a\.json: 'extends' loops \(a -> b -> a\)"):
        _parse(RunConfig, [f"--config_path={tmp_path / 'a.json'}"])
    (tmp_path / "orphan.json").write_text(json.dumps({"extends": "cpu-nowhere"}))
    with pytest.raises(
        FileNotFoundError, match=r"'extends' must name a protocol in .*found 'cpu-nowhere'; available: \["
    ):
        _parse(RunConfig, [f"--config_path={tmp_path / 'orphan.json'}"])


def test_shipped_protocols_parse_and_their_env_args_and_presets_resolve():
    """A typo in a protocol would otherwise surface only when its recording or training starts."""
    from dataclasses import make_dataclass

    import draccus
    from lerobot.envs.configs import EnvConfig

    from lerobot_flowpolicies.bench.cli import _parse
    from lerobot_flowpolicies.data.record import RecordConfig

    env_only = make_dataclass("EnvOnly", [("env", EnvConfig)])  # a real type: this module defers annotations
    protocols = sorted((REPO_ROOT / "configs" / "protocols").glob("*.json"))
    assert len(protocols) >= 6
    for path in protocols:
        cfg = _parse(RunConfig, [f"--config_path={path}"])
        env = draccus.parse(config_class=env_only, args=[f"--env.type={cfg.env}", *cfg.env_args]).env
        assert env.type == cfg.env, path.name
        for policy in cfg.policies:
            resolve_preset(policy)
        recording = draccus.parse(config_class=RecordConfig, args=[f"--env.type={cfg.env}", *cfg.record_args])
        if path.stem == "cpu-aloha-ee-dart":  # noisy execution, clean labels; the rest from cpu-aloha-ee
            assert recording.action_noise_std == 0.01 and env.control == "ee" and cfg.train_wall_s == 7200
        if path.stem == "cpu-aloha-ee-continuous-dart":  # both demo fixes in one recording
            assert recording.expert_variant == "continuous" and recording.action_noise_std == 0.01
            assert recording.action_noise_correlation == 0.95 and cfg.tasks == ["AlohaTransferCube-v0"]
        if path.stem == "cpu-aloha-ee-continuous-dart-smooth":  # the same training, smoothed at evaluation
            assert recording.expert_variant == "continuous" and recording.action_noise_std == 0.01
            assert cfg.eval_args == ["--policy.action_smoothing=0.3"] and cfg.policies == ["3dfa_cpu_fpn4"]
        if path.stem == "cpu-aloha-ee-continuous-dart-steady":  # the same training, ensembled + smoothed
            assert recording.expert_variant == "continuous" and cfg.policies == ["3dfa_cpu_fpn4"]
            policy = draccus.parse(
                config_class=FlowMatchActor3DConfig,
                args=["--" + a.removeprefix("--policy.") for a in cfg.eval_args],
            )
            assert (policy.temporal_ensemble_coeff, policy.n_action_steps, policy.action_smoothing) == (
                0.01,
                4,
                0.3,
            )
        if path.stem == "cpu-aloha-ee-continuous-dart-deltas-steady":  # deltas' training, steady's filters
            steady = _parse(
                RunConfig, [f"--config_path={path.with_name('cpu-aloha-ee-continuous-dart-steady.json')}"]
            )
            deltas = _parse(
                RunConfig, [f"--config_path={path.with_name('cpu-aloha-ee-continuous-dart-deltas.json')}"]
            )
            assert cfg.eval_args == steady.eval_args and cfg.policies == ["3dfa_cpu_fpn4_deltas"]
            assert cfg.policy_train_steps == deltas.policy_train_steps == {"3dfa_cpu_fpn4_deltas": 5113}
        if (
            path.stem == "cpu-aloha-ee-continuous-dart-baselines"
        ):  # LeRobot's policies on the 3dfa rows' demos
            assert recording.expert_variant == "continuous" and recording.action_noise_std == 0.01
            assert env.control == "ee" and cfg.policies == ["act_cpu", "diffusion_cpu"] and not cfg.eval_args
        if path.stem == "cpu-aloha-ee-wrist":
            assert env.cameras == ["top", "right_wrist", "left_wrist"] and env.mocap_markers is False
            assert env.control == "ee" and cfg.policies == ["3dfa_cpu_nodropout"]
        if path.stem == "cpu-aloha-ee-topzoom":  # inherits everything else through cpu-aloha-ee-nomarkers
            assert (
                env.top_fovy == 40
                and env.mocap_markers is False
                and cfg.n_demos == 50
                and cfg.train_wall_s == 7200
            )


def test_select_input_features_drops_depth_and_is_channel_first():
    feats = {
        "observation.state": {"dtype": "float32", "shape": [4], "names": None},
        "observation.point_cloud": {"dtype": "float32", "shape": [1024, 6], "names": None},
        "observation.images.corner2": {
            "dtype": "image",
            "shape": [128, 128, 3],
            "names": ["height", "width", "channels"],
        },
        "observation.images.corner2_depth": {
            "dtype": "image",
            "shape": [128, 128, 1],
            "names": ["height", "width", "channels"],
        },
        "action": {"dtype": "float32", "shape": [4], "names": None},
    }
    out = select_input_features(
        feats, ["observation.state", "observation.images.*"], ["observation.images.*_depth"]
    )
    assert out == {
        "observation.state": {"type": "STATE", "shape": [4]},
        "observation.images.corner2": {"type": "VISUAL", "shape": [3, 128, 128]},
    }
    with pytest.raises(ValueError, match="no dataset feature matches"):
        select_input_features(feats, ["observation.nothing"], [])


def test_parse_train_metrics_expands_lerobot_suffixes():
    line = "step:1K smpl:32K ep:12 epch:3.50 loss:0.123 grdn:1.5 lr:1.0e-04 updt_s:0.5 data_s:0.1 flow_epe:0.0042"
    m = parse_train_metrics(line)
    assert m["step"] == 1000 and m["smpl"] == 32000 and m["loss"] == pytest.approx(0.123)
    assert m["lr"] == pytest.approx(1e-4) and m["flow_epe"] == pytest.approx(0.0042)


def test_plan_runs_is_the_cartesian_product_and_expands_groups():
    cfg = RunConfig(policies=["diffusion_cpu", "act"], tasks=["reach-v3,button-press-v3"], seeds=[0, 1])
    runs = plan_runs(cfg)
    assert len(runs) == 2 * 2 * 2
    assert {r.task for r in runs} == {"reach-v3", "button-press-v3"}
    assert len(plan_runs(RunConfig(policies=["diffusion"], tasks=["very_hard"]))) == 5
    with pytest.raises(ValueError, match="unknown Meta-World task"):
        plan_runs(RunConfig(tasks=["not-a-task-v3"]))


# -- resume ------------------------------------------------------------------------------------------
def _cfg(tmp_path, **kw) -> RunConfig:
    base = dict(
        name="t",
        policies=["diffusion_cpu"],
        tasks=["reach-v3", "button-press-v3"],
        seeds=[0],
        n_demos=2,
        train_steps=5,
        n_eval_episodes=2,
        work_dir=tmp_path / "work",
        results_dir=tmp_path / "results",
        report=False,
    )
    base.update(kw)
    return RunConfig(**base)


def test_resume_skips_finished_runs_and_reruns_changed_or_forced(tmp_path, monkeypatch):
    bench = Bench(_cfg(tmp_path), show_progress=False)
    runs = plan_runs(bench.cfg)
    done = runs[0]
    write_result(
        success_row(task=done.task, protocol_key=json.loads(json.dumps(bench.protocol_key(done)))),
        bench.result_path(done),
    )
    called = []

    def fake_run_one(self, run):
        called.append(run.task)
        return success_row(task=run.task)

    monkeypatch.setattr(Bench, "run_one", fake_run_one)
    bench.run_all()
    assert called == [runs[1].task]  # the finished run was skipped

    called.clear()  # a changed protocol (more eval episodes) invalidates the old row
    Bench(_cfg(tmp_path, n_eval_episodes=5), show_progress=False).run_all()
    assert called == [r.task for r in runs]

    called.clear()
    Bench(_cfg(tmp_path, force=True), show_progress=False).run_all()
    assert called == [r.task for r in runs]


def _no_subprocess(*a, **k):
    raise AssertionError(f"no subprocess expected, got {a[0] if a else k}")


def fake_checkpoint(train_dir: Path, step: int) -> Path:
    """What lerobot-train leaves after saving ``step``: the model folder and its training state."""
    model = train_dir / "checkpoints" / f"{step:06d}" / "pretrained_model"
    model.mkdir(parents=True)
    (model / "config.json").write_text("{}")
    (model / "model.safetensors").write_bytes(b"")
    (model.parent / "training_state").mkdir()
    (model.parent / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
    return model


def output_dir(cmd: list[str]) -> Path:
    return Path(next(a for a in cmd if a.startswith("--output_dir=")).split("=", 1)[1])


def test_finished_dataset_and_checkpoint_are_reused_without_subprocesses(tmp_path, monkeypatch):
    monkeypatch.setattr("lerobot_flowpolicies.bench.runner.run_command", _no_subprocess)
    bench = Bench(_cfg(tmp_path), show_progress=False)
    run = plan_runs(bench.cfg)[0]
    name = bench.dataset_name(run.env, run.task)
    root = bench.work / "datasets" / name
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(
        json.dumps({"total_episodes": 2, "total_frames": 100, "features": {}})
    )
    (bench.work / "datasets" / f"{name}.done.json").write_text(json.dumps({"command": "rec", "wall_s": 3.0}))
    ds = bench.ensure_dataset(run.env, run.task)
    assert ds.root == root and ds.record_command == "rec"

    run_dir = bench.work / "runs" / run.run_id("t")
    model = fake_checkpoint(run_dir / "train", 5)
    (run_dir / "train_done.json").write_text(
        json.dumps(
            {"checkpoint": str(model), "steps": 5, "wall_s": 12.0, "commands": ["train"], "commit": "0ldc0de"}
        )
    )
    out = bench.train(run, ds, run_dir)
    assert (
        out.checkpoint == model and out.steps == 5 and out.wall_s == 12.0 and out.checkpoints == [(5, model)]
    )
    assert out.commit == "0ldc0de"  # a reused training keeps the commit it was trained at


def test_unmarked_dataset_is_moved_aside_and_recorded_again(tmp_path, monkeypatch):
    bench = Bench(_cfg(tmp_path), show_progress=False)
    run = plan_runs(bench.cfg)[0]
    root = bench.work / "datasets" / bench.dataset_name(run.env, run.task)
    (root / "meta").mkdir(parents=True)  # a crashed recording: no .done.json marker
    seen = []

    def fake_run(cmd, log_path, **kw):
        seen.append(cmd)
        (root / "meta").mkdir(parents=True)
        (root / "meta" / "info.json").write_text(
            json.dumps({"total_episodes": 2, "total_frames": 9, "features": {}})
        )
        from lerobot_flowpolicies.bench.subproc import CommandResult

        return CommandResult(0, 1.0, False, log_path)

    monkeypatch.setattr("lerobot_flowpolicies.bench.runner.run_command", fake_run)
    ds = bench.ensure_dataset(run.env, run.task)
    assert "flowpolicies-record" in seen[0][0] and "--num_episodes=2" in seen[0]
    assert ds.info["total_frames"] == 9
    assert list(root.parent.glob(f"{root.name}.stale-*"))


def probing_fcntl(contended):
    """fcntl for runner.py: an exclusive lock first tries without blocking and sets ``contended`` when it
    had to wait, so a test can hold its first caller until the second is known to be waiting."""
    import fcntl

    class ProbingFcntl:
        LOCK_EX, LOCK_UN, LOCK_NB = fcntl.LOCK_EX, fcntl.LOCK_UN, fcntl.LOCK_NB

        @staticmethod
        def flock(fh, op):
            if op == fcntl.LOCK_EX:
                try:
                    return fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    contended.set()  # held by the first caller: wait for it below
            return fcntl.flock(fh, op)

    return ProbingFcntl


def test_concurrent_runs_of_one_task_record_its_demos_once(tmp_path, monkeypatch):
    """Two harness processes (e.g. two training seeds) sharing a dataset: the second waits and reuses it.

    Deterministic: the recording does not finish until the other caller has found the dataset's lock
    taken (a non-blocking try that fails), so the second caller always goes through the waiting path."""
    import threading

    from lerobot_flowpolicies.bench import runner
    from lerobot_flowpolicies.bench.subproc import CommandResult

    bench = Bench(_cfg(tmp_path), show_progress=False)
    run = plan_runs(bench.cfg)[0]
    root = bench.work / "datasets" / bench.dataset_name(run.env, run.task)
    recordings, contended = [], threading.Event()

    def record_while_the_other_waits(cmd, log_path, **kw):
        recordings.append(cmd)
        (root / "meta").mkdir(parents=True)
        if not contended.wait(timeout=60):  # a safety net (a lock that does not exclude), not a timing
            raise AssertionError("the second caller never reached the dataset lock")
        (root / "meta" / "info.json").write_text(
            json.dumps({"total_episodes": 2, "total_frames": 9, "features": {}})
        )
        return CommandResult(0, 1.0, False, log_path)

    monkeypatch.setattr(runner, "fcntl", probing_fcntl(contended))
    monkeypatch.setattr(runner, "run_command", record_while_the_other_waits)
    found, errors = [], []

    def worker():
        try:
            found.append(Bench(_cfg(tmp_path), show_progress=False).ensure_dataset(run.env, run.task).root)
        except Exception as e:  # noqa: BLE001 - surfaced by the assert below
            errors.append(e)

    threads = [threading.Thread(target=worker) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and found == [root, root]
    assert contended.is_set() and len(recordings) == 1  # it waited, then reused the finished recording
    assert not list(root.parent.glob(f"{root.name}.stale-*"))


def test_a_parent_and_its_inference_preset_started_together_train_once(tmp_path, monkeypatch):
    """3dfa_cpu and 3dfa_cpu_euler2 in two harness processes at once: the second waits on the training
    folder's lock and evaluates the checkpoint the first made (deterministic, as the dataset test above)."""
    import threading

    from lerobot_flowpolicies.bench import runner
    from lerobot_flowpolicies.bench.subproc import CommandResult

    cfg = dict(
        policies=["3dfa_cpu", "3dfa_cpu_euler2"], tasks=["reach-v3"], policy_train_steps={"3dfa_cpu": 5}
    )
    runs = plan_runs(Bench(_cfg(tmp_path, **cfg), show_progress=False).cfg)
    ds = Dataset(tmp_path / "ds", "local/x", {"total_frames": 100, "features": {}}, None, None)
    trainings, contended = [], threading.Event()

    def train_while_the_other_waits(cmd, log_path, **kw):
        trainings.append(cmd)
        if not contended.wait(timeout=60):  # a safety net (a lock that does not exclude), not a timing
            raise AssertionError("the second caller never reached the training lock")
        fake_checkpoint(output_dir(cmd), 5)
        return CommandResult(0, 1.0, False, log_path)

    monkeypatch.setattr(runner, "fcntl", probing_fcntl(contended))
    monkeypatch.setattr(runner, "run_command", train_while_the_other_waits)
    found, errors = [], []

    def worker(run):
        try:
            bench = Bench(_cfg(tmp_path, **cfg), show_progress=False)
            found.append(bench.train(run, ds, bench.train_run_dir(run)).checkpoint)
        except Exception as e:  # noqa: BLE001 - surfaced by the assert below
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(r,)) for r in runs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert contended.is_set() and len(trainings) == 1 and "--steps=5" in trainings[0]
    assert len(found) == 2 and found[0] == found[1] and found[0].parts[-3:-1] == ("checkpoints", "000005")


def test_eval_seeds_must_not_overlap_demo_seeds(tmp_path):
    bench = Bench(_cfg(tmp_path, eval_seed_start=3, n_eval_episodes=5), show_progress=False)
    root = tmp_path / "ds"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "flowpolicies_recording.json").write_text(
        json.dumps({"episode_seeds": [0, 1], "rejected_seeds": [4]})
    )
    with pytest.raises(BenchError, match=r"eval seeds 3..7 overlap demo seeds \[4\]"):
        bench.check_seeds(Dataset(root, "local/x", {}, None, None))


def test_wall_clock_budget_sets_steps_from_calibration_and_falls_back_on_hard_stop(tmp_path, monkeypatch):
    """Calibration at 2 steps/s with ~10 s startup and a 60 s budget -> --steps=100; an interrupted
    run falls back to the newest periodic checkpoint and is flagged stopped_early."""
    from lerobot_flowpolicies.bench.subproc import CommandResult

    bench = Bench(
        _cfg(tmp_path, train_steps=None, train_wall_s=60, calibration_steps=10), show_progress=False
    )
    run = plan_runs(bench.cfg)[0]
    ds = Dataset(tmp_path / "ds", "local/x", {"total_frames": 100, "features": {}}, None, None)
    run_dir = tmp_path / "run"
    cmds = []

    def fake_run(cmd, log_path, *, on_line=None, deadline_s=None, **kw):
        cmds.append((cmd, deadline_s))
        steps = int(next(a for a in cmd if a.startswith("--steps=")).split("=")[1])
        if "--save_checkpoint=false" in cmd:  # calibration: step k done at 10 + k/2 seconds
            for k in range(1, steps + 1):
                on_line(f"Training:  {k}/{steps} [00:01<00:01, 2.00step/s]", 10 + k / 2)
            return CommandResult(0, 10 + steps / 2, False, log_path)
        save = int(next(a for a in cmd if a.startswith("--save_freq=")).split("=")[1])
        for s in (save, 2 * save):  # killed after two periodic checkpoints
            fake_checkpoint(output_dir(cmd), s)
        return CommandResult(-2, deadline_s + 1, True, log_path)

    monkeypatch.setattr("lerobot_flowpolicies.bench.runner.run_command", fake_run)
    out = bench.train(run, ds, run_dir)
    (calib_cmd, _), (train_cmd, deadline) = cmds
    assert "--steps=10" in calib_cmd
    assert "--steps=100" in train_cmd and "--save_freq=20" in train_cmd
    assert deadline == pytest.approx(75.0)
    assert out.stopped_early and out.steps == 40 and out.calibration["steps_per_s"] == pytest.approx(2.0)
    assert json.loads((run_dir / "train_done.json").read_text())["stopped_early"] is True


def test_fixed_step_count_of_a_preset_skips_calibration_and_watchdog(tmp_path, monkeypatch):
    """A preset listed in policy_train_steps trains exactly that many steps, whatever train_wall_s says:
    no calibration run, no deadline, checkpoints every fifth for resuming; its protocol_key names the
    count while an unlisted preset's key stays what it was before the field existed."""
    from lerobot_flowpolicies.bench.subproc import CommandResult

    cfg = _cfg(
        tmp_path,
        train_steps=None,
        train_wall_s=1800,
        policies=["diffusion_cpu", "act_cpu"],
        tasks=["reach-v3"],
        policy_train_steps={"diffusion_cpu": 250},
    )
    bench = Bench(cfg, show_progress=False)
    fixed, timed = plan_runs(bench.cfg)
    ds = Dataset(tmp_path / "ds", "local/x", {"total_frames": 100, "features": {}}, None, None)
    cmds = []

    def fake_run(cmd, log_path, *, on_line=None, deadline_s=None, **kw):
        cmds.append((cmd, deadline_s))
        fake_checkpoint(output_dir(cmd), 250)
        return CommandResult(0, 5.0, False, log_path)

    monkeypatch.setattr("lerobot_flowpolicies.bench.runner.run_command", fake_run)
    out = bench.train(fixed, ds, tmp_path / "run")
    [(train_cmd, deadline)] = cmds
    assert "--steps=250" in train_cmd and "--save_freq=50" in train_cmd and deadline is None
    assert out.steps == 250 and not out.stopped_early and out.calibration is None
    assert out.budget == {"steps": 250, "epochs": None, "wall_s": None, "fixed": True, "resolved_steps": 250}
    assert bench.protocol_key(fixed)["fixed_steps"] == 250
    assert "fixed_steps" not in bench.protocol_key(timed) and bench.wall_budget(timed) == 1800


# -- tables, plots, README sections ------------------------------------------------------------------
def _hand_made_results(root: Path) -> None:
    for policy, rates in (
        ("diffusion_cpu", {"reach-v3": (0.4, 0.6), "drawer-open-v3": (0.2, 0.2)}),
        ("3dfdp_cpu", {"reach-v3": (0.9, 1.0), "drawer-open-v3": (0.5, 0.7)}),
    ):
        for task, (r0, r1) in rates.items():
            for seed, r in ((0, r0), (1, r1)):
                curve = [
                    {"step": 50, "success_rate": r / 2, "n_episodes": 10},
                    {"step": 100, "success_rate": r, "n_episodes": 50},
                ]
                write_result(
                    success_row(
                        policy=policy.split("_")[0],
                        policy_label=policy,
                        task=task,
                        seed=seed,
                        success_rate=r,
                        curve=curve,
                    ),
                    root / f"cpu__{policy}__{task}__seed{seed}.json",
                )
    write_result(
        latency_row(
            baselines={
                "diffusion_cpu": {"chunk_ms_median": 100.0, "ratio_to_this": 2.0},
                "diffusion_paper": {"chunk_ms_median": 900.0, "ratio_to_this": 18.0},
            }
        ),
        root / "latency" / "a.json",
    )
    write_result(
        latency_row(
            policy="diffusion",
            policy_label="diffusion_cpu",
            chunk_ms_median=100.0,
            chunk_ms_p90=120.0,
            speedup=1.0,
        ),
        root / "latency" / "b.json",
    )


def test_tables_plots_and_readme_sections_from_hand_made_jsons(tmp_path):
    results = tmp_path / "results"
    _hand_made_results(results)
    (results / "notes.json").write_text('{"not": "a result"}')  # ignored: no kind
    readme = tmp_path / "README.md"
    readme.write_text(
        "# X\n\n## Results\n<!-- results:start -->\nold typed table\n<!-- results:end -->\n\n"
        "## Speed\n<!-- speed:start -->\n<!-- speed:end -->\ntail text\n"
    )
    out = report.generate(results, readme=readme)
    table = (results / "README.md").read_text()
    # mean ± std over the two seeds, tasks sorted, mean column over tasks
    assert "| policy | drawer-open-v3 | reach-v3 | mean |" in table
    assert "| 3dfdp_cpu | 60.0 ± 14.1 | 95.0 ± 7.1 | 77.5 |" in table
    assert "| diffusion_cpu | 20.0 ± 0.0 | 50.0 ± 14.1 | 35.0 |" in table
    assert (
        "| 3dfdp_cpu | cpu | 1 | 50.0 | 60.0 | 7.0 | diffusion_cpu (100.0 ms) | 2.00x | diffusion_paper 18.00x | "
        "2.50 | 40.0 (32) |"
    ) in table
    assert "| diffusion_cpu | cpu | 1 | 100.0 | 120.0 | 7.0 | diffusion_cpu (100.0 ms) | 1.00x | – |" in table
    for name in ("success_cpu_metaworld_3d.png", "curve_cpu_metaworld_3d.png", "latency_cpu.png"):
        assert (results / "plots" / name).stat().st_size > 1000
    text = readme.read_text()
    assert out["readme_sections"] == ["results", "speed"]
    assert "old typed table" not in text and "tail text" in text
    assert "| 3dfdp_cpu | 60.0 ± 14.1 | 95.0 ± 7.1 | 77.5 |" in text
    assert "](results/plots/success_cpu_metaworld_3d.png)" in text  # paths relative to the README
    # regenerating is idempotent
    report.generate(results, readme=readme)
    assert readme.read_text() == text


def test_readme_without_markers_is_left_alone(tmp_path):
    results = tmp_path / "results"
    _hand_made_results(results)
    readme = tmp_path / "README.md"
    readme.write_text("# no markers\n")
    out = report.generate(results, readme=readme, plots=False)
    assert out["readme_sections"] == [] and readme.read_text() == "# no markers\n"


def test_report_cli_and_malformed_result_error(tmp_path):
    results = tmp_path / "results"
    _hand_made_results(results)
    proc = subprocess.run(
        [str(BIN / "flowpolicies-bench"), "report", f"--results_dir={results}", "--readme=", "--plots=false"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "8 success rows, 2 latency rows" in proc.stdout
    bad = success_row()
    del bad["seed"]
    (results / "broken.json").write_text(json.dumps(bad))
    with pytest.raises(ResultSchemaError, match="broken.json: success row lacks seed"):
        report.generate(results, plots=False)


def _protocol(protocols: Path, name: str, tasks: list[str]) -> None:
    protocols.mkdir(parents=True, exist_ok=True)
    (protocols / f"{name}.json").write_text(json.dumps({"name": name, "env": "metaworld_3d", "tasks": tasks}))


def test_headline_takes_each_policys_best_preset_but_never_an_ablation(tmp_path):
    results, protocols = tmp_path / "results", tmp_path / "protocols"
    _hand_made_results(
        results
    )  # 3dfdp_cpu: reach 95 (2 seeds), drawer 60 -> 77.5; diffusion_cpu: 50, 20 -> 35.0
    _protocol(protocols, "cpu", ["reach-v3", "drawer-open-v3"])
    for label, task, rate in (
        ("3dfdp_cpu_noflow", "reach-v3", 1.0),
        ("3dfdp_cpu_noflow", "drawer-open-v3", 1.0),
        ("3dfdp_cpu_flowdetach", "reach-v3", 1.0),  # better, but only 1 of the 2 tasks
        ("3dfdp_cpu", "button-press-v3", 0.0),
    ):  # not a task of the protocol: left out
        write_result(
            success_row(policy="3dfdp", policy_label=label, task=task, success_rate=rate),
            results / f"cpu__{label}__{task}.json",
        )
    for preset, label, policy, rate in (
        ("cpu-aloha-a", "3dfa_cpu", "3dfa", 0.1),
        ("cpu-aloha-b", "3dfa_cpu_fpn4", "3dfa", 0.9),
        ("cpu-aloha-b", "act_cpu", "act", 0.72),
        ("cpu-smoke-aloha", "act_cpu", "act", 1.0),
    ):
        write_result(
            success_row(
                policy=policy,
                policy_label=label,
                env="aloha_3d",
                task="AlohaTransferCube-v0",
                preset=preset,
                success_rate=rate,
            ),
            results / f"{preset}__{label}.json",
        )
    write_result(
        success_row(
            policy="3dfdp",
            policy_label="3dfdp_cpu",
            task="button-press-v3",
            preset="quickstart",
            n_demos=5,
            n_eval_episodes=5,
            success_rate=0.4,
            train_steps=68,
            train_wall_s=600.0,
            created="2026-12-21T10:00:00+00:00",
        ),
        results / "quickstart.json",
    )
    write_result(  # a one-question study protocol has its own table, no headline column
        success_row(
            policy="h3dp", policy_label="h3dp_cpu_sample_gamma", preset="cpu-h3dp-gamma", success_rate=0.5
        ),
        results / "cpu-h3dp-gamma.json",
    )
    text = report.headline_section(load_results(results, "success"), "docs/results/README.md", protocols)
    assert "| policy | Meta-World `cpu` (2 tasks) | ALOHA TransferCube |" in text
    assert "| `3dfdp` | 77.5 (`3dfdp_cpu`) | – |" in text
    assert "| `3dfa` | – | 90.0 (`3dfa_cpu_fpn4`, `cpu-aloha-b`) |" in text
    # the smoke protocol's 100% is a check of the machinery, not a result
    assert "| `act` (LeRobot) | – | 72.0 (`act_cpu`, `cpu-aloha-b`) |" in text
    assert "| `diffusion` (LeRobot) | 35.0 (`diffusion_cpu`) | – |" in text
    assert (
        "`cpu`: mean over 2 tasks (reach-v3, drawer-open-v3), 10 demos per task, 50 eval episodes per run"
        in text
    )
    assert (
        "Quickstart (`bash examples/quickstart.sh`, 2026-12-21): `3dfdp_cpu` on button-press-v3, 5 demos, "
        "68 training steps in 600 s, 40% of 5 eval episodes."
    ) in text
    assert text.rstrip().endswith("[docs/results/README.md](docs/results/README.md).")
    # a protocol whose rows cover only part of its tasks says how many
    _protocol(protocols, "cpu", ["reach-v3", "drawer-open-v3", "faucet-open-v3"])
    text = report.headline_section(load_results(results, "success"), None, protocols)
    assert "| `3dfdp` | 77.5 (`3dfdp_cpu`, 2/3 tasks) | – |" in text and "Every table" not in text
    # the README receives it between its headline markers, linked relative to the README
    readme = tmp_path / "README.md"
    readme.write_text("# X\n<!-- headline:start -->\nold\n<!-- headline:end -->\n")
    out = report.generate(results, readme=readme, plots=False, protocols_dir=protocols)
    assert out["readme_sections"] == ["headline"]
    assert "[results/README.md](results/README.md)" in readme.read_text() and "old" not in readme.read_text()
    assert "## Best preset per policy" in (results / "README.md").read_text()


def test_a_quickstart_row_is_reported_with_its_own_command_and_wall_time(tmp_path):
    """`flowpolicies-bench quickstart` has no protocol file: its row carries the command and the wall time."""
    results = tmp_path / "results"
    quick = {
        "command": "flowpolicies-bench quickstart --task=faucet-open-v3",
        "wall_s": 1234.4,
        "reused": False,
        "plot": "outputs/quickstart/quickstart.png",
    }
    write_result(
        success_row(
            policy="3dfa",
            policy_label="3dfa_cpu",
            task="faucet-open-v3",
            preset="quickstart",
            n_eval_episodes=10,
            success_rate=0.7,
            train_steps=450,
            train_wall_s=900.0,
            created="2026-12-22T10:00:00+00:00",
            quickstart=quick,
        ),
        results / "quickstart.json",
    )
    write_result(success_row(), results / "cpu.json")
    rows = load_results(results, "success")
    lines = report.run_provenance_lines(rows)
    assert len(lines) == 2
    assert lines[1] == (
        "- 3dfa_cpu / faucet-open-v3 / seed 0: 2026-12-22, 2-core Test CPU, commit abc1234, "
        "450 steps in 900 s, 1234 s end to end: `flowpolicies-bench quickstart --task=faucet-open-v3`"
    )
    assert "configs/protocols/quickstart.json" not in "\n".join(lines)
    assert lines[0].endswith(
        "`flowpolicies-bench run --config_path=configs/protocols/cpu.json "
        "--policies='[diffusion_cpu]' --tasks='[reach-v3]' --seeds='[0]'`"
    )
    text = report.headline_section(rows, None, None)
    assert (
        "Quickstart (`bash examples/quickstart.sh`, 2026-12-22): `3dfa_cpu` on faucet-open-v3, 10 demos, "
        "450 training steps in 900 s, 70% of 10 eval episodes (21 min end to end)."
    ) in text
    # a reused run measured nothing: no end-to-end time
    write_result(
        success_row(
            policy="3dfa",
            policy_label="3dfa_cpu",
            task="faucet-open-v3",
            preset="quickstart",
            quickstart={**quick, "wall_s": 3.0, "reused": True},
        ),
        results / "quickstart.json",
    )
    (line,) = [x for x in report.run_provenance_lines(load_results(results, "success")) if "quickstart" in x]
    assert "end to end" not in line and line.endswith("`flowpolicies-bench quickstart --task=faucet-open-v3`")


def test_the_report_reads_the_shipped_protocols():
    from lerobot_flowpolicies.bench.shipped import configs_root

    assert configs_root() / "protocols" == report.PROTOCOLS_DIR
    assert (report.PROTOCOLS_DIR / "cpu.json").exists()


BREADTH = {
    "easy": ["coffee-button-v3", "lever-pull-v3"],
    "medium": ["basketball-v3", "hammer-v3", "peg-insert-side-v3"],
    "hard": ["assembly-v3", "pick-out-of-hole-v3", "push-v3"],
    "very_hard": ["shelf-place-v3", "stick-pull-v3"],
}


def test_breadth_protocol_is_reported_by_difficulty_group_next_to_the_papers_figures(tmp_path):
    results, protocols = tmp_path / "results", tmp_path / "protocols"
    _protocol(protocols, "cpu-breadth", [t for ts in BREADTH.values() for t in ts])
    # 3dfa_cpu: easy 100 / 50 -> 75.0; medium one task of three, 20; hard none; very hard 0 / 40 -> 20.0;
    # overall (1.0 + 0.5 + 0.2 + 0.0 + 0.4) / 5 = 42.0 over 5 of 10 tasks
    for task, rate in (
        ("coffee-button-v3", 1.0),
        ("lever-pull-v3", 0.5),
        ("basketball-v3", 0.2),
        ("shelf-place-v3", 0.0),
        ("stick-pull-v3", 0.4),
    ):
        write_result(
            {
                **success_row(
                    policy="3dfa", policy_label="3dfa_cpu", task=task, preset="cpu-breadth", success_rate=rate
                ),
                # basketball's expert failed 2 of 12 seeds: 10 accepted demos at a rate of 10/12
                "demo_seeds": list(range(12 if task == "basketball-v3" else 10))[:10],
                "demo_acceptance_rate": 10 / 12 if task == "basketball-v3" else 1.0,
            },
            results / f"cpu-breadth__3dfa_cpu__metaworld_3d__{task}__seed0.json",
        )
    # diffusion_cpu on two seeds of one hard task: (0.1 + 0.3) / 2 = 20.0
    for seed, rate in ((0, 0.1), (1, 0.3)):
        write_result(
            success_row(task="push-v3", preset="cpu-breadth", seed=seed, success_rate=rate),
            results / f"cpu-breadth__diffusion_cpu__metaworld_3d__push-v3__seed{seed}.json",
        )
    text = report.group_tables(load_results(results, "success"), protocols)
    assert (
        "| policy | easy (2 of 28 tasks: coffee-button-v3, lever-pull-v3) | medium (3 of 11 tasks: basketball-v3, "
        "hammer-v3, peg-insert-side-v3) | hard (3 of 6 tasks: assembly-v3, pick-out-of-hole-v3, push-v3) | "
        "very_hard (2 of 5 tasks: shelf-place-v3, stick-pull-v3) | overall |"
    ) in text
    assert "| 3dfa_cpu | 75.0 (2/2) | 20.0 (1/3) | – (0/3) | 20.0 (2/2) | 42.0 (5/10) |" in text
    assert "| diffusion_cpu | – (0/2) | – (0/3) | 20.0 (1/3) | – (0/2) | 20.0 (1/10) |" in text
    paper = "from the 3D FDP paper (GPU-scale training, every task of the group)"
    assert f"| 3D FDP, {paper} | 86.5 | 55.3 | 55.6 | 47.9 | – |" in text
    assert f"| DP3, {paper} | 85.8 | 51.1 | 52.4 | 46.5 | – |" in text
    assert "arXiv 2509.18676" in text
    assert (
        "Scripted demos, accepted of the seeds the expert was run on: coffee-button-v3 10 of 10, "
        "lever-pull-v3 10 of 10, basketball-v3 10 of 12, shelf-place-v3 10 of 10, stick-pull-v3 10 of 10."
    ) in text
    # a protocol that does not sample every group gets no group table
    _protocol(protocols, "cpu-breadth", ["coffee-button-v3", "basketball-v3"])
    assert report.group_tables(load_results(results, "success"), protocols) == ""
    _protocol(protocols, "cpu-breadth", [t for ts in BREADTH.values() for t in ts])
    out = report.generate(results, plots=True, protocols_dir=protocols)
    plots = {p.name for p in out["plots"]}
    assert {"groups_cpu-breadth_metaworld_3d.png", "success_cpu-breadth_metaworld_3d.png"} <= plots
    assert (results / "plots" / "groups_cpu-breadth_metaworld_3d.png").stat().st_size > 1000
    assert (
        "![groups_cpu-breadth_metaworld_3d](plots/groups_cpu-breadth_metaworld_3d.png)"
        in (results / "README.md").read_text()
    )


def test_multitask_rows_are_tabled_against_the_parent_presets_single_task_rows(tmp_path):
    configs = tmp_path / "configs"
    protocols, policies, results = configs / "protocols", configs / "policies", tmp_path / "results"
    policies.mkdir(parents=True)
    (policies / "3dfa_cpu_multitask.json").write_text(
        json.dumps({"extends": "3dfa_cpu", "use_language": True})
    )
    _protocol(protocols, "cpu", ["button-press-v3", "drawer-open-v3"])
    (protocols / "cpu-multitask-3dfa.json").write_text(json.dumps({"extends": "cpu", "multitask": True}))
    tasks = ["button-press-v3", "drawer-open-v3"]
    for task, multi, single, steps in (
        ("button-press-v3", 0.7, 0.84, 1910),
        ("drawer-open-v3", 1.0, 0.9, 1802),
    ):
        common = dict(policy="3dfa", task=task)
        write_result(
            success_row(**common, policy_label="3dfa_cpu", success_rate=single, train_steps=steps),
            results / f"cpu__3dfa_cpu__{task}.json",
        )
        write_result(
            success_row(
                **common,
                policy_label="3dfa_cpu_multitask",
                preset="cpu-multitask-3dfa",
                success_rate=multi,
                train_steps=3712,
                train_tasks=tasks,
            ),
            results / f"cpu-multitask-3dfa__3dfa_cpu_multitask__{task}.json",
        )
    # a single-task row of another protocol is not the counterpart
    write_result(
        success_row(
            policy="3dfa",
            policy_label="3dfa_cpu",
            preset="cpu-speed",
            task="button-press-v3",
            success_rate=0.0,
        ),
        results / "cpu-speed__3dfa_cpu__button-press-v3.json",
    )
    text = report.multitask_tables(load_results(results, "success"), protocols)
    assert (
        "one `3dfa_cpu_multitask` policy trained on button-press-v3, drawer-open-v3 together, against one "
        "`3dfa_cpu` policy per task (protocol `cpu`)"
    ) in text
    assert "| button-press-v3 | 0 | 70.0 | 3712 | 84.0 | 1910 | -14.0 |" in text
    assert "| drawer-open-v3 | 0 | 100.0 | 3712 | 90.0 | 1802 | +10.0 |" in text
    assert "| mean | | 85.0 | | 87.0 | | -2.0 |" in text
    assert report.multitask_tables(load_results(results, "success"), None) == ""
    provenance = "\n".join(report.run_provenance_lines(load_results(results, "success")))
    # one training made both rows: the reproducing command names every task it learned, not the row's alone
    assert "--policies='[3dfa_cpu_multitask]' --tasks='[button-press-v3,drawer-open-v3]'" in provenance
    assert "--policies='[3dfa_cpu]' --tasks='[button-press-v3]'" in provenance
    (results / "cpu__3dfa_cpu__drawer-open-v3.json").unlink()  # no counterpart: no invented figure
    text = report.multitask_tables(load_results(results, "success"), protocols)
    assert "| drawer-open-v3 | 0 | 100.0 | 3712 | – | – | – |" in text and "| mean |" not in text


def test_plots_put_ablations_in_their_own_figure_and_drop_stale_files(tmp_path):
    results, protocols = tmp_path / "results", tmp_path / "protocols"
    _hand_made_results(results)
    _protocol(protocols, "cpu", ["reach-v3", "drawer-open-v3"])
    write_result(
        success_row(policy="3dfdp", policy_label="3dfdp_cpu_noflow", task="reach-v3", success_rate=1.0),
        results / "cpu__3dfdp_cpu_noflow__reach-v3.json",
    )
    (results / "plots").mkdir(parents=True)
    (results / "plots" / "success_gone_metaworld_3d.png").write_bytes(b"old")
    (results / "plots" / "diagram.png").write_bytes(b"not ours")
    out = report.generate(results, protocols_dir=protocols)
    names = {p.name for p in out["plots"]}
    assert {"success_cpu_metaworld_3d.png", "variants_cpu_metaworld_3d_3dfdp.png"} <= names
    assert "variants_cpu_metaworld_3d_diffusion.png" not in names  # one preset: nothing to compare
    assert not (results / "plots" / "success_gone_metaworld_3d.png").exists()
    assert (results / "plots" / "diagram.png").exists()


def test_flow_error_rows_are_reported_beside_success(tmp_path):
    import json

    from lerobot_flowpolicies.bench.report import flow_error_lines, load_flow_errors

    row = {
        "kind": "flow_error",
        "policy": "3dfdp",
        "variant": None,
        "policy_label": "3dfdp_cpu",
        "config": "configs/policies/3dfdp_cpu.json",
        "task": "button-press-v3",
        "flow_epe_mm": 2.4456,
        "zero_flow_epe_mm": 2.854,
        "frames": 181,
        "heldout_seeds": [200, 201],
        "train_steps": 562,
        "created": "2026-12-13T18:00:00+00:00",
        "commit": "abcdef1234567",
        "commands": ["/venv/bin/flowpolicies-record x", "flowpolicies-bench flow-error y"],
    }
    (tmp_path / "flow").mkdir()
    (tmp_path / "flow" / "f.json").write_text(json.dumps(row))
    (tmp_path / "flow" / "g.json").write_text(
        json.dumps({**row, "task": "drawer-open-v3", "flow_epe_mm": 1.0})
    )
    (tmp_path / "flow" / "h.json").write_text(
        json.dumps(
            {
                **row,
                "task": "drawer-open-v3",
                "flow_epe_mm": 2.0,
                "seed": 1,
                "action_l1_by_plan": {"predicted": 0.04, "ground_truth": 0.03, "zero": 0.07},
            }
        )
    )
    (tmp_path / "other.json").write_text(json.dumps({"kind": "data_stack"}))
    rows = load_flow_errors(tmp_path)
    assert len(rows) == 3
    lines = flow_error_lines(rows)
    assert "| policy | button-press-v3 | drawer-open-v3 |" in lines
    assert "| 3dfdp_cpu | 2.45 (2.85) | 1.50 (2.85, mean of 2 training seeds) |" in lines
    assert any(
        line.startswith(
            "- 3dfdp_cpu / button-press-v3 / seed 0: 181 frames of seeds [200, 201], checkpoint "
            "after 562 steps"
        )
        and line.endswith(": `flowpolicies-bench flow-error y`")
        for line in lines
    )
    assert any(
        line.startswith("- 3dfdp_cpu / drawer-open-v3 / seed 1:")
        and "zero flow as the plan: 0.040 / 0.030 / 0.070" in line
        for line in lines
    )


# -- one tiny real run, shared by the end-to-end tests below ----------------------------------------
SMOKE_ENV_ARGS = '--env_args=["--env.episode_length=60","--env.image_height=64","--env.image_width=64","--env.num_points=256"]'


@pytest.fixture(scope="module")
def smoke_bench(tmp_path_factory):
    """One real `flowpolicies-bench run` of the cpu-smoke protocol for LeRobot's diffusion and 3dfdp_cpu:
    flowpolicies-record -> lerobot-edit-dataset -> lerobot-train -> lerobot-eval -> result JSONs -> table +
    plots, all in a tmp dir (never the repository's docs/results). The tests below read it in file order
    (one module: one xdist worker), the resume test last but one, the flow-error test last."""
    root = tmp_path_factory.mktemp("smoke_bench")
    results, work = root / "results", root / "work"
    repo_results = sorted(p.name for p in (REPO_ROOT / "docs" / "results").glob("**/*"))
    common = [
        "--config_path=configs/protocols/cpu-smoke.json",
        "--n_demos=1",
        SMOKE_ENV_ARGS,
        f"--results_dir={results}",
        f"--work_dir={work}",
        "--num_threads=1",
    ]
    run = [
        str(BIN / "flowpolicies-bench"),
        "run",
        *common,
        "--policies=[diffusion_cpu,3dfdp_cpu]",
        "--train_steps=4",
        "--batch_size=4",
        "--log_freq=2",
        "--save_freq=2",
        "--n_eval_episodes=1",
        "--curve_eval_episodes=0",
    ]
    proc = subprocess.run(run, capture_output=True, text=True, timeout=1200, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    return SimpleNamespace(
        run=run, common=common, results=results, work=work, stdout=proc.stdout, repo_results=repo_results
    )


def _smoke_row(smoke_bench, label: str) -> dict:
    (row,) = [r for r in load_results(smoke_bench.results, "success") if r["policy_label"] == label]
    return row


@pytest.mark.slow
def test_cpu_smoke_protocol_end_to_end(smoke_bench, monkeypatch, capsys):
    rows = load_results(smoke_bench.results, "success")
    assert sorted(r["policy_label"] for r in rows) == ["3dfdp_cpu", "diffusion_cpu"]
    row = _smoke_row(smoke_bench, "diffusion_cpu")
    assert row["policy"] == "diffusion" and row["preset"] == "cpu-smoke" and row["train_steps"] == 4
    assert row["n_eval_episodes"] == 1 and 0.0 <= row["success_rate"] <= 1.0
    run_dir = smoke_bench.work / "runs" / row["run_id"]
    assert row["commit"] == json.loads((run_dir / "train_done.json").read_text())["commit"]
    assert row["eval_seeds"][0] == 100000 and max(row["demo_seeds"]) < 100000
    assert any("lerobot-train" in c for c in row["commands"]) and any(
        "lerobot-eval" in c for c in row["commands"]
    )
    assert "observation.point_cloud" not in row["dataset"]["train_columns"]
    flow_row = _smoke_row(smoke_bench, "3dfdp_cpu")
    assert "observation.point_cloud" in flow_row["dataset"]["train_columns"]
    assert flow_row["dataset"]["repo_id"] == row["dataset"]["repo_id"]  # one recording serves both
    readme = (smoke_bench.results / "README.md").read_text()
    assert readme.count("diffusion_cpu") >= 2 and readme.count("3dfdp_cpu") >= 2
    assert (smoke_bench.results / "plots" / "success_cpu-smoke_metaworld_3d.png").exists()
    # resume: a second invocation (the console script's main, in process) skips both finished runs
    monkeypatch.setattr("lerobot_flowpolicies.bench.runner.run_command", _no_subprocess)
    monkeypatch.chdir(REPO_ROOT)
    assert bench_main(smoke_bench.run[1:]) == 0
    out = capsys.readouterr().out
    assert len(re.findall(r"done, skipping", out)) == 2, out[-2000:]
    assert sorted(p.name for p in (REPO_ROOT / "docs" / "results").glob("**/*")) == smoke_bench.repo_results


@pytest.mark.slow
def test_a_training_killed_after_a_checkpoint_resumes_from_it(smoke_bench, monkeypatch, capsys):
    """lerobot-train --resume from the step-2 checkpoint (exactness is tests/production/test_resume.py's)."""
    row = _smoke_row(smoke_bench, "diffusion_cpu")
    run_dir = smoke_bench.work / "runs" / row["run_id"]
    ckpts = run_dir / "train" / "checkpoints"
    step2_weights = (ckpts / "000002" / "pretrained_model" / "model.safetensors").read_bytes()
    shutil.rmtree(ckpts / "000004")
    (ckpts / "last").unlink()
    (ckpts / "last").symlink_to("000002")
    for path in (run_dir / "train_done.json", smoke_bench.results / f"{row['run_id']}.json"):
        path.unlink()
    shutil.rmtree(run_dir / "eval")
    monkeypatch.chdir(REPO_ROOT)
    assert bench_main(smoke_bench.run[1:]) == 0  # the console script's main, in process
    out = capsys.readouterr().out
    assert "resuming from step 2 of 4" in out and "done, skipping" in out, out[-3000:]  # 3dfdp's is done
    resumed = _smoke_row(smoke_bench, "diffusion_cpu")
    assert resumed["resumed_from_step"] == 2 and resumed["train_steps"] == 4
    assert resumed["commands"][-2].endswith("train_config.json --resume=true")
    assert "Resuming data order" in (run_dir / "train.log").read_text(errors="replace")
    assert (ckpts / "000002" / "pretrained_model" / "model.safetensors").read_bytes() == step2_weights
    assert json.loads((ckpts / "000004" / "training_state" / "training_step.json").read_text())["step"] == 4


@pytest.mark.slow
def test_flow_error_command_measures_a_finished_3dfdp_run(smoke_bench, monkeypatch):
    """`flow-error` on the smoke run's 3dfdp: held-out episodes recorded with fresh seeds, the zero-motion
    baseline equal to the held-out labels' own mean displacement norm."""
    import numpy as np
    import pandas as pd

    bench = [str(BIN / "flowpolicies-bench"), "flow-error", *smoke_bench.common]
    monkeypatch.chdir(REPO_ROOT)
    with pytest.raises(BenchError, match="no finished training") as missing:
        bench_main([*bench[1:], "--policies=[3dfdp_cpu_flowdetach]"])  # the console script's main
    assert "train it first with `flowpolicies-bench run" in str(missing.value)
    proc = subprocess.run(
        [
            *bench,
            "--policies=[3dfdp_cpu]",
            "--heldout_episodes=1",
            "--heldout_seed_start=300",
            "--plan_sources=true",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=REPO_ROOT,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    (path,) = (smoke_bench.results / "flow").glob("flow_error__*.json")
    row = json.loads(path.read_text())
    assert row["kind"] == "flow_error" and row["policy_label"] == "3dfdp_cpu"
    assert len(row["heldout_seeds"]) == 1 and row["heldout_seeds"][0] >= 300  # the expert may reject a seed
    assert row["train_steps"] == 4 and row["trained_by"].endswith(".json")
    assert any("flowpolicies-record" in c and "--seed_start=300" in c for c in row["commands"])
    assert np.isfinite(row["flow_epe_mm"]) and row["flow_epe_mm"] > 0
    plans = row["action_l1_by_plan"]
    assert sorted(plans) == ["ground_truth", "predicted", "zero"] and all(
        np.isfinite(v) and v > 0 for v in plans.values()
    )
    assert len(set(plans.values())) == 3  # the plan really conditions the 4-step generator

    (heldout,) = [p for p in (smoke_bench.work / "datasets").iterdir() if p.is_dir() and "_n1_s300" in p.name]
    frames = pd.concat(pd.read_parquet(f) for f in sorted((heldout / "data").glob("**/*.parquet")))
    disp = np.stack(
        [np.stack(list(map(np.stack, d))) for d in frames["observation.scene_flow.displacements"]]
    )
    valid = np.stack([np.stack(list(v)) for v in frames["observation.scene_flow.valid"]]).astype(float)
    zero_mm = 1000 * (np.linalg.norm(disp, axis=-1) * valid).sum() / valid.sum()
    assert row["zero_flow_epe_mm"] == pytest.approx(zero_mm, rel=1e-4)
    assert row["frames"] == len(frames)
    assert "| 3dfdp_cpu |" in (smoke_bench.results / "README.md").read_text()


def test_a_fixed_step_count_given_on_the_command_line_is_in_the_reproducing_command():
    """cpu.json trains 3dfdp_cpu for 30 minutes and diffusion_cpu a fixed 1,745 steps; a row that trained a
    count its protocol does not give needs --policy_train_steps to be reproduced, an inference-only variant
    under its parent's name."""
    fixed = {"steps": 1348, "epochs": None, "wall_s": None, "fixed": True, "resolved_steps": 1348}
    own = success_row(policy="3dfdp", policy_label="3dfdp_cpu", train_steps=1348, train_budget=fixed)
    assert report.fixed_steps_flag(own) == """--policy_train_steps='{"3dfdp_cpu": 1348}'"""
    variant = success_row(
        policy="3dfa",
        policy_label="3dfa_cpu_euler1",
        train_steps=1348,
        train_budget=fixed,
        preset="cpu-speed",
    )
    assert report.fixed_steps_flag(variant) == """--policy_train_steps='{"3dfa_cpu": 1348}'"""
    from_protocol = success_row(
        policy="diffusion",
        policy_label="diffusion_cpu",
        train_steps=1745,
        train_budget={**fixed, "steps": 1745},
    )
    assert report.fixed_steps_flag(from_protocol) == ""
    walled = success_row(
        policy="3dfdp", policy_label="3dfdp_cpu", train_steps=700, train_budget={"fixed": False}
    )
    assert report.fixed_steps_flag(walled) == ""
    assert "--policy_train_steps" in report.run_provenance_lines([own])[0]


def test_a_row_is_dirty_for_edited_code_but_not_for_the_results_pages_the_harness_rewrites(tmp_path):
    from lerobot_flowpolicies.bench.machine import git_commit

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    (tmp_path / "docs" / "results").mkdir(parents=True)
    (tmp_path / "docs" / "results" / "README.md").write_text("table\n")
    (tmp_path / "README.md").write_text("headline\n")
    (tmp_path / "model.py").write_text("x = 1\n")
    git("init", "-q")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    sha = git_commit(tmp_path)
    assert re.fullmatch(r"[0-9a-f]{40}", sha)
    (tmp_path / "docs" / "results" / "README.md").write_text("regenerated table\n")
    (tmp_path / "docs" / "results" / "new_row.json").write_text("{}\n")
    (tmp_path / "README.md").write_text("regenerated headline\n")
    assert git_commit(tmp_path) == sha
    (tmp_path / "model.py").write_text("x = 2\n")
    assert git_commit(tmp_path) == f"{sha}-dirty"
