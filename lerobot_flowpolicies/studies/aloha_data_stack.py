"""Measures the ALOHA data stack (docs/data-stack.md): ``aloha_3d`` step time vs LeRobot's stock ``aloha``
env, scripted-expert acceptance over 100 seeds, and the 50-episode datasets of both tasks in both control
modes (recording throughput, a load through LeRobot's own ``LeRobotDataset``, scene-flow label
accuracy). Writes ``docs/results/aloha_data_stack.json`` and the section of docs/data-stack.md between
``<!-- aloha-data:start -->`` and ``<!-- aloha-data:end -->``.

    python -m lerobot_flowpolicies.studies.aloha_data_stack

The datasets are recorded by the harness itself (protocols ``cpu-aloha-ee`` / ``cpu-aloha-joint``), so
the benchmark runs reuse them; a stage whose dataset exists is not recorded again, and the JSON is
written after every stage so an interrupted run keeps what it measured.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from lerobot_flowpolicies.bench.machine import REPO_ROOT, machine_label
from lerobot_flowpolicies.bench.shipped import configs_root

TASKS = ("AlohaTransferCube-v0", "AlohaInsertion-v0")
CONTROLS = ("ee", "joint")
PROTOCOLS = {c: configs_root() / "protocols" / f"cpu-aloha-{c}.json" for c in CONTROLS}


def step_time(task: str, steps: int) -> dict:
    """One 240x320 camera, RGB-D + 1024-point cloud, vs the stock env's default rendering, same process."""
    from lerobot_flowpolicies.studies.env_step_time import aloha_3d_step_ms, stock_aloha_step_ms

    ours = aloha_3d_step_ms(task, steps, warmup=5, height=240, width=320, num_points=1024, camera="top")
    stock = stock_aloha_step_ms(task, steps, warmup=5)
    return {
        "task": task,
        "steps": steps,
        "stock_aloha_step_ms": stock,
        "aloha_3d": ours,
        "speedup": stock / ours["step_ms"],
        "ours_emits": "240x320 top RGB + depth + calibration + 1024-point cloud",
    }


def protocol_config(control: str, workers: int):
    import draccus

    from lerobot_flowpolicies.bench.configs import RunConfig
    from lerobot_flowpolicies.bench.extends import resolved_protocol_file

    with resolved_protocol_file(str(PROTOCOLS[control])) as path, open(path) as f:
        cfg = draccus.load(RunConfig, f)
    cfg.record_workers = workers
    return cfg


