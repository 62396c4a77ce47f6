"""Inference latency, training throughput and parameter counts, ours against LeRobot's baselines.

Every policy in one invocation sees the same observations (real env frames pushed through the env
processor and the policy's own preprocessor, exactly as in lerobot-eval), in the same process, so
the ratios are meaningful even on a shared machine where absolute times are noise.

Measured per (policy, device, batch size):

- ``chunk_ms``: the first ``select_action`` after ``reset()`` on a fresh observation, i.e. one
  ``predict_action_chunk`` (all denoising steps) plus the queue bookkeeping; this is the policy's
  reaction time. Calling ``predict_action_chunk`` directly is not uniform across policies (diffusion
  stacks its observation history inside ``select_action``), so the public per-step API is timed.
- ``select_action_ms_mean``: steady-state cost per env step over whole chunks (one chunk
  prediction amortised over ``n_action_steps`` calls).
- ``preprocess_ms_median``: the policy preprocessor on one raw env observation (point clouds from
  depth, normalisation, device transfer).
- training throughput: samples/s of forward + backward + optimizer step (data loading included,
  ``num_workers=0``) at ``train_batch_size``, the median of ``train_iters`` rounds in which every policy
  makes one update (interleaved, like the chunks); parameter counts.
- fraction of peak: FLOPs of one chunk and of one training sample (forward + backward), counted by
  ``torch.utils.flop_counter.FlopCounterMode`` (matmuls, convolutions, attention), divided by the time
  they took and by this machine's measured fp32 matmul throughput at the same thread count.
- ``--autocast=bf16`` (or ``auto``) times chunks and training under CPU bf16 autocast, only where the
  CPU reports native bf16 (``avx512_bf16`` / ``amx_bf16``); it is never assumed, and a changed-numerics
  option like fewer flow steps: its rows carry ``autocast`` and a ``_bf16`` file suffix.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import shlex
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

from lerobot_flowpolicies.bench.allocator import loaded_allocator
from lerobot_flowpolicies.bench.configs import LatencyConfig, RunConfig
from lerobot_flowpolicies.bench.machine import git_commit, machine_info, package_versions
from lerobot_flowpolicies.bench.presets import PRESET_DIR, PolicyPreset, resolve_preset, select_input_features
from lerobot_flowpolicies.bench.results import SCHEMA_VERSION, safe_name, write_result

BASELINE_PRESETS = ("diffusion_cpu", "act_cpu", "diffusion_paper")


def discover_our_presets(preset_dir: Path = PRESET_DIR) -> list[str]:
    """Every `*_cpu.json` preset that is not a built-in baseline (ours, as they land; ablations are opt-in)."""
    return sorted(p.stem for p in preset_dir.glob("*_cpu.json") if p.stem not in BASELINE_PRESETS)


def _percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    k = (len(xs) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize()


def count_flops(fn) -> int:
    """FLOPs of everything ``fn()`` runs (a multiply-add counts 2), by torch's own flop counter."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def matmul_peak_gflops(device: str = "cpu", n: int = 1024, repeats: int = 8, rounds: int = 3) -> float:
    """Measured fp32 matmul GFLOP/s (best of ``rounds``) at the current ``torch.get_num_threads()``:
    the 'peak' of the fraction-of-peak columns (what this machine's BLAS reaches, not a datasheet)."""
    import torch

    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    torch.mm(a, b)  # warm-up (BLAS thread pool, caches)
    best = float("inf")
    for _ in range(rounds):
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(repeats):
            torch.mm(a, b)
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 * repeats / best / 1e9


def fraction_of_peak(flops: float | None, seconds: float | None, peak_gflops: float | None) -> float | None:
    """Achieved FLOP/s over the peak; None where any input is missing."""
    if not flops or not seconds or not peak_gflops:
        return None
    return flops / seconds / (peak_gflops * 1e9)


def cpu_bf16_support(cpuinfo: str | None = None) -> dict:
    """What this CPU says about bf16: torch's dispatch level and the /proc/cpuinfo flags (never assumed)."""
    import torch

    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    flags: set[str] = set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
    out = {
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "avx512_bf16": "avx512_bf16" in flags,
        "amx_bf16": "amx_bf16" in flags,
    }
    out["native_bf16"] = out["avx512_bf16"] or out["amx_bf16"]
    return out


