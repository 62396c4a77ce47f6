"""What a training step costs with options that change a preset's numerics (docs/speed.md), interleaved.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python -m lerobot_flowpolicies.studies.train_options \\
        --variants='3dfa_cpu;3dfa_cpu@bf16;3dfa_cpu:attention_dropout=0;diffusion_cpu;diffusion_cpu@bf16'

A variant is ``preset[:field=value,...][@bf16]``: the preset's config with those fields set (values read
as JSON) and, with ``@bf16``, forward under CPU bf16 autocast. Each variant gets the same seed and its
own first batches of the latency dataset, preprocessed once, so data loading is left out; then the
variants take one optimizer step each in turn, ``--rounds`` times, so a load that drifts lands on all of
them alike. A probe for deciding which option is worth a preset: nothing is written under docs/results/.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_flowpolicies.studies.entry import prepare_process, print_report, study_command


@dataclass
class Variant:
    name: str
    preset: str
    fields: dict = field(default_factory=dict)
    autocast: str | None = None


def _top_level_split(text: str, sep: str = ",") -> list[str]:
    """Split at ``sep`` outside brackets, so a JSON list value keeps its commas."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == sep and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    return [*parts, text[start:]]


def parse_variant(text: str) -> Variant:
    """``3dfa_cpu:attention_dropout=0,dropout=0.05@bf16`` -> Variant."""
    spec, _, autocast = text.strip().partition("@")
    if autocast not in ("", "bf16"):
        raise ValueError(f"variant {text!r}: the only autocast suffix is '@bf16', found '@{autocast}'")
    preset, _, assignments = spec.partition(":")
    fields = {}
    for item in filter(None, _top_level_split(assignments)):
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"variant {text!r}: expected field=value after ':', found {item!r}")
        try:
            fields[key] = json.loads(value)
        except json.JSONDecodeError:
            fields[key] = value
    return Variant(text.strip(), preset, fields, autocast or None)


def prepared_variant(v: Variant, meta, batch_size: int, n_batches: int, seed: int):
    """(policy, optimizer, preprocessed batches) for one variant, built as lerobot-train would."""
    import torch
    from lerobot.datasets import LeRobotDataset, resolve_delta_timestamps
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_flowpolicies.bench import latency as lat
    from lerobot_flowpolicies.bench.presets import resolve_preset

    torch.manual_seed(seed)
    pcfg = lat.build_policy_config(resolve_preset(v.preset), meta.features, "cpu")
    for key, value in v.fields.items():
        if not hasattr(pcfg, key):
            raise ValueError(f"variant {v.name!r}: {type(pcfg).__name__} has no field {key!r}")
        setattr(pcfg, key, value)
    pcfg.__post_init__()  # the config's own checks on the changed fields
    policy = make_policy(pcfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(policy_cfg=pcfg, dataset_stats=meta.stats)
    ds = LeRobotDataset(meta.repo_id, root=meta.root, delta_timestamps=resolve_delta_timestamps(pcfg, meta))
    loader = torch.utils.data.DataLoader(
        ds, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(seed)
    )
    batches = []
    for batch in loader:
        batches.append(pre(lat.images_as_float(batch, meta.camera_keys)))
        if len(batches) == n_batches:
            break
    optimizer = pcfg.get_optimizer_preset().build(policy.get_optim_params())
    policy.train()
    return policy, optimizer, batches


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", default="3dfa_cpu;3dfa_cpu@bf16;3dfa_cpu:attention_dropout=0;diffusion_cpu")
    p.add_argument("--reference", default="diffusion_cpu", help="the variant the ratios are against")
    p.add_argument("--task", default="reach-v3")
    p.add_argument("--n_demos", type=int, default=2)
    p.add_argument("--work_dir", default="outputs/speed")
    p.add_argument("--batch_size", type=int, default=32)
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--num_threads", type=int, default=1)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    variants = [parse_variant(t) for t in args.variants.split(";") if t.strip()]
    if args.reference not in [v.name for v in variants]:
        raise ValueError(
            f"--reference={args.reference!r} is not one of --variants {[v.name for v in variants]}"
        )
    prepare_process(args.num_threads)
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_flowpolicies.bench import latency as lat
    from lerobot_flowpolicies.bench.configs import LatencyConfig
    from lerobot_flowpolicies.bench.machine import machine_info

    cfg = LatencyConfig(task=args.task, n_demos=args.n_demos, work_dir=Path(args.work_dir))
    _, ds = lat.ensure_latency_dataset(cfg)
    meta = LeRobotDatasetMetadata(ds.repo_id, root=ds.root)
    built = {v.name: (v, *prepared_variant(v, meta, args.batch_size, 3, seed=0)) for v in variants}
    times: dict[str, list[float]] = {name: [] for name in built}

    def step(name: str, i: int) -> float:
        v, policy, optimizer, batches = built[name]
        batch = dict(batches[i % len(batches)])
        t0 = time.perf_counter()
        lat.optimizer_step(policy, optimizer, batch, "cpu", v.autocast)
        return time.perf_counter() - t0

    for name in built:
        step(name, 0)  # warm-up
    for r in range(args.rounds):
        for name in built:
            times[name].append(step(name, r + 1))
    ref_s = statistics.median(times[args.reference])
    report = {
        "batch_size": args.batch_size,
        "rounds": args.rounds,
        "reference": args.reference,
        "cpu_bf16": lat.cpu_bf16_support(),
        "machine": machine_info(),
        "load_average": os.getloadavg(),
        "command": study_command("lerobot_flowpolicies.studies.train_options", argv),
        "variants": {},
    }
    for name, ts in times.items():
        med = statistics.median(ts)
        report["variants"][name] = {
            "step_s_median": round(med, 3),
            "step_s_all": [round(t, 3) for t in ts],
            "samples_per_s": round(args.batch_size / med, 2),
            "vs_reference": round(ref_s / med, 3),
        }
        print(f"train_options: {name}: {med:.3f} s/step, {ref_s / med:.2f}x {args.reference}", flush=True)
    print_report(report, args.out)


if __name__ == "__main__":
    main()
