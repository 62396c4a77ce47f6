"""Where a policy's chunk and training step spend their time (docs/speed.md), ours against diffusion.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python -m lerobot_flowpolicies.studies.model_profile \\
        --policies=diffusion_cpu,3dfa_cpu,3dfdp_cpu,h3dp_cpu_sample --work_dir=outputs/speed

Per policy, on the same observations and dataset as ``flowpolicies-bench latency`` (it reuses its set-up):

- chunk: wall ms of one ``predict``-after-``reset`` ``select_action``; ms inside each submodule (forward
  hooks, nested names, with call counts: a denoiser called 10 times is 10 denoising passes); the share
  of the wall time spent inside ATen ops (torch.profiler's self CPU time) and the rest, Python and
  framework overhead; the heaviest ops; FLOPs and the fraction of the measured fp32 matmul peak.
- training step at ``--train_batch_size``: data loading, preprocessor, forward, backward, optimizer.

Not a latency table: nothing is written under docs/results/ (``--out`` writes the JSON elsewhere).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections import defaultdict
from pathlib import Path

from lerobot_flowpolicies.studies.entry import prepare_process, print_report, study_command


def module_times(policy, fn, max_depth: int = 3, repeats: int = 2) -> dict[str, dict]:
    """Mean ms and calls per chunk of every submodule down to ``max_depth`` dots, by forward hooks."""
    import torch

    spent: dict[str, float] = defaultdict(float)
    calls: dict[str, int] = defaultdict(int)
    starts: dict[str, list[float]] = defaultdict(list)
    handles = []
    for name, module in policy.named_modules():
        if not name or name.count(".") >= max_depth:
            continue

        def pre(_m, _args, name=name):
            starts[name].append(time.perf_counter())

        def post(_m, _args, _out, name=name):
            spent[name] += time.perf_counter() - starts[name].pop()
            calls[name] += 1

        handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
    try:
        with torch.inference_mode():
            for _ in range(repeats):
                fn()
    finally:
        for h in handles:
            h.remove()
    return {k: {"ms": round(1e3 * v / repeats, 3), "calls": calls[k] // repeats} for k, v in spent.items()}


def op_profile(fn, top: int = 8) -> dict:
    """Share of wall time inside ATen ops (self CPU) and the heaviest ops, by torch.profiler."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    with torch.inference_mode(), profile(activities=[ProfilerActivity.CPU], acc_events=True) as prof:
        t0 = time.perf_counter()
        fn()
        wall = time.perf_counter() - t0
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    inside = sum(e.self_cpu_time_total for e in events) / 1e6
    heaviest = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)[:top]
    return {
        "wall_ms_profiled": round(1e3 * wall, 2),
        "aten_self_ms": round(1e3 * inside, 2),
        "outside_aten_fraction": round(max(0.0, 1 - inside / wall), 3),
        "top_ops": [
            {"op": e.key, "self_ms": round(e.self_cpu_time_total / 1e3, 2), "calls": e.count}
            for e in heaviest
        ],
    }