def resolve_autocast(mode: str, support: dict | None = None) -> str | None:
    """``--autocast``: "off" -> None; "bf16" -> "bf16", an error where the CPU has no native bf16; "auto" ->
    "bf16" only where it has."""
    if mode not in ("off", "auto", "bf16"):
        raise ValueError(f"--autocast must be one of off, auto, bf16; got {mode!r}")
    if mode == "off":
        return None
    support = cpu_bf16_support() if support is None else support
    if support["native_bf16"]:
        return "bf16"
    if mode == "bf16":
        raise RuntimeError(
            f"--autocast=bf16: this CPU reports no native bf16 (avx512_bf16={support['avx512_bf16']}, "
            f"amx_bf16={support['amx_bf16']}, torch capability {support['cpu_capability']}); use --autocast=auto "
            "to fall back to fp32 there"
        )
    return None


def _amp(device: str, autocast: str | None):
    import torch

    if autocast != "bf16":
        return contextlib.nullcontext()
    return torch.autocast(device_type="cuda" if device.startswith("cuda") else "cpu", dtype=torch.bfloat16)


def build_policy_config(preset: PolicyPreset, dataset_features: dict, device: str):
    """The PreTrainedConfig lerobot-train would build from this preset (same draccus parsing)."""
    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    args = [a.replace("--policy.", "--", 1) for a in (*preset.policy_args(), *preset.inference_args())]
    args += [f"--device={device}", "--push_to_hub=false"]
    if preset.input_keys:
        feats = select_input_features(dataset_features, preset.input_keys, preset.exclude_input_keys)
        args.append(f"--input_features={json.dumps(feats)}")
    cls = PreTrainedConfig.get_choice_class(preset.policy_type)
    return draccus.parse(cls, args=args)


def make_env_config(env_type: str, task: str, env_args: list[str]):
    import draccus
    from lerobot.envs.configs import EnvConfig

    cls = EnvConfig.get_choice_class(env_type)
    args = [f"--task={task}"] + [a.replace("--env.", "--", 1) for a in env_args]
    return draccus.parse(cls, args=args)


def collect_observations(env_cfg, n_envs: int, n_frames: int, seed: int) -> list[dict]:
    """Raw lerobot-style observations (after preprocess_observation + task + env processor) from real rollouts."""
    import numpy as np
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import preprocess_observation

    envs = make_env(env_cfg, n_envs=n_envs, use_async_envs=False)
    vec = next(iter(next(iter(envs.values())).values()))
    env_pre, _ = env_cfg.get_env_processors()
    rng = np.random.default_rng(seed)
    frames = []
    obs, _ = vec.reset(seed=[seed + i for i in range(n_envs)])
    try:
        for _ in range(n_frames):
            o = preprocess_observation(obs)
            try:
                o["task"] = list(vec.call("task_description"))
            except (AttributeError, NotImplementedError):
                o["task"] = [""] * n_envs
            frames.append(env_pre(o))
            for _ in range(3):  # move a little so consecutive frames differ
                act = rng.uniform(-1, 1, size=vec.action_space.shape).astype(np.float32)
                obs, *_ = vec.step(act)
    finally:
        vec.close()
    return frames


def _slice(obs: dict, b: int) -> dict:
    import torch

    out = {}
    for k, v in obs.items():
        if isinstance(v, torch.Tensor):
            out[k] = v[:b]
        elif isinstance(v, (list, tuple)):
            out[k] = list(v[:b])
        else:
            out[k] = v
    return out


@dataclass
class Measured:
    label: str
    preset: PolicyPreset
    device: str
    batch_size: int
    chunk_ms: list[float]
    select_ms_mean: float
    preprocess_ms: list[float]
    n_action_steps: int | None
    params: int
    trainable_params: int
    train_samples_per_s: float | None
    train_batch_size: int | None
    flops_per_chunk: int | None = None
    train_flops_per_sample: float | None = None


