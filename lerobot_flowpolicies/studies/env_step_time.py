"""Side-by-side step time: ``aloha_3d`` (one 240x320 camera, RGB-D + point cloud) vs stock ``aloha``.

Both envs run in the same process, on the same task, from the same seed, holding the start pose,
so the ratio is comparable even on a noisy shared machine (absolute times are not):

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python -m lerobot_flowpolicies.studies.env_step_time --steps=50

The ``aloha_3d`` step is broken down into physics, rendering (RGB + depth of the emitted camera)
and point-cloud construction (unprojection, crop, farthest-point sampling) to show where time goes.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lerobot_flowpolicies.bench.machine import machine_info
from lerobot_flowpolicies.studies.entry import prepare_process, print_report


def _time(fn, n: int) -> float:
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - start) / n * 1000.0


def step_ms(env, actions, warmup: int = 1) -> float:
    """Mean wall ms of ``env.step`` over ``actions``, after ``warmup`` steps with the first one (GL
    contexts, first render, compiled kernels)."""
    for _ in range(warmup):
        env.step(actions[0])
    start = time.perf_counter()
    for a in actions:
        env.step(a)
    return (time.perf_counter() - start) / len(actions) * 1000.0


def stock_env(env_type: str, task: str):
    """LeRobot's stock env that our ``env_type`` extends, reset with seed 0: the reference of every ratio."""
    if env_type == "metaworld_3d":
        from lerobot.envs.metaworld import MetaworldEnv

        env = MetaworldEnv(task=task, obs_type="pixels_agent_pos")
    else:
        import gym_aloha  # noqa: F401  (registers gym_aloha/*)
        import gymnasium as gym
        from lerobot.envs.configs import AlohaEnv

        env = gym.make(f"gym_aloha/{task}", disable_env_checker=True, **AlohaEnv(task=task).gym_kwargs)
    env.reset(seed=0)
    return env


def start_pose(env) -> np.ndarray:
    """The joint targets that hold an ALOHA env at its seed-0 start pose (the action of every timed step)."""
    obs, _ = env.reset(seed=0)
    return obs["agent_pos"].astype(np.float32)


def stock_aloha_step_ms(task: str, steps: int, warmup: int) -> float:
    env = stock_env("aloha_3d", task)
    return step_ms(env, [start_pose(env)] * steps, warmup)


def aloha_3d_step_ms(
    task: str, steps: int, warmup: int, height: int, width: int, num_points: int, camera: str
) -> dict:
    from lerobot_flowpolicies.envs.configs import Aloha3DEnvConfig
    from lerobot_flowpolicies.spatial.geometry import point_cloud_numpy

    cfg = Aloha3DEnvConfig(
        task=task, cameras=[camera], image_height=height, image_width=width, num_points=num_points
    )
    env = cfg.make_single_env()
    hold = start_pose(env)
    full = step_ms(env, [hold] * steps, warmup)
    physics = _time(lambda: env.step_physics(hold), steps)
    render = _time(lambda: env.rig.render(env.data), steps)
    frame = env.rig.render(env.data)[camera]
    cloud = _time(
        lambda: point_cloud_numpy(
            [frame.depth],
            [frame.intrinsics],
            [frame.extrinsics],
            num_points,
            colors=[frame.rgb / 255.0],
            bounds_min=env.bounds[0],
            bounds_max=env.bounds[1],
            zfar=env.rig.zfar,
        ),
        max(steps // 5, 3),
    )
    return {"step_ms": full, "physics_ms": physics, "render_rgb_depth_ms": render, "point_cloud_ms": cloud}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="AlohaTransferCube-v0")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--num_points", type=int, default=1024)
    p.add_argument("--camera", default="top")
    args = p.parse_args(argv)
    prepare_process(1)
    ours = aloha_3d_step_ms(
        args.task, args.steps, args.warmup, args.height, args.width, args.num_points, args.camera
    )
    stock = stock_aloha_step_ms(args.task, args.steps, args.warmup)
    out = {
        "task": args.task,
        "camera": args.camera,
        "image": [args.height, args.width],
        "num_points": args.num_points,
        "stock_aloha_step_ms": stock,
        "aloha_3d": ours,
        "speedup_full_step": stock / ours["step_ms"],
        # RGB-D + calibration only (what a policy building its cloud from depth needs)
        "speedup_physics_and_render": stock / (ours["physics_ms"] + ours["render_rgb_depth_ms"]),
        "machine": machine_info(),
    }
    print_report(out)


if __name__ == "__main__":
    main()