def train_step_parts(p, cfg, steps: int) -> dict:
    """Median ms per part of a training step at ``cfg.train_batch_size`` (num_workers=0, as latency)."""
    import torch
    from lerobot.datasets import LeRobotDataset, resolve_delta_timestamps

    from lerobot_flowpolicies.bench import latency as lat

    ds = LeRobotDataset(
        p.meta.repo_id, root=p.meta.root, delta_timestamps=resolve_delta_timestamps(p.pcfg, p.meta)
    )
    loader = iter(
        torch.utils.data.DataLoader(ds, batch_size=cfg.train_batch_size, shuffle=True, num_workers=0)
    )
    optimizer = p.pcfg.get_optimizer_preset().build(p.policy.get_optim_params())
    p.policy.train()
    parts: dict[str, list[float]] = defaultdict(list)
    try:
        for i in range(steps + 1):
            t0 = time.perf_counter()
            batch = next(loader)
            t1 = time.perf_counter()
            batch = p.pre(lat.images_as_float(batch, p.meta.camera_keys))
            t2 = time.perf_counter()
            loss, _ = p.policy.forward(batch)
            t3 = time.perf_counter()
            loss.backward()
            t4 = time.perf_counter()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            if hasattr(p.policy, "update"):
                p.policy.update()
            t5 = time.perf_counter()
            if i:  # the first step is the warm-up
                for name, a, b in (
                    ("data_loading", t0, t1),
                    ("preprocessor", t1, t2),
                    ("forward", t2, t3),
                    ("backward", t3, t4),
                    ("optimizer", t4, t5),
                    ("total", t0, t5),
                ):
                    parts[name].append(1e3 * (b - a))
    finally:
        p.policy.eval()
    out = {k: round(statistics.median(v), 2) for k, v in parts.items()}
    out["samples_per_s"] = round(cfg.train_batch_size / (out["total"] / 1e3), 2)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policies", default="diffusion_cpu,3dfa_cpu,3dfdp_cpu,h3dp_cpu_sample")
    p.add_argument("--task", default="reach-v3")
    p.add_argument("--n_demos", type=int, default=2)
    p.add_argument("--work_dir", default="outputs/speed")
    p.add_argument("--train_batch_size", type=int, default=32)
    p.add_argument("--train_steps", type=int, default=3)
    p.add_argument("--chunks", type=int, default=3)
    p.add_argument("--num_threads", type=int, default=1)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    prepare_process(args.num_threads)
    import torch
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_flowpolicies.bench import latency as lat
    from lerobot_flowpolicies.bench.configs import LatencyConfig
    from lerobot_flowpolicies.bench.machine import machine_info
    from lerobot_flowpolicies.bench.presets import resolve_preset

    specs = [s for s in args.policies.split(",") if s]
    cfg = LatencyConfig(
        policies=specs,
        task=args.task,
        n_demos=args.n_demos,
        work_dir=Path(args.work_dir),
        train_batch_size=args.train_batch_size,
        num_threads=args.num_threads,
    )
    bench, ds = lat.ensure_latency_dataset(cfg)
    env_cfg = lat.make_env_config(cfg.env, cfg.task, cfg.env_args)
    frames = lat.collect_observations(env_cfg, 1, n_frames=4, seed=0)
    peak = lat.matmul_peak_gflops()
    result = {
        "task": args.task,
        "num_threads": torch.get_num_threads(),
        "matmul_peak_gflop_per_s": round(peak, 2),
        "cpu_bf16": lat.cpu_bf16_support(),
        "machine": machine_info(),
        "load_average": os.getloadavg(),
        "command": study_command("lerobot_flowpolicies.studies.model_profile", argv),
        "policies": {},
    }
    for spec in specs:
        preset = resolve_preset(spec)
        view, _ = bench.training_view(ds, preset)
        meta = LeRobotDatasetMetadata(view.repo_id, root=view.root)
        prep = lat.prepare_policy(preset, meta, frames, "cpu", [1], cfg)
        obs = prep.processed[1]

        def chunk(prep=prep, obs=obs):
            prep.policy.reset()
            prep.policy.select_action(dict(obs[0]))

        with torch.inference_mode():
            chunk()  # warm-up
            walls = []
            for _ in range(args.chunks):
                t0 = time.perf_counter()
                chunk()
                walls.append(1e3 * (time.perf_counter() - t0))
        chunk_ms = statistics.median(walls)
        flops = lat.chunk_flops(prep, 1, "cpu")
        mods = module_times(prep.policy, chunk)
        heavy = {
            k: v for k, v in sorted(mods.items(), key=lambda kv: -kv[1]["ms"]) if v["ms"] >= 0.02 * chunk_ms
        }
        entry = {
            "chunk_ms": round(chunk_ms, 2),
            "chunk_ms_all": [round(w, 2) for w in walls],
            "flops_per_chunk": flops,
            "chunk_fraction_of_peak": lat.fraction_of_peak(flops, chunk_ms / 1e3, peak),
            "chunk_modules": heavy,
            "chunk_ops": op_profile(chunk),
            "params": prep.params,
        }
        if args.train_steps > 0:
            entry["train_step"] = train_step_parts(prep, cfg, args.train_steps)
            flops_cfg = LatencyConfig(train_batch_size=args.train_batch_size)
            loop = lat.TrainingLoop(prep.policy, prep.pcfg, prep.pre, prep.meta, "cpu", flops_cfg)
            loop.step(loop.next_batch())  # warm-up, as before the count
            flops_sample = loop.flops_per_sample()
            entry["train_flops_per_sample"] = round(flops_sample)
            entry["train_fraction_of_peak"] = lat.fraction_of_peak(
                flops_sample, 1 / entry["train_step"]["samples_per_s"], peak
            )
        result["policies"][spec] = entry
        print(
            f"model_profile: {spec}: chunk {chunk_ms:.1f} ms, {flops / 1e9:.2f} GFLOP, "
            f"train {entry.get('train_step', {}).get('samples_per_s')} samples/s",
            flush=True,
        )
        del prep
    print_report(result, args.out)


if __name__ == "__main__":
    main()
