"""Measures the Meta-World data stack (docs/data-stack.md): step time vs LeRobot's stock env, expert
acceptance, recording throughput and scene-flow label accuracy. Writes `docs/results/data_stack.json` and the
section of docs/data-stack.md between `<!-- data:start -->` and `<!-- data:end -->`.

    python -m lerobot_flowpolicies.studies.data_stack --out_dir=outputs/data_stack

Both envs are stepped in the same process with the same actions and seed, so the ratio holds on
a noisy shared machine even where absolute times do not.
"""

from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path

import numpy as np

from lerobot_flowpolicies.bench.machine import (
    REPO_ROOT,
    git_commit,
    machine_info,
    machine_label,
    package_versions,
)
from lerobot_flowpolicies.studies.entry import prepare_process, study_command
from lerobot_flowpolicies.studies.env_step_time import step_ms, stock_env

DEFAULT_TASKS = ("button-press-v3", "drawer-open-v3", "faucet-open-v3", "pick-place-v3")


def step_time_ratio(task: str, steps: int) -> dict:
    from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(steps, 4)).astype(np.float32)
    stock = stock_env("metaworld_3d", task)
    ours = MetaWorld3DEnvConfig(task=task).make_single_env()
    ours.reset(seed=0)
    times = {"stock_metaworld": step_ms(stock, actions), "metaworld_3d": step_ms(ours, actions)}
    return {
        "task": task,
        "steps": steps,
        "stock_metaworld_step_ms": times["stock_metaworld"],
        "metaworld_3d_step_ms": times["metaworld_3d"],
        "ratio_ours_over_stock": times["metaworld_3d"] / times["stock_metaworld"],
        "stock_emits": "480x480 RGB corner2",
        "ours_emits": "128x128 RGB + depth + calibration + 1024-point cloud",
    }


def expert_acceptance(task: str, seeds: int) -> dict:
    from lerobot_flowpolicies.data.experts_metaworld import MetaWorldExpert
    from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig

    env = MetaWorld3DEnvConfig(task=task).make_single_env()
    expert = MetaWorldExpert(task)
    ok = 0
    for seed in range(seeds):
        env.reset_physics(seed)
        for _ in range(env._max_episode_steps):
            _, _, success, truncated, _ = env.step_physics(expert.act(env, {}))
            if success or truncated:
                break
        ok += bool(success)
    return {"task": task, "seeds": seeds, "accepted": ok, "acceptance_rate": ok / seeds}


def record_and_check(task: str, root: Path, episodes: int, workers: int) -> dict:
    from lerobot_flowpolicies.data.record import DatasetOutputConfig, RecordConfig, record
    from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig

    repo_id = f"local/mw_{task.removesuffix('-v3').replace('-', '_')}"
    cfg = RecordConfig(
        env=MetaWorld3DEnvConfig(task=task),
        dataset=DatasetOutputConfig(repo_id=repo_id, root=str(root)),
        num_episodes=episodes,
        num_workers=workers,
        overwrite=True,
    )
    record(cfg)
    meta = json.loads((root / "meta/flowpolicies_recording.json").read_text())
    return {
        "task": task,
        "repo_id": repo_id,
        "root": str(root),
        "episodes": len(meta["episode_seeds"]),
        "frames": meta["frames"],
        "frames_per_s": meta["frames_per_s"],
        "num_workers": workers,
        "recorder_acceptance": meta["acceptance_rate"],
        **flow_label_accuracy(root, repo_id, min(3, episodes)),
    }


def flow_label_accuracy(root: Path, repo_id: str, episodes: int) -> dict:
    """The recorded scene-flow labels of the first ``episodes`` episodes against a fresh MuJoCo ray cast."""
    from lerobot_flowpolicies.data.flow_check import scene_flow_label_errors

    errors = np.concatenate([scene_flow_label_errors(root, repo_id, episode=e) for e in range(episodes)])
    return {
        "flow_points_checked": int(len(errors)),
        "flow_error_median_mm": float(np.median(errors) * 1000) if len(errors) else None,
        "flow_within_2mm": float((errors < 0.002).mean()) if len(errors) else None,
    }


