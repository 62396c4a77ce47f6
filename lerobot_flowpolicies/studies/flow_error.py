"""`flowpolicies-bench flow-error`: how well a trained 3dfdp predicts the scene flow it plans with.

The success table says whether the policy works; this says whether its flow branch learned anything:
the mean end-point error of the predicted per-step query-point displacements on episodes it never saw,
next to the error of predicting no motion. One JSON per run under ``docs/results/flow/``.
"""

from __future__ import annotations

import datetime as dt
import shlex
from pathlib import Path

from lerobot_flowpolicies.bench.configs import FlowErrorConfig
from lerobot_flowpolicies.bench.machine import git_commit, machine_info, repo_relative
from lerobot_flowpolicies.bench.results import safe_name, write_result
from lerobot_flowpolicies.bench.runner import Bench, BenchError, RunSpec, plan_runs

FLOW_ERROR_DIR = "flow"


def flow_error_path(cfg: FlowErrorConfig, run: RunSpec) -> Path:
    return Path(cfg.results_dir) / FLOW_ERROR_DIR / f"flow_error__{safe_name(run.run_id(cfg.name))}.json"


def measure(cfg: FlowErrorConfig, run: RunSpec, argv: list[str]) -> dict:
    from lerobot_flowpolicies.tools.flow_eval import flow_endpoint_error

    bench = Bench(cfg)
    run_id = run.run_id(cfg.name)
    training = bench.finished_training(run)
    trained_by = bench.result_path(run)
    if training is None:
        raise BenchError(
            f"{run_id}: no finished training under {bench.train_run_dir(run)} (train_done.json or its "
            f"checkpoint missing); train it first with `flowpolicies-bench run "
            f"--config_path=configs/protocols/{cfg.name}.json --policies='[{run.preset.label}]' "
            f"--tasks='[{run.task}]' --seeds='[{run.seed}]'`"
        )
    demos = bench.ensure_dataset(run.env, run.task)
    # held-out episodes: recorded and cached like the demos, from seeds of their own
    heldout = bench.ensure_dataset(
        run.env, run.task, n_demos=cfg.heldout_episodes, seed_start=cfg.heldout_seed_start
    )
    clash = sorted(demos.tried_seeds & heldout.tried_seeds)
    if clash:
        raise BenchError(
            f"held-out seeds {clash[:5]} were also tried for the demos of {demos.root}: "
            "raise --heldout_seed_start"
        )
    result = flow_endpoint_error(
        training.checkpoint,
        heldout.root,
        heldout.repo_id,
        batch_size=cfg.flow_batch_size,
        seed=run.seed,
        device=cfg.device,
        plan_sources=cfg.plan_sources,
    )
    return {
        "kind": "flow_error",
        "policy": run.preset.policy_type,
        "variant": run.preset.variant,
        "config": run.preset.config,
        "policy_label": run.preset.label,
        "trained_by": repo_relative(trained_by),
        "run_id": run_id,
        "env": run.env,
        "task": run.task,
        "preset": cfg.name,
        "seed": run.seed,
        "heldout_seeds": heldout.recording.get("episode_seeds"),
        "dataset": heldout.repo_id,
        **{
            k: result[k]
            for k in (
                "frames",
                "valid_entries",
                "flow_epe_mm",
                "zero_flow_epe_mm",
                "num_inference_steps",
                "action_l1_by_plan",
            )
            if k in result
        },
        "train_steps": training.steps,
        "commands": [c for c in (heldout.record_command,) if c]
        + [shlex.join(["flowpolicies-bench", "flow-error", *argv])],
        "commit": git_commit(),
        "machine": machine_info(),
        "created": dt.datetime.now().astimezone().isoformat(timespec="seconds"),
    }


def run_flow_errors(cfg: FlowErrorConfig, argv: list[str]) -> list[dict]:
    import torch

    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    rows = []
    for run in plan_runs(cfg):
        label = run.preset.label
        if run.preset.policy_type != "3dfdp" or run.preset.policy_overrides.get("use_flow") is False:
            print(f"{label}: predicts no flow, skipped")
            continue
        row = measure(cfg, run, argv)
        write_result(row, flow_error_path(cfg, run))
        print(
            f"{label} / {run.task}: flow EPE {row['flow_epe_mm']:.2f} mm "
            f"(zero flow {row['zero_flow_epe_mm']:.2f} mm) "
            f"over {row['frames']} held-out frames -> {flow_error_path(cfg, run)}"
        )
        rows.append(row)
    return rows