def record_dataset(task: str, control: str, workers: int, flow_episodes: int) -> dict:
    """Record (or reuse) the harness's dataset, then load it with LeRobot and check its flow labels."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.bench.runner import Bench
    from lerobot_flowpolicies.data.record import load_recording_meta
    from lerobot_flowpolicies.studies.data_stack import flow_label_accuracy

    cfg = protocol_config(control, workers)
    load_before = os.getloadavg()[0]
    ds = Bench(cfg).ensure_dataset(cfg.env, task)
    meta = load_recording_meta(ds.root)
    loaded = LeRobotDataset(ds.repo_id, root=ds.root)
    sample = loaded[len(loaded) // 2]
    return {
        "task": task,
        "control": control,
        "repo_id": ds.repo_id,
        "root": str(ds.root),
        "command": ds.record_command,
        "record_wall_s": ds.record_wall_s,
        "episodes": loaded.num_episodes,
        "frames": loaded.num_frames,
        "frames_per_s": meta["frames_per_s"],
        "num_workers": meta.get("num_workers", workers),
        "recorder_acceptance": meta["acceptance_rate"],
        "load_average_at_start": load_before,
        "action_dim": int(sample["action"].shape[-1]),
        "features": sorted(loaded.meta.features),
        **flow_label_accuracy(ds.root, ds.repo_id, flow_episodes),
    }


def lerobot_check(recording: dict, out_dir: Path) -> dict:
    """LeRobot's built-in ACT trains 2 steps on a recorded joint-mode dataset; lerobot-eval runs one
    episode."""
    import shlex
    import subprocess
    import time

    from lerobot_flowpolicies.bench.subproc import executable
    from lerobot_flowpolicies.integration import keys

    info = json.loads((Path(recording["root"]) / "meta" / "info.json").read_text())
    h, w, _ = info["features"][keys.rgb_key("top")]["shape"]
    features = json.dumps(
        {
            keys.OBS_STATE: {"type": "STATE", "shape": [14]},
            keys.rgb_key("top"): {"type": "VISUAL", "shape": [3, h, w]},
        }
    )
    train_dir, eval_dir = out_dir / "act_train", out_dir / "act_eval"
    train = [
        executable("lerobot-train"),
        "--policy.type=act",
        "--policy.pretrained_backbone_weights=null",
        f"--policy.input_features={features}",
        f"--dataset.repo_id={recording['repo_id']}",
        f"--dataset.root={recording['root']}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--steps=2",
        "--batch_size=2",
        "--num_workers=0",
        "--save_freq=2",
        "--wandb.enable=false",
        f"--output_dir={train_dir}",
    ]
    evaluate = [
        executable("lerobot-eval"),
        f"--policy.path={train_dir}/checkpoints/last/pretrained_model",
        "--env.type=aloha_3d",
        f"--env.task={recording['task']}",
        "--env.control=joint",
        f"--env.image_height={h}",
        f"--env.image_width={w}",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--policy.device=cpu",
        f"--output_dir={eval_dir}",
    ]
    out = {"task": recording["task"], "repo_id": recording["repo_id"], "commands": []}
    for name, cmd, folder in (("train", train, train_dir), ("eval", evaluate, eval_dir)):
        if folder.exists():
            import shutil

            shutil.rmtree(folder)
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        out[f"{name}_returncode"], out[f"{name}_wall_s"] = proc.returncode, time.perf_counter() - start
        out["commands"].append(shlex.join(cmd))
        if proc.returncode != 0:
            out[f"{name}_error"] = proc.stderr[-3000:]
            return out
    overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]
    out["eval_episodes"], out["eval_success_rate"] = overall["n_episodes"], overall["pc_success"] / 100
    return out


def readme_section(result: dict) -> str:
    lines = [
        f"Measured {result['date']} on {machine_label(result['machine'])}, commit `{result['commit'][:10]}`, "
        f"with `{result['command']}` (JSON: `docs/results/aloha_data_stack.json`).",
        "",
        "| task | aloha_3d step (ms) | stock `aloha` step (ms) | speedup | expert acceptance ee "
        "| expert acceptance joint |",
        "|---|---|---|---|---|---|",
    ]
    acc = {(a["task"], a["control"]): a for a in result.get("expert_acceptance", [])}
    for s in result.get("step_time", []):
        cells = [
            f"{acc[(s['task'], c)]['accepted']}/{acc[(s['task'], c)]['num_seeds']}"
            if (s["task"], c) in acc
            else "-"
            for c in CONTROLS
        ]
        lines.append(
            f"| {s['task']} | {s['aloha_3d']['step_ms']:.1f} | {s['stock_aloha_step_ms']:.1f} | "
            f"{s['speedup']:.1f}x | {cells[0]} | {cells[1]} |"
        )
    lines += [
        "",
        "Step time: one `aloha_3d` step with one 240x320 top camera (RGB + depth rendered at that size, no "
        "shadows or reflections, plus the 1024-point cloud) against one step of LeRobot's stock `aloha` env "
        "(its default 480x640 top RGB), same process, same task and seed, holding the start pose. The "
        "experts replay in `joint` the joint targets of their `ee` rollout from the same seed.",
        "",
        "| dataset | control | episodes | frames | recording (frames/s) | flow labels within 2 mm "
        "| `LeRobotDataset` load |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result.get("recording", []):
        flow = (
            f"{100 * r['flow_within_2mm']:.1f}% of {r['flow_points_checked']}"
            if r["flow_within_2mm"] is not None
            else "-"
        )
        lines.append(
            f"| `{r['repo_id']}` | {r['control']} | {r['episodes']} | {r['frames']} | "
            f"{r['frames_per_s']:.1f} ({r['num_workers']} workers, "
            f"load {r['load_average_at_start']:.1f}) | "
            f"{flow} | ok, action dim {r['action_dim']} |"
        )
    lines += [
        "",
        "Datasets: 120x160 top camera (the `cpu-aloha-*` protocols' resolution), recorded by "
        "`flowpolicies-bench` into `outputs/bench/datasets/` so benchmark runs reuse them; the load column "
        "is LeRobot's own `LeRobotDataset(repo_id, root)` reading every feature of a middle frame. Recording "
        "throughput was measured while other jobs shared the 2 cores (load average given).",
    ]
    for c in result.get("lerobot_check", []):
        ok = c.get("train_returncode") == 0 and c.get("eval_returncode") == 0
        lines += [
            "",
            f"LeRobot's own tools on `{c['repo_id']}` ({'passed' if ok else 'FAILED'}): "
            f"built-in ACT trained 2 steps ({c.get('train_wall_s', 0):.0f} s), then "
            f"`lerobot-eval --env.type=aloha_3d` ran {c.get('eval_episodes', 0)} full episode from "
            f"that checkpoint ({c.get('eval_wall_s', 0):.0f} s; success is not the point of 2 steps):",
            "",
            "```bash",
            *[cmd.replace(str(REPO_ROOT) + "/", "") for cmd in c["commands"]],
            "```",
        ]
    return "\n".join(lines)


def main(argv=None):
    """Runs every stage (reusing recorded datasets); ``--readme_only`` re-renders from the saved JSON."""
    from lerobot_flowpolicies.studies.aloha_expert_acceptance import acceptance
    from lerobot_flowpolicies.studies.data_stack import start_stack_run, update_readme

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--controls", default=",".join(CONTROLS))
    p.add_argument("--acceptance_seeds", type=int, default=100)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--flow_episodes", type=int, default=1)
    p.add_argument("--results", default=str(REPO_ROOT / "docs/results/aloha_data_stack.json"))
    p.add_argument("--out_dir", default=str(REPO_ROOT / "outputs" / "aloha_data_stack"))
    p.add_argument("--fresh", action="store_true", help="measure every stage again instead of resuming")
    p.add_argument("--redo", default="", help="comma-separated stages to measure again, e.g. step_time")
    p.add_argument("--readme_only", action="store_true")
    args, result = start_stack_run(
        p,
        argv,
        readme_section,
        "aloha-data",
        "aloha_data_stack",
        "lerobot_flowpolicies.studies.aloha_data_stack",
    )
    if result is None:
        return
    results = Path(args.results)
    tasks = result["tasks"]
    controls = [c for c in args.controls.split(",") if c]
    previous = json.loads(results.read_text()) if results.exists() and not args.fresh else {}
    # Stage-level resume: rows measured by an earlier (interrupted) run are kept, not measured again.
    redo = {s for s in args.redo.split(",") if s}
    for stage in ("step_time", "expert_acceptance", "recording", "lerobot_check"):
        result[stage] = [] if stage in redo else list(previous.get(stage, []))

    def have(stage: str, **match) -> bool:
        return any(all(r.get(k) == v for k, v in match.items()) for r in result[stage])

    def save():
        results.parent.mkdir(parents=True, exist_ok=True)
        results.write_text(json.dumps(result, indent=2, default=str))
        update_readme(readme_section(result), name="aloha-data")

    for task in tasks:
        if not have("step_time", task=task):
            result["step_time"].append(step_time(task, args.steps))
        for control in controls:
            if not have("expert_acceptance", task=task, control=control):
                result["expert_acceptance"].append(acceptance(task, control, range(args.acceptance_seeds)))
        save()
    for task in tasks:
        for control in controls:
            if not have("recording", task=task, control=control):
                result["recording"].append(record_dataset(task, control, args.workers, args.flow_episodes))
                save()
    joint = [r for r in result["recording"] if r["control"] == "joint" and r["task"] == tasks[0]]
    if joint and not have("lerobot_check", task=tasks[0]):
        result["lerobot_check"].append(lerobot_check(joint[0], Path(args.out_dir)))
        save()
    print(readme_section(result))


if __name__ == "__main__":
    main()