@dataclass
class Prepared:
    """One policy ready to time: model, processors and its preprocessed observations per batch size."""

    preset: PolicyPreset
    pcfg: object
    policy: object
    pre: object
    post: object
    meta: object
    processed: dict[int, list[dict]]
    preprocess_ms: dict[int, list[float]]
    n_action_steps: int | None
    params: int
    trainable_params: int
    autocast: str | None = None  # "bf16": chunks and training run under CPU/CUDA bf16 autocast


def prepare_policy(
    preset: PolicyPreset, meta, frames: list[dict], device: str, batch_sizes: list[int], cfg: LatencyConfig
) -> Prepared:
    import torch
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    torch.manual_seed(cfg.seed)
    pcfg = build_policy_config(preset, meta.features, device)
    policy = make_policy(pcfg, ds_meta=meta)
    policy.eval()
    pre, post = make_pre_post_processors(policy_cfg=pcfg, dataset_stats=meta.stats)
    processed, pre_ms = {}, {}
    for b in batch_sizes:
        processed[b], pre_ms[b] = [], []
        for f in frames:
            raw = _slice(f, b)
            _sync(device)
            t0 = time.perf_counter()
            processed[b].append(pre(raw))
            _sync(device)
            pre_ms[b].append(1e3 * (time.perf_counter() - t0))
    return Prepared(
        preset,
        pcfg,
        policy,
        pre,
        post,
        meta,
        processed,
        pre_ms,
        getattr(pcfg, "n_action_steps", None),
        sum(p.numel() for p in policy.parameters()),
        sum(p.numel() for p in policy.parameters() if p.requires_grad),
    )


def _time_calls(p: Prepared, b: int, start: int, calls: int, device: str, reset: bool) -> float:
    """Milliseconds of ``calls`` select_action calls (after a reset when ``reset``: a full chunk)."""
    obs = p.processed[b]
    if reset:
        p.policy.reset()
    _sync(device)
    t0 = time.perf_counter()
    with _amp(device, p.autocast):
        for i in range(calls):
            action = p.policy.select_action(dict(obs[(start + i) % len(obs)]))
    _sync(device)
    ms = 1e3 * (time.perf_counter() - t0)
    p.post(action)  # the postprocessor must accept what the policy returns
    return ms


