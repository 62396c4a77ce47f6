"""Where a 3D env step's time goes, and the step before vs after the speed work (docs/speed.md).

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python -m lerobot_flowpolicies.studies.env_profile \\
        --task=button-press-v3 --steps=40

"before" is the same env with the pre-speed-work code paths switched back on: depth and segmentation
rendered in the multisampled RGB context (``CameraRig.plain_depth_context=False``) and farthest point
sampling through the numpy loop (``geometry.numpy_fps_loop``); tests/envs/test_env_speed_equivalence.py
shows both emit the same bytes. The two envs (and LeRobot's stock env with ``--stock``) are stepped
interleaved, in the same process, with the same actions, so their ratio holds on a loaded machine
where absolute times do not. Prints one JSON object; ``--out`` also writes it (never a committed
results file: the data-stack table is `studies/data_stack.py`'s).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time

import numpy as np

from lerobot_flowpolicies.bench.machine import machine_info
from lerobot_flowpolicies.studies.entry import prepare_process, print_report, study_command
from lerobot_flowpolicies.studies.env_step_time import start_pose, stock_env


def make_env(env_type: str, task: str, reference: bool, segmentation: bool = False):
    """A ready 3D env; ``reference`` switches it to the pre-speed-work render path."""
    from lerobot_flowpolicies.envs.configs import Aloha3DEnvConfig, MetaWorld3DEnvConfig

    cfg = MetaWorld3DEnvConfig(task=task) if env_type == "metaworld_3d" else Aloha3DEnvConfig(task=task)
    env = cfg.make_single_env(segmentation=segmentation)
    env.reset(seed=0)
    env.rig.plain_depth_context = not reference
    env.rig._depth_renderer = None  # rebuilt on the next depth pass with the chosen setting
    return env


def _fps_mode(reference: bool):
    from lerobot_flowpolicies.spatial import geometry

    return geometry.numpy_fps_loop() if reference else contextlib.nullcontext()


def _actions(env, steps: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    if env.action_space.shape[0] == 4:  # Meta-World deltas
        return rng.uniform(-1, 1, size=(steps, 4)).astype(np.float32)
    hold = start_pose(env)  # ALOHA: hold the start pose
    return np.repeat(np.clip(hold, low, high)[None], steps, axis=0)


def breakdown(env, actions: np.ndarray, reference: bool) -> dict:
    """Median milliseconds of each part of a step, measured on the states the actions reach."""
    import torch

    from lerobot_flowpolicies.spatial import geometry as g

    parts: dict[str, list[float]] = {}

    def timed(name, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        parts.setdefault(name, []).append(1e3 * (time.perf_counter() - t0))
        return out

    def to_t(arrays):
        return [torch.as_tensor(np.asarray(x, dtype=np.float32))[None] for x in arrays]

    def unproject(frames, rgb):
        pts, valid = [], []
        for fr, col in zip(frames, rgb, strict=True):
            p, v = g.depth_to_world_points(*to_t([fr.depth, fr.intrinsics, fr.extrinsics]), zfar=env.rig.zfar)
            pts.append(torch.cat([p, to_t([col.astype(np.float32) / 255.0])[0].flatten(-3, -2)], -1))
            valid.append(v)
        return torch.cat(pts, -2), torch.cat(valid, -1)

    def crop(pts, valid):
        return valid & g.crop_mask(pts[..., :3], env.bounds[0], env.bounds[1])

    def observe():
        return env._observe(*([env.last_raw_obs] if hasattr(env, "last_raw_obs") else []))

    cams = env.cameras
    with _fps_mode(reference):
        for a in actions:
            timed("physics", env.step_physics, a)
            color = timed("render_rgb", lambda: env.rig.render(env.data, rgb=True, depth=False))
            frames = timed("render_depth", lambda: env.rig.render(env.data, rgb=False, depth=True))
            rgb = [color[c].rgb for c in cams]
            pts, valid = timed("unproject", unproject, [frames[c] for c in cams], rgb)
            valid = timed("crop", crop, pts, valid)
            parts.setdefault("points_after_crop", []).append(float(valid.sum()))
            idx, _ = timed("fps", g.farthest_point_sampling, pts, env.num_points, valid)
            timed("gather", g.gather_points, pts, idx)
            timed("observe_total", observe)
    return {k: round(statistics.median(v), 3) for k, v in parts.items()}


def interleaved_steps(envs: dict, actions: np.ndarray, reference: dict) -> dict:
    """Per-env mean ms of ``env.step`` over the same actions, envs alternating order each step."""
    times = {k: [] for k in envs}
    names = list(envs)
    for i, a in enumerate(actions):
        order = names[i % len(names) :] + names[: i % len(names)]
        for name in order:
            with _fps_mode(reference.get(name, False)):
                t0 = time.perf_counter()
                envs[name].step(a)
                times[name].append(1e3 * (time.perf_counter() - t0))
    return {
        k: {"mean_ms": round(statistics.fmean(v), 3), "median_ms": round(statistics.median(v), 3)}
        for k, v in times.items()
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="metaworld_3d", choices=["metaworld_3d", "aloha_3d"])
    p.add_argument("--task", default="button-press-v3")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument(
        "--stock", action="store_true", help="also step LeRobot's stock env (the data-stack ratio)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    prepare_process(1)
    envs = {
        "after": make_env(args.env, args.task, reference=False),
        "before": make_env(args.env, args.task, reference=True),
    }
    if args.stock:
        envs["stock"] = stock_env(args.env, args.task)
    actions = _actions(envs["after"], args.steps, args.seed)
    for name, env in envs.items():  # warm-up: GL contexts, the FPS kernel's compile or cache load
        with _fps_mode(name == "before"):
            env.step(actions[0])
    steps = interleaved_steps(envs, actions, reference={"before": True})
    out = {
        "env": args.env,
        "task": args.task,
        "steps": args.steps,
        "step": steps,
        "speedup_after_over_before": round(steps["before"]["mean_ms"] / steps["after"]["mean_ms"], 3),
        "breakdown_after": breakdown(make_env(args.env, args.task, False), actions, reference=False),
        "breakdown_before": breakdown(make_env(args.env, args.task, True), actions, reference=True),
        "machine": machine_info(),
        "load_average": os.getloadavg(),
        "command": study_command("lerobot_flowpolicies.studies.env_profile", argv),
    }
    if args.stock:
        out["stock_over_after"] = round(steps["stock"]["mean_ms"] / steps["after"]["mean_ms"], 3)
        out["stock_over_before"] = round(steps["stock"]["mean_ms"] / steps["before"]["mean_ms"], 3)
    print_report(out, args.out)


if __name__ == "__main__":
    main()
