"""`flowpolicies-bench quickstart`: one easy Meta-World task end to end on a CPU, as a result row like any other.

Records scripted demos, trains a preset for a fixed number of steps, evaluates it on unseen seeds and
writes the row (``preset`` = ``quickstart``) through the harness, so the README's figures are generated
from it like from every other result. A fixed step count, not a wall-clock budget: a budget planned
from the first steps overruns when later steps get slower (a loaded machine, a preset whose step cost
changes during training), and the success rate would then depend on how busy the machine was.
"""

from __future__ import annotations

import shlex
import shutil
import time
from pathlib import Path

from lerobot_flowpolicies.bench.configs import QuickstartConfig, RunConfig
from lerobot_flowpolicies.bench.machine import IN_CHECKOUT, REPO_ROOT, repo_relative
from lerobot_flowpolicies.bench.results import write_result

PROTOCOL = "quickstart"


def run_config(q: QuickstartConfig) -> RunConfig:
    """The protocol the quickstart stands for (no calibration, no watchdog: a fixed step count)."""
    from lerobot_flowpolicies.bench.presets import resolve_preset

    out = Path(q.output_dir).resolve()
    label = resolve_preset(q.policy).label
    return RunConfig(
        name=PROTOCOL,
        policies=[q.policy],
        env=q.env,
        tasks=[q.task],
        n_demos=q.n_demos,
        train_steps=q.train_steps,
        train_wall_s=None,
        policy_train_steps={label: q.train_steps},
        batch_size=q.batch_size,
        log_freq=q.log_freq,
        n_eval_episodes=q.n_eval_episodes,
        eval_seed_start=q.eval_seed_start,
        device=q.device,
        num_threads=q.num_threads,
        work_dir=out,
        record_workers=q.record_workers,
        results_dir=results_dir(q),
        report=False,
    )


def results_dir(q: QuickstartConfig) -> Path:
    """docs/results in a checkout (the README's figures read it), else next to the outputs."""
    if q.results_dir is not None:
        return Path(q.results_dir)
    return REPO_ROOT / "docs" / "results" if IN_CHECKOUT else Path(q.output_dir).resolve() / "results"


def loss_curve(train_log: Path) -> list[tuple[int, float]]:
    """(step, loss) of every logged training step (the last line wins for a step logged twice by a resume)."""
    from lerobot_flowpolicies.bench.runner import parse_train_metrics

    points: dict[int, float] = {}
    text = train_log.read_text(errors="replace").replace("\r", "\n") if train_log.exists() else ""
    for line in text.splitlines():
        if "step:" in line and "loss:" in line:
            metrics = parse_train_metrics(line[line.find("step:") :])
            if "step" in metrics and "loss" in metrics:
                points[int(metrics["step"])] = metrics["loss"]
    return sorted(points.items())


def write_plot(curve: list[tuple[int, float]], successes: list[bool], path: Path, title: str) -> Path:
    """Training loss over steps and the success of each evaluation episode, side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_loss, ax_eval) = plt.subplots(1, 2, figsize=(10, 3.6))
    if curve:
        ax_loss.plot([s for s, _ in curve], [v for _, v in curve], marker=".", color="tab:blue")
    ax_loss.set_xlabel("training step")
    ax_loss.set_ylabel("training loss")
    ax_loss.set_title("training loss")
    ax_loss.grid(alpha=0.3)
    from matplotlib.patches import Patch

    ax_eval.bar(
        range(len(successes)),
        [1] * len(successes),
        color=["tab:green" if s else "tab:red" for s in successes],
    )
    ax_eval.set_ylim(0, 1.3)
    ax_eval.set_yticks([])
    ax_eval.set_xticks(range(len(successes)))
    ax_eval.set_xlabel("evaluation episode (unseen seed)")
    ax_eval.legend(
        handles=[Patch(color="tab:green", label="success"), Patch(color="tab:red", label="failure")],
        loc="upper center",
        ncol=2,
        frameon=False,
    )
    rate = sum(successes) / len(successes) if successes else float("nan")
    ax_eval.set_title(f"success per episode: {100 * rate:.0f}%")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def run_quickstart(q: QuickstartConfig, argv: list[str]) -> dict:
    from lerobot_flowpolicies.bench.runner import Bench, plan_runs

    cfg = run_config(q)
    bench = Bench(cfg)
    run = plan_runs(cfg)[0]
    run_dir = Path(cfg.work_dir) / "runs" / run.run_id(PROTOCOL)
    if q.force:
        shutil.rmtree(run_dir, ignore_errors=True)
        name = bench.dataset_name(run.env, run.task)
        for stale in (Path(cfg.work_dir) / "datasets").glob(f"{name}*"):
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
    reused = (run_dir / "eval" / "eval_info.json").exists()
    if reused:
        # nothing runs, so this call's wall time says nothing: keep the results folder as it is
        bench.results_dir = Path(cfg.work_dir) / "results"
    print(
        f"quickstart: {q.n_demos} scripted demos of {q.task} -> train {q.policy} ({q.train_steps} steps, "
        f"batch {bench.batch_size_for(run)}) -> evaluate {q.n_eval_episodes} episodes (seeds "
        f"{q.eval_seed_start}..{q.eval_seed_start + q.n_eval_episodes - 1})"
    )
    t0 = time.monotonic()
    row = bench.run_one(run)
    wall = time.monotonic() - t0
    successes = [bool(s) for s in row.get("episode_successes") or []]
    plot = write_plot(
        loss_curve(run_dir / "train.log"),
        successes,
        Path(cfg.work_dir) / "quickstart.png",
        f"{run.preset.label} on {run.task}, {row['train_steps']} steps",
    )
    videos = sorted((run_dir / "eval").glob("videos/**/*.mp4"))
    row["quickstart"] = {
        "command": shlex.join(["flowpolicies-bench", "quickstart", *argv]),
        "wall_s": round(wall, 2),
        "reused": reused,
        "plot": repo_relative(plot),
    }
    result = bench.result_path(run)
    write_result(row, result)
    print(
        f"\nsuccess rate: {100 * row['success_rate']:.0f}% over {row['n_eval_episodes']} unseen-seed episodes "
        f"({row['train_steps']} training steps in {row['train_wall_s']:.0f} s)"
    )
    if videos:
        print(f"eval video: {videos[0]}")
    print(f"plot: {plot}")
    print(f"result: {result}")
    if reused:
        print(f"(reused the finished run in {run_dir}; --force=true records, trains and evaluates again)")
    else:
        print(f"total wall time: {wall / 60:.1f} min")
    return row