def measure_policies(
    prepared: list[Prepared], device: str, batch_sizes: list[int], cfg: LatencyConfig
) -> list[Measured]:
    """Time every policy round-robin: iteration i measures each policy once, in a rotating order.

    Why: on a shared machine the load drifts over minutes; timing the policies one after another
    lets that drift land on some policies only and skews their ratios, interleaving spreads it evenly.
    """
    import torch

    out = []
    for b in batch_sizes:
        chunk_ms = {id(p): [] for p in prepared}
        select_ms = {id(p): [] for p in prepared}
        with torch.inference_mode():
            for i in range(cfg.warmup + cfg.iters):
                order = prepared[i % len(prepared) :] + prepared[: i % len(prepared)]
                for p in order:
                    ms = _time_calls(p, b, i, 1, device, reset=True)
                    if i >= cfg.warmup:
                        chunk_ms[id(p)].append(ms)
            for r in range(max(2, cfg.iters // 5)):  # steady state: whole chunks, no reset in between
                for p in prepared:
                    if r == 0:
                        p.policy.reset()
                    calls = max(1, p.n_action_steps or 1)
                    select_ms[id(p)].append(_time_calls(p, b, r * calls, calls, device, reset=False) / calls)
        for p in prepared:
            p.policy.reset()
            out.append(
                Measured(
                    p.preset.label,
                    p.preset,
                    device,
                    b,
                    chunk_ms[id(p)],
                    statistics.fmean(select_ms[id(p)]),
                    p.preprocess_ms[b][1:] or p.preprocess_ms[b],
                    p.n_action_steps,
                    p.params,
                    p.trainable_params,
                    None,
                    None,
                )
            )
    return out


def chunk_flops(p: Prepared, b: int, device: str) -> int:
    """FLOPs of one chunk: the first ``select_action`` after ``reset()``, as ``chunk_ms`` times it."""
    import torch

    def chunk():
        p.policy.reset()
        with _amp(device, p.autocast):
            p.policy.select_action(dict(p.processed[b][0]))

    with torch.inference_mode():
        flops = count_flops(chunk)
    p.policy.reset()
    return flops


def images_as_float(batch: dict, camera_keys) -> dict:
    """uint8 camera frames in [0, 1] floats, in place, as LeRobot's dataset hands them to lerobot-train."""
    import torch

    for k in camera_keys:
        if k in batch and batch[k].dtype == torch.uint8:
            batch[k] = batch[k].float() / 255.0
    return batch


def optimizer_step(policy, optimizer, batch: dict, device: str, autocast: str | None = None) -> None:
    """One training update as lerobot-train makes it: forward (under autocast), backward, step, and the
    policy's own ``update`` (our EMA) where it has one."""
    with _amp(device, autocast):
        loss, _ = policy.forward(batch)
    loss.backward()
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    if hasattr(policy, "update"):
        policy.update()


class TrainingLoop:
    """Full optimizer steps of one policy on its recorded dataset, data loading included (``num_workers=0``)."""

    def __init__(self, policy, pcfg, pre, meta, device: str, cfg: LatencyConfig, autocast: str | None = None):
        import torch
        from lerobot.datasets import LeRobotDataset, resolve_delta_timestamps

        ds = LeRobotDataset(
            meta.repo_id, root=meta.root, delta_timestamps=resolve_delta_timestamps(pcfg, meta)
        )
        self.loader = torch.utils.data.DataLoader(
            ds, batch_size=cfg.train_batch_size, shuffle=True, num_workers=0, drop_last=False
        )
        self.policy, self.pre, self.meta, self.device, self.autocast = policy, pre, meta, device, autocast
        self.batch_size = cfg.train_batch_size
        self.optimizer = pcfg.get_optimizer_preset().build(policy.get_optim_params())
        self._batches = iter(self.loader)

    def next_batch(self) -> dict:
        try:
            return next(self._batches)
        except StopIteration:
            self._batches = iter(self.loader)
            return next(self._batches)

    def step(self, batch: dict) -> int:
        """One update on ``batch``; -> its number of samples."""
        self.policy.train()
        optimizer_step(
            self.policy,
            self.optimizer,
            self.pre(images_as_float(batch, self.meta.camera_keys)),
            self.device,
            self.autocast,
        )
        self.policy.eval()
        return len(batch["index"]) if "index" in batch else self.batch_size

    def timed_step(self) -> float:
        """Samples/s of one update, its batch's loading included."""
        _sync(self.device)
        t0 = time.perf_counter()
        n = self.step(self.next_batch())
        _sync(self.device)
        return n / (time.perf_counter() - t0)

    def flops_per_sample(self) -> float:
        batch = self.next_batch()
        size = len(batch["index"]) if "index" in batch else self.batch_size
        return count_flops(lambda: self.step(batch)) / size


def train_throughputs(loops: list[TrainingLoop], rounds: int) -> list[float]:
    """Median samples/s per loop over ``rounds`` rounds, one update of every loop per round in a rotating
    order (the load's drift lands on all policies alike, as in ``measure_policies``)."""
    for loop in loops:
        loop.step(loop.next_batch())  # warm-up (allocations, lazy modules)
    rates: list[list[float]] = [[] for _ in loops]
    for r in range(rounds):
        order = list(range(len(loops)))
        order = order[r % len(order) :] + order[: r % len(order)]
        for i in order:
            rates[i].append(loops[i].timed_step())
    return [statistics.median(x) for x in rates]


def resolve_devices(devices: list[str]) -> list[str]:
    import torch

    out = []
    for d in devices:
        if d == "auto":
            out.append("cpu")
            if torch.cuda.is_available():
                out.append("cuda")
        elif d.startswith("cuda") and not torch.cuda.is_available():
            raise RuntimeError(f"device {d!r} requested but torch sees no CUDA device")
        else:
            out.append(d)
    return list(dict.fromkeys(out))


def ensure_latency_dataset(cfg: LatencyConfig):
    """(Bench, Dataset): an existing dataset (features + stats), else a tiny one recorded with flowpolicies-record."""
    from lerobot_flowpolicies.bench.runner import Bench, Dataset

    rc = RunConfig(
        name="latency",
        env=cfg.env,
        tasks=[cfg.task],
        env_args=cfg.env_args,
        n_demos=cfg.n_demos,
        work_dir=cfg.work_dir,
        num_threads=cfg.num_threads,
    )
    bench = Bench(rc)
    if cfg.dataset_root:
        root = Path(cfg.dataset_root)
        if not (root / "meta" / "info.json").exists():
            raise FileNotFoundError(f"--dataset_root={root} is not a LeRobot dataset (no meta/info.json)")
        return bench, Dataset(
            root, cfg.dataset_repo_id, json.loads((root / "meta" / "info.json").read_text()), None, None
        )
    return bench, bench.ensure_dataset(cfg.env, cfg.task)


def run_latency(cfg: LatencyConfig) -> list[dict]:
    import torch
    from lerobot.datasets import LeRobotDatasetMetadata

    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    bf16_support = cpu_bf16_support()
    autocast = resolve_autocast(cfg.autocast, bf16_support)
    ours = discover_our_presets() if cfg.policies in ([], ["auto"]) else list(cfg.policies)
    specs = list(dict.fromkeys([*cfg.baselines, *ours]))
    if cfg.reference not in specs:
        specs.insert(0, cfg.reference)
    presets = {s: resolve_preset(s) for s in specs}
    bench, ds = ensure_latency_dataset(cfg)
    repo_id = ds.repo_id
    # Each policy reads the same column view it trains on (see Bench.training_view).
    metas = {}
    for spec, preset in presets.items():
        view, _ = bench.training_view(ds, preset)
        metas[spec] = LeRobotDatasetMetadata(view.repo_id, root=view.root)
    env_cfg = make_env_config(cfg.env, cfg.task, cfg.env_args)
    frames = collect_observations(
        env_cfg, max(cfg.batch_sizes), n_frames=max(4, min(cfg.iters, 8)), seed=cfg.seed
    )

    measured: list[Measured] = []
    peaks: dict[str, float | None] = {}
    for device in resolve_devices(cfg.devices):
        prepared = []
        for spec, preset in presets.items():
            print(f"latency: building {preset.label} on {device} ...", flush=True)
            prepared.append(prepare_policy(preset, metas[spec], frames, device, cfg.batch_sizes, cfg))
            prepared[-1].autocast = autocast
        print(f"latency: timing {len(prepared)} policies round-robin on {device} ...", flush=True)
        timed = measure_policies(prepared, device, cfg.batch_sizes, cfg)
        by_preset = {id(p.preset): p for p in prepared}
        if cfg.count_flops:
            for m in timed:
                m.flops_per_chunk = chunk_flops(by_preset[id(m.preset)], m.batch_size, device)
        if cfg.train_iters > 0 and cfg.train_batch_size > 0:
            print(
                f"latency: {cfg.train_iters} training rounds of {len(prepared)} policies on {device} ...",
                flush=True,
            )
            loops = [TrainingLoop(p.policy, p.pcfg, p.pre, p.meta, device, cfg, autocast) for p in prepared]
            rates = train_throughputs(loops, cfg.train_iters)
            for p, loop, sps in zip(prepared, loops, rates, strict=True):
                flops = loop.flops_per_sample() if cfg.count_flops else None
                for m in timed:
                    if m.preset is p.preset:
                        m.train_samples_per_s, m.train_batch_size = sps, cfg.train_batch_size
                        m.train_flops_per_sample = flops
            del loops
        peaks[device] = matmul_peak_gflops(device) if cfg.count_flops else None
        measured += timed
        del prepared
        if device.startswith("cuda"):
            torch.cuda.empty_cache()

    ref = {(m.device, m.batch_size): m for m in measured if m.preset.spec == cfg.reference}
    commit, machine, versions = git_commit(), machine_info(), package_versions()
    stamp = dt.datetime.now().astimezone().isoformat(timespec="seconds")
    rows = []
    for m in measured:
        base = ref[(m.device, m.batch_size)]
        med = statistics.median(m.chunk_ms)
        base_med = statistics.median(base.chunk_ms)
        row = {
            "kind": "latency",
            "schema_version": SCHEMA_VERSION,
            "policy": m.preset.policy_type,
            "variant": m.preset.variant,
            "config": m.preset.config,
            "policy_label": m.label,
            "device": m.device,
            "batch_size": m.batch_size,
            "chunk_ms_median": round(med, 3),
            "chunk_ms_p90": round(_percentile(m.chunk_ms, 0.9), 3),
            "chunk_ms_all": [round(x, 3) for x in m.chunk_ms],
            "select_action_ms_mean": round(m.select_ms_mean, 3),
            "n_action_steps": m.n_action_steps,
            "preprocess_ms_median": round(statistics.median(m.preprocess_ms), 3),
            "baseline": base.label,
            "baseline_chunk_ms_median": round(base_med, 3),
            "speedup": round(base_med / med, 4),
            "baselines": {
                o.label: {
                    "chunk_ms_median": round(statistics.median(o.chunk_ms), 3),
                    "ratio_to_this": round(statistics.median(o.chunk_ms) / med, 4),
                }
                for o in measured
                if o.device == m.device
                and o.batch_size == m.batch_size
                and o.label != m.label
                and o.preset.spec in cfg.baselines
            },
            "params": m.params,
            "trainable_params": m.trainable_params,
            "train_samples_per_s": round(m.train_samples_per_s, 3) if m.train_samples_per_s else None,
            "train_batch_size": m.train_batch_size,
            "flops_per_chunk": m.flops_per_chunk,
            "train_flops_per_sample": round(m.train_flops_per_sample) if m.train_flops_per_sample else None,
            "matmul_peak_gflop_per_s": round(peaks[m.device], 2) if peaks.get(m.device) else None,
            "chunk_fraction_of_peak": _round(
                fraction_of_peak(m.flops_per_chunk, med / 1e3, peaks.get(m.device))
            ),
            "train_fraction_of_peak": _round(
                fraction_of_peak(
                    m.train_flops_per_sample,
                    1 / m.train_samples_per_s if m.train_samples_per_s else None,
                    peaks.get(m.device),
                )
            ),
            "autocast": autocast,
            "allocator": loaded_allocator(),
            "cpu_bf16": bf16_support if m.device == "cpu" else None,
            "warmup": cfg.warmup,
            "iters": cfg.iters,
            "num_threads": torch.get_num_threads() if m.device == "cpu" else None,
            "env": cfg.env,
            "task": cfg.task,
            "dataset": repo_id,
            "commit": commit,
            "machine": machine,
            "versions": versions,
            "created": stamp,
            "command": shlex.join(["flowpolicies-bench", "latency", *_cli_of(cfg)]),
        }
        suffix = (f"_{safe_name(cfg.label)}" if cfg.label else "") + (f"_{autocast}" if autocast else "")
        path = (
            Path(cfg.results_dir) / f"latency__{safe_name(m.label)}__{m.device}__b{m.batch_size}{suffix}.json"
        )
        write_result(row, path)
        rows.append(row)
        print(
            f"  {m.label:>16} {m.device:>5} b={m.batch_size}: chunk {med:8.1f} ms (p90 {row['chunk_ms_p90']:.1f}), "
            f"select_action {m.select_ms_mean:6.1f} ms, {m.params / 1e6:.2f}M params, "
            f"speedup vs {base.label} {row['speedup']:.2f}x"
            + (
                f", {row['chunk_fraction_of_peak']:.1%} of peak per chunk"
                if row["chunk_fraction_of_peak"]
                else ""
            )
        )
    return rows


def _round(x: float | None, digits: int = 5) -> float | None:
    return None if x is None else round(x, digits)


def _cli_of(cfg: LatencyConfig) -> list[str]:
    """The flags that reproduce this measurement (the row's ``command``; tests parse it back)."""
    out = []
    for name in (
        "policies",
        "baselines",
        "reference",
        "env",
        "task",
        "devices",
        "batch_sizes",
        "warmup",
        "iters",
        "train_batch_size",
        "train_iters",
        "num_threads",
        "autocast",
        "allocator",
    ):
        v = getattr(cfg, name)
        out.append(f"--{name}={json.dumps(v) if isinstance(v, list) else v}")
    return out
