"""Acceptance rate of the scripted ALOHA experts: the share of seeds whose scripted episode succeeds.

Physics only (no rendering), so it is cheap:

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python -m lerobot_flowpolicies.studies.aloha_expert_acceptance \
        --num_seeds=100 --tasks AlohaTransferCube-v0 AlohaInsertion-v0 --controls ee joint

``ee``: the expert drives the mocaps directly. ``joint``: the expert replays, in the joint env,
the joint targets recorded from its ee rollout with the same seed (what ``flowpolicies-record
--env.control=joint`` keeps). Prints one JSON line per (task, control) with the failing seeds.
"""

from __future__ import annotations

import argparse
import json
import time


def acceptance(
    task: str, control: str, seeds: range, episode_length: int = 400, variant: str | None = None
) -> dict:
    from lerobot_flowpolicies.data.experts import make_expert
    from lerobot_flowpolicies.envs.configs import Aloha3DEnvConfig

    cfg = Aloha3DEnvConfig(
        task=task, control=control, image_height=8, image_width=8, episode_length=episode_length
    )
    env = cfg.make_single_env()
    expert = make_expert(cfg, variant)
    failed, steps = [], []
    start = time.perf_counter()
    for seed in seeds:
        env.reset_physics(seed)  # same state as env.reset(seed=seed), without rendering
        expert.reset(env, seed)
        success = False
        for t in range(episode_length):
            if env.step_physics(expert.act(env, None)) == 4:
                success = True
                steps.append(t + 1)
                break
        if not success:
            failed.append(seed)
    n = len(seeds)
    return {
        "task": task,
        "control": control,
        "variant": expert.variant,
        "num_seeds": n,
        "accepted": n - len(failed),
        "acceptance_rate": (n - len(failed)) / n,
        "failed_seeds": failed,
        "mean_steps_to_success": sum(steps) / max(len(steps), 1),
        "seconds": round(time.perf_counter() - start, 1),
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num_seeds", type=int, default=100)
    p.add_argument("--first_seed", type=int, default=0)
    p.add_argument("--tasks", nargs="+", default=["AlohaTransferCube-v0", "AlohaInsertion-v0"])
    p.add_argument("--controls", nargs="+", default=["ee", "joint"])
    p.add_argument("--episode_length", type=int, default=400)
    p.add_argument(
        "--expert_variant", default=None, help="one of a task's alternative scripts (default: its default)"
    )
    args = p.parse_args(argv)
    seeds = range(args.first_seed, args.first_seed + args.num_seeds)
    for task in args.tasks:
        for control in args.controls:
            row = acceptance(task, control, seeds, args.episode_length, args.expert_variant)
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