def readme_section(result: dict) -> str:
    m = result["machine"]
    lines = [
        f"Measured {result['date']} on {machine_label(m)}, commit "
        f"`{result['commit'][:10]}`, with `{result['command']}`.",
        "",
        "| task | metaworld_3d step (ms) | stock `metaworld` step (ms) | ratio | expert acceptance "
        "| recording (frames/s) | flow labels within 2 mm | median flow error (µm) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    steps = {r["task"]: r for r in result["step_time"]}
    acc = {r["task"]: r for r in result["expert_acceptance"]}
    rec = {r["task"]: r for r in result["recording"]}
    for task in result["tasks"]:
        s, a, r = steps.get(task), acc.get(task), rec.get(task)
        lines.append(
            f"| {task} | {s['metaworld_3d_step_ms']:.1f} | {s['stock_metaworld_step_ms']:.1f} | "
            f"{s['ratio_ours_over_stock']:.2f} | {a['accepted']}/{a['seeds']} | "
            f"{r['frames_per_s']:.1f} ({r['num_workers']} workers) | "
            f"{100 * r['flow_within_2mm']:.1f}% of {r['flow_points_checked']} | "
            f"{1000 * r['flow_error_median_mm']:.2f} |"
            if s and a and r
            else f"| {task} | - | - | - | - | - | - | - |"
        )
    lines.append("")
    lines.append(
        "Step time: same process, same seed and actions, on a machine shared with other jobs (so the ratio, "
        "not the absolute time, is the figure); stock renders one 480x480 RGB image, ours 128x128 RGB + "
        "depth + the point cloud (unproject, crop, FPS to 1024). A point counts as wrong when the ray meets "
        "its body at another distance, which includes points hidden by another part of the same body at t+k. "
        "Flow accuracy: labelled future positions of points on moving bodies vs a fresh MuJoCo ray cast at "
        "t+4/8/16 (`lerobot_flowpolicies/data/flow_check.py`)."
    )
    return "\n".join(lines)


def update_readme(
    section: str, name: str = "data", readme: Path = REPO_ROOT / "docs" / "data-stack.md"
) -> bool:
    """Replace the ``<!-- name:start/end -->`` section of the data-stack page; False without the markers."""
    from lerobot_flowpolicies.bench.report import replace_section

    text, found = replace_section(readme.read_text(), name, section + "\n")
    if found:
        readme.write_text(text)
    return found


def start_stack_run(parser: argparse.ArgumentParser, argv, render, section: str, kind: str, module: str):
    """Shared prologue of the data-stack scripts: ``(args, result header)``, or ``(args, None)`` after
    ``--readme_only`` re-rendered the page section ``section`` from the saved JSON with ``render``."""
    args = parser.parse_args(argv)
    if args.readme_only:
        text = render(json.loads(Path(args.results).read_text()))
        update_readme(text, name=section)
        print(text)
        return args, None
    prepare_process(1)
    header = {
        "kind": kind,
        "date": datetime.date.today().isoformat(),
        "tasks": [t for t in args.tasks.split(",") if t],
        "commit": git_commit(),
        "machine": machine_info(),
        "packages": package_versions(),
        "command": study_command(module, argv),
    }
    return args, header


def main(argv=None):
    """Runs every measurement; ``--readme_only`` re-renders the page section from the saved JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default=",".join(DEFAULT_TASKS))
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--acceptance_seeds", type=int, default=100)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out_dir", default="outputs/data_stack")
    p.add_argument("--results", default=str(REPO_ROOT / "docs/results/data_stack.json"))
    p.add_argument("--readme_only", action="store_true")
    args, result = start_stack_run(
        p, argv, readme_section, "data", "data_stack", "lerobot_flowpolicies.studies.data_stack"
    )
    if result is None:
        return
    tasks = result["tasks"]
    result["step_time"] = [step_time_ratio(t, args.steps) for t in tasks]
    result["expert_acceptance"] = [expert_acceptance(t, args.acceptance_seeds) for t in tasks]
    result["recording"] = [
        record_and_check(t, Path(args.out_dir) / t, args.episodes, args.workers) for t in tasks
    ]
    Path(args.results).parent.mkdir(parents=True, exist_ok=True)
    Path(args.results).write_text(json.dumps(result, indent=2, default=str))
    section = readme_section(result)
    update_readme(section)
    print(section)


if __name__ == "__main__":
    main()
