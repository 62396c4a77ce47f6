"""Draccus configs of the `flowpolicies-bench` subcommands.

A protocol file (configs/protocols/*.json or .yaml) is simply a serialised ``RunConfig``: load it
with ``--config_path=...`` and override any field on the command line, LeRobot-style. A JSON
protocol may ``extends`` another one in its folder (see ``bench/extends.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lerobot_flowpolicies.bench.machine import REPO_ROOT


@dataclass
class RunConfig:
    """`flowpolicies-bench run`: policies x (env, task) x seeds -> one success JSON per run."""

    # Protocol name, recorded as `preset` in every result row (cpu-smoke, cpu, paper, custom).
    name: str = "custom"
    # Policy types (`diffusion`) or preset names/files (`diffusion_cpu`, `configs/policies/x.json`).
    policies: list[str] = field(default_factory=lambda: ["diffusion_cpu"])
    env: str = "metaworld_3d"
    # Task names; Meta-World difficulty groups (easy, medium, hard, very_hard) expand to their tasks.
    tasks: list[str] = field(default_factory=lambda: ["reach-v3"])
    # One policy per preset and seed trained on all the tasks' demos (merged with lerobot-edit-dataset, each
    # episode keeping its task string) and evaluated on each task: one result row per task, one training.
    multitask: bool = False
    # Extra `--env.<k>=<v>` flags for recorder, eval (and intermediate evals), e.g. ["--env.episode_length=150"].
    env_args: list[str] = field(default_factory=list)
    # Training seeds (`lerobot-train --seed`); one run each.
    seeds: list[int] = field(default_factory=lambda: [0])

    # Demonstrations: episodes use seeds demo_seed_start .. demo_seed_start + n_demos - 1.
    n_demos: int = 10
    demo_seed_start: int = 0
    scene_flow: bool = True
    # Extra recorder flags (passed verbatim to flowpolicies-record).
    record_args: list[str] = field(default_factory=list)
    # Recorder processes: speed only (episodes are written in seed order), so not part of the dataset's name.
    record_workers: int = 1

    # Training budget. Set train_steps, train_epochs (steps = epochs * frames / batch) or train_wall_s
    # (steps from a measured rate, see runner.py); with several set, the smallest budget wins.
    train_steps: int | None = 1000
    train_epochs: float | None = None
    train_wall_s: float | None = None
    # Fixed step counts per preset label (e.g. {"diffusion_cpu": 560}): a budget that does not depend on
    # how loaded the box is. A listed preset trains exactly this many steps and ignores the three above.
    policy_train_steps: dict[str, int] = field(default_factory=dict)
    batch_size: int = 32
    num_workers: int = 0
    log_freq: int = 10
    # Periodic checkpoints (0: only the final one). Needed for curves and for a wall-clock hard stop.
    save_freq: int = 0
    # Steps measured to estimate steps/s when train_wall_s is set.
    calibration_steps: int = 20
    # Hard stop at train_wall_s * wall_tolerance: the run is interrupted and the latest periodic
    # checkpoint is evaluated (recorded as `stopped_early`).
    wall_tolerance: float = 1.25
    # Extra lerobot-train flags, e.g. ["--policy.optimizer_lr=3e-4"] (win over presets).
    train_args: list[str] = field(default_factory=list)

    # Evaluation: seeds eval_seed_start .. eval_seed_start + n_eval_episodes - 1 (disjoint from demos).
    n_eval_episodes: int = 50
    eval_seed_start: int = 100_000
    eval_batch_size: int = 1
    # >0: also evaluate each periodic checkpoint on this many episodes (success-vs-step curve).
    curve_eval_episodes: int = 0
    eval_args: list[str] = field(default_factory=list)

    device: str = "cpu"
    # Threads per subprocess (OMP/MKL/torch); 0 leaves the libraries' default.
    num_threads: int = 0
    # malloc of the subprocesses: auto (tcmalloc when installed), tcmalloc (required) or system.
    # Speed only, the numbers are bit-identical (bench/allocator.py); the row records which one ran.
    allocator: str = "auto"
    results_dir: Path = REPO_ROOT / "docs" / "results"
    # Datasets, checkpoints, eval outputs and logs (reused on resume).
    work_dir: Path = REPO_ROOT / "outputs" / "bench"
    # Re-run runs whose result JSON exists (datasets and finished checkpoints are still reused).
    force: bool = False
    # Print the commands without running anything.
    dry_run: bool = False
    # Regenerate docs/results tables and plots after the runs.
    report: bool = True
    description: str = ""


@dataclass
class FlowErrorConfig(RunConfig):
    """`flowpolicies-bench flow-error`: 3dfdp flow end-point error of finished runs on held-out episodes.

    Takes the same protocol file and selection as `run` (it finds each run's final checkpoint by run
    id); the held-out episodes are recorded once per task with seeds disjoint from demos and eval.
    """

    heldout_episodes: int = 3
    heldout_seed_start: int = 200
    # Frames per batch of the flow sampler (memory only; the result does not depend on it).
    flow_batch_size: int = 32
    # Also the action generator's error with predicted / ground-truth / zero flow as its plan (3 more
    # action samplings per frame): does the policy use the flow, and would better flow help?
    plan_sources: bool = False


@dataclass
class ReportConfig:
    """`flowpolicies-bench report`: tables + plots from result JSONs, README sections between markers."""

    results_dir: Path = REPO_ROOT / "docs" / "results"
    # Markdown file that receives the merged tables (written whole).
    table_path: Path | None = None  # default: <results_dir>/README.md
    plots_dir: Path | None = None  # default: <results_dir>/plots
    # README whose `<!-- headline:start -->` (and results/speed) sections are regenerated; "" skips it.
    readme: str = str(REPO_ROOT / "README.md")
    plots: bool = True


@dataclass
class LatencyConfig:
    """`flowpolicies-bench latency`: chunk / select_action latency, training throughput, parameters."""

    # Our policies (types or presets); the baselines below are always measured alongside.
    policies: list[str] = field(default_factory=list)
    baselines: list[str] = field(default_factory=lambda: ["diffusion_cpu", "act_cpu"])
    # The baseline every speedup is relative to.
    reference: str = "diffusion_cpu"
    env: str = "metaworld_3d"
    task: str = "reach-v3"
    env_args: list[str] = field(default_factory=list)
    # Existing dataset root for features and stats; empty: record `n_demos` demos into work_dir.
    dataset_root: str = ""
    dataset_repo_id: str = "local/bench_latency"
    n_demos: int = 2
    # cpu, cuda, or "auto" (cpu, plus cuda when available).
    devices: list[str] = field(default_factory=lambda: ["auto"])
    batch_sizes: list[int] = field(default_factory=lambda: [1])
    warmup: int = 3
    iters: int = 20
    # Training throughput at this batch size: the median of `train_iters` interleaved rounds of one optimizer
    # step per policy (0 skips).
    train_batch_size: int = 32
    train_iters: int = 5
    num_threads: int = 0
    label: str = ""  # suffix of the output file names, e.g. "h100"
    # FLOPs per chunk / training sample and the measured matmul peak (the fraction-of-peak columns).
    count_flops: bool = True
    # off | auto | bf16: bf16 autocast where the CPU reports native bf16 (auto), or an error where not (bf16).
    autocast: str = "off"
    # auto | tcmalloc | system: the process restarts itself with tcmalloc preloaded (bench/allocator.py),
    # so every policy of the run is timed under the same malloc
    allocator: str = "auto"
    results_dir: Path = REPO_ROOT / "docs" / "results" / "latency"
    work_dir: Path = REPO_ROOT / "outputs" / "bench"
    seed: int = 0

    def __post_init__(self):
        # draccus reads values as YAML, where a bare `off` is the boolean false: `--autocast=off`, the
        # form every latency row's command records, must mean "off", not "False"
        if self.autocast in (False, "False", "false"):
            self.autocast = "off"


@dataclass
class QuickstartConfig:
    """`flowpolicies-bench quickstart`: record, train, evaluate one easy task on a CPU, with a video and a plot.

    A fixed step count (no wall-clock planning): see ``bench/quickstart.py``. The defaults fit in about
    10 minutes on an idle 2-core machine.
    """

    policy: str = "3dfa_cpu"
    env: str = "metaworld_3d"
    task: str = "drawer-open-v3"
    n_demos: int = 10
    train_steps: int = 350
    batch_size: int = 16  # 3dfa_cpu's own; a preset's `train.batch_size` wins over it
    log_freq: int = 10
    n_eval_episodes: int = 10
    eval_seed_start: int = 100_000
    output_dir: Path = Path("outputs/quickstart")
    # Where the result row goes; default docs/results in a checkout (the README's figures), else <output_dir>/results.
    results_dir: Path | None = None
    device: str = "cpu"
    num_threads: int = 0
    # Scripted demos in parallel processes (the dataset is the same for any count: seeds are kept in order).
    record_workers: int = 2
    # Record, train and evaluate again instead of reusing a finished quickstart in output_dir.
    force: bool = False
