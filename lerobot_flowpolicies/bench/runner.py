"""The protocol loop: record (or reuse) demos -> lerobot-train -> lerobot-eval -> one result JSON per run.

Everything goes through the real CLIs as subprocesses, so the harness measures exactly what a user
gets. Resume rules (all state lives in ``work_dir``):

- a dataset is reused when its ``<name>.done.json`` marker exists (written after the recorder exits 0);
  an unmarked leftover folder is moved aside and recorded again;
- a training run is reused when ``train_done.json`` exists; an unfinished one is moved aside and
  retrained (its wall time would be meaningless);
- an evaluation is reused when its ``eval_info.json`` exists;
- a run is skipped when its result JSON exists with the same protocol fingerprint (``protocol_key``);
  ``--force=true`` re-runs it (reusing the pieces above).

Wall-clock budgets: a short calibration run measures steps/s and startup time on this machine, the
real run gets ``--steps`` so that it ends at the budget with its LR schedule complete, and a
watchdog interrupts it at ``budget * wall_tolerance``, falling back to the newest periodic checkpoint.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import hashlib
import json
import logging
import math
import re
import shlex
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from lerobot_flowpolicies.bench.allocator import describe, resolve_allocator, with_preload
from lerobot_flowpolicies.bench.configs import RunConfig
from lerobot_flowpolicies.bench.machine import git_commit, machine_info, package_versions, repo_relative
from lerobot_flowpolicies.bench.presets import PolicyPreset, cli_value, resolve_preset, select_input_features
from lerobot_flowpolicies.bench.results import SCHEMA_VERSION, safe_name, write_result
from lerobot_flowpolicies.bench.subproc import CommandResult, child_env, executable, run_command
from lerobot_flowpolicies.integration import keys

log = logging.getLogger("flowpolicies.bench")

_METRIC = re.compile(r"([A-Za-z_][\w/.]*):(-?[\d.]+(?:e[-+]?\d+)?)([KMBTQ]?)\b")
_SUFFIX = {"": 1, "K": 1e3, "M": 1e6, "B": 1e9, "T": 1e12, "Q": 1e15}


class BenchError(RuntimeError):
    pass


@dataclass
class RunSpec:
    preset: PolicyPreset
    env: str
    task: str  # the task evaluated (and, single-task, trained on)
    seed: int
    # multitask protocols: every task whose demos the one training shared by these runs learns from
    train_tasks: tuple[str, ...] = ()

    def run_id(self, protocol: str) -> str:
        parts = (protocol, self.preset.label, self.env, self.task, f"seed{self.seed}")
        return "__".join(safe_name(x) for x in parts)

    def train_id(self, protocol: str) -> str:
        """The training's folder name: the run's own, or one per (preset, task set, seed) when multitask; an
        inference-only preset (``PolicyPreset.train_label``) names its parent's."""
        tasks = (
            f"multitask{len(self.train_tasks)}-{_digest(list(self.train_tasks))}"
            if self.train_tasks
            else self.task
        )
        parts = (protocol, self.preset.train_label, self.env, tasks, f"seed{self.seed}")
        return "__".join(safe_name(x) for x in parts)


@dataclass
class Dataset:
    root: Path
    repo_id: str
    info: dict
    record_command: str | None
    record_wall_s: float | None
    source_root: Path | None = None  # for a column view: the recorded dataset it was cut from
    view_command: str | None = None
    merge_command: str | None = None  # for a multitask dataset: the lerobot-edit-dataset merge that made it

    @property
    def recording(self) -> dict:
        """The recorder's own report (episode seeds used, rejected seeds, acceptance), if it wrote one."""
        return _read_json((self.source_root or self.root) / "meta" / "flowpolicies_recording.json") or {}

    @property
    def tried_seeds(self) -> set[int]:
        """Every seed the recorder tried, accepted or rejected: none may come back as an eval or held-out
        episode."""
        rec = self.recording
        return set(rec.get("episode_seeds", [])) | set(rec.get("rejected_seeds", []))


@dataclass
class TrainOutcome:
    checkpoint: Path  # .../checkpoints/<step>/pretrained_model
    steps: int
    wall_s: float
    commands: list[str]
    stopped_early: bool = False
    calibration: dict | None = None
    metrics: dict = field(default_factory=dict)
    checkpoints: list[tuple[int, Path]] = field(default_factory=list)
    budget: dict = field(default_factory=dict)
    resumed_from: int | None = None  # the checkpoint step an interrupted training continued from
    commit: str | None = None  # the code the model was trained with (a reused training keeps its own)


def expand_tasks(env: str, tasks: list[str]) -> list[str]:
    """Meta-World difficulty groups and comma lists -> task names (validated for our two envs, so a typo
    fails before anything is recorded); other envs' names pass through."""
    out: list[str] = []
    for spec in tasks:
        if env.startswith("metaworld"):
            from lerobot_flowpolicies.envs.tasks import expand_metaworld_tasks

            out.extend(expand_metaworld_tasks(spec))
        elif env == "aloha_3d":
            from lerobot_flowpolicies.envs.aloha_tasks import aloha_task_spec

            out.extend(aloha_task_spec(s.strip()).name for s in str(spec).split(",") if s.strip())
        else:
            out.extend(s.strip() for s in str(spec).split(",") if s.strip())
    return list(dict.fromkeys(out))


def plan_runs(cfg: RunConfig) -> list[RunSpec]:
    presets = [resolve_preset(p) for p in cfg.policies]
    tasks = expand_tasks(cfg.env, cfg.tasks)
    shared = tuple(tasks) if cfg.multitask else ()
    return [RunSpec(p, cfg.env, t, s, shared) for p in presets for t in tasks for s in cfg.seeds]


def _digest(obj) -> str:
    return hashlib.sha1(json.dumps(obj).encode()).hexdigest()[:8]


def parse_train_metrics(line: str) -> dict[str, float]:
    """`step:1K smpl:32K ... loss:0.123 flow_epe:0.01` -> floats (LeRobot's K/M suffixes expanded)."""
    out = {}
    for name, num, suffix in _METRIC.findall(line):
        try:
            out[name] = float(num) * _SUFFIX[suffix]
        except ValueError:
            continue
    return out


def list_checkpoints(train_dir: Path) -> list[tuple[int, Path]]:
    """(step, pretrained_model dir) of every complete checkpoint, oldest first."""
    out = []
    ckpt_root = train_dir / "checkpoints"
    if not ckpt_root.is_dir():
        return out
    for d in ckpt_root.iterdir():
        if d.is_symlink() or not d.is_dir():
            continue
        step_file = d / "training_state" / "training_step.json"
        model = d / "pretrained_model"
        if step_file.exists() and (model / "config.json").exists() and any(model.glob("*.safetensors")):
            out.append((int(json.loads(step_file.read_text())["step"]), model))
    return sorted(out)


def _finished_training(run_dir: Path) -> TrainOutcome | None:
    done = _read_json(run_dir / "train_done.json")
    if done is None or not Path(done["checkpoint"]).exists():
        return None
    return TrainOutcome(
        Path(done["checkpoint"]),
        done["steps"],
        done["wall_s"],
        done["commands"],
        done.get("stopped_early", False),
        done.get("calibration"),
        done.get("metrics", {}),
        list_checkpoints(run_dir / "train"),
        done.get("budget", {}),
        done.get("resumed_from_step"),
        done.get("commit"),
    )


# LeRobot's single-camera image key (lerobot.utils.constants.OBS_IMAGE), an RGB input like rgb_key(cam).
_OBS_IMAGE = "observation.image"
OBSERVE_RGB_FLAG = "--env.observe_rgb"


def is_rgb_feature(key: str) -> bool:
    """An RGB image input (``keys.rgb_key``); a depth image shares its prefix (``keys.depth_key``) and is not."""
    depth_suffix = keys.depth_key("").removeprefix(keys.rgb_key(""))
    return key == _OBS_IMAGE or (key.startswith(keys.rgb_key("")) and not key.endswith(depth_suffix))


def checkpoint_reads_rgb(config: dict) -> bool:
    """Whether a policy config (a checkpoint's config.json) reads RGB: an RGB image among its input
    features, or the point cloud's colour columns (3dfdp's ``use_point_cloud_rgb``). A config without
    input features takes them from the env, images included, so it counts as reading RGB."""
    features = config.get("input_features") or {}
    if not features:
        return True
    return any(is_rgb_feature(k) for k in features) or bool(config.get("use_point_cloud_rgb"))


def _env_has_option(env_type: str, option: str) -> bool:
    import dataclasses

    from lerobot.envs.configs import EnvConfig

    import lerobot_flowpolicies.envs.configs  # noqa: F401  (registers metaworld_3d, aloha_3d)

    try:
        cls = EnvConfig.get_choice_class(env_type)
    except KeyError:
        return False
    return any(f.name == option for f in dataclasses.fields(cls))


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    tmp.replace(path)


@contextlib.contextmanager
def _exclusive(lock_path: Path):
    """Serialises harness processes building one shared artifact (two seeds of a task share its demos)."""
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _move_aside(path: Path) -> None:
    if path.exists():
        dest = path.with_name(f"{path.name}.stale-{dt.datetime.now():%Y%m%d-%H%M%S}")
        log.warning("moving unfinished %s aside to %s", path, dest)
        shutil.move(str(path), str(dest))


class Bench:
    """Runs one protocol (``RunConfig``); each public step is idempotent and resumable."""

    def __init__(self, cfg: RunConfig, show_progress: bool = True):
        self.cfg = cfg
        self.work = Path(cfg.work_dir)
        self.results_dir = Path(cfg.results_dir)
        self.allocator_library = resolve_allocator(cfg.allocator)
        self.env = with_preload(child_env(cfg.num_threads), self.allocator_library)
        self.show_progress = show_progress

    # -- helpers -------------------------------------------------------------------------------
    def _bar(self, desc: str, total: int | None = None):
        return tqdm(
            total=total, desc=desc, unit="", leave=True, disable=not self.show_progress, dynamic_ncols=True
        )

    def _run(
        self, cmd: list[str], log_path: Path, desc: str, pattern: bytes | None = None, **kw
    ) -> CommandResult:
        if self.cfg.dry_run:
            print(shlex.join(cmd))
            return CommandResult(0, 0.0, False, log_path)
        with self._bar(desc) as bar:
            res = run_command(cmd, log_path, env=self.env, progress=bar, progress_pattern=pattern, **kw)
        return res

    def _fail(self, what: str, res: CommandResult) -> BenchError:
        return BenchError(
            f"{what} failed (exit {res.returncode}); log {res.log_path}; last lines:\n{res.tail()}"
        )

    def result_path(self, run: RunSpec) -> Path:
        return self.results_dir / f"{run.run_id(self.cfg.name)}.json"

    def env_args(self) -> list[str]:
        return list(self.cfg.env_args)

    # -- 1. demonstrations ------------------------------------------------------------------------
    def _episode_range(self, n_demos: int | None, seed_start: int | None) -> tuple[int, int]:
        return (
            self.cfg.n_demos if n_demos is None else int(n_demos),
            self.cfg.demo_seed_start if seed_start is None else int(seed_start),
        )

    def dataset_name(
        self, env: str, task: str, *, n_demos: int | None = None, seed_start: int | None = None
    ) -> str:
        n_demos, seed_start = self._episode_range(n_demos, seed_start)
        flow = "" if self.cfg.scene_flow else "_noflow"
        extra = ""
        if self.cfg.env_args or self.cfg.record_args:  # different recording flags -> a different dataset
            digest = hashlib.sha1(json.dumps(self.cfg.env_args + self.cfg.record_args).encode()).hexdigest()
            extra = f"_{digest[:8]}"
        return safe_name(f"{env}_{task}_n{n_demos}_s{seed_start}{flow}{extra}")

    def ensure_dataset(
        self, env: str, task: str, *, n_demos: int | None = None, seed_start: int | None = None
    ) -> Dataset:
        """The protocol's demos of ``task``, recorded once and reused; ``n_demos`` / ``seed_start`` ask for
        other episodes recorded the same way (a study's held-out episodes), cached under their own name."""
        n_demos, seed_start = self._episode_range(n_demos, seed_start)
        if self.cfg.dry_run:
            return self._ensure_dataset(env, task, n_demos, seed_start)
        name = self.dataset_name(env, task, n_demos=n_demos, seed_start=seed_start)
        with _exclusive(self.work / "datasets" / f"{name}.lock"):
            return self._ensure_dataset(env, task, n_demos, seed_start)

    def _ensure_dataset(self, env: str, task: str, n_demos: int, seed_start: int) -> Dataset:
        name = self.dataset_name(env, task, n_demos=n_demos, seed_start=seed_start)
        root = self.work / "datasets" / name
        marker = self.work / "datasets" / f"{name}.done.json"
        repo_id = f"local/{name}"
        cmd = [
            executable("flowpolicies-record"),
            f"--env.type={env}",
            f"--env.task={task}",
            *self.env_args(),
            f"--num_episodes={n_demos}",
            f"--seed_start={seed_start}",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}",
            f"--scene_flow={cli_value(self.cfg.scene_flow)}",
            f"--num_workers={self.cfg.record_workers}",
            *self.cfg.record_args,
        ]
        done = _read_json(marker)
        if done is not None and (root / "meta" / "info.json").exists():
            return Dataset(
                root,
                repo_id,
                json.loads((root / "meta" / "info.json").read_text()),
                done.get("command"),
                done.get("wall_s"),
            )
        if self.cfg.dry_run:
            print(shlex.join(cmd))
            guess = {"total_frames": 100 * n_demos, "features": {}}
            return Dataset(root, repo_id, guess, shlex.join(cmd), None)
        _move_aside(root)
        res = self._run(
            cmd, self.work / "logs" / f"record_{name}.log", f"record {task} ({n_demos} demos)", b"recording"
        )
        if res.returncode != 0:
            raise self._fail(f"recording {task}", res)
        info = json.loads((root / "meta" / "info.json").read_text())
        if info.get("total_episodes") != n_demos:
            raise BenchError(
                f"recorder wrote {info.get('total_episodes')} episodes to {root}, expected {n_demos}"
            )
        _write_json(
            marker,
            {"command": shlex.join(cmd), "wall_s": res.wall_s, "finished": dt.datetime.now().isoformat()},
        )
        ds = Dataset(root, repo_id, info, shlex.join(cmd), res.wall_s)
        self.check_seeds(ds)
        return ds

    def ensure_merged_dataset(self, env: str, tasks: list[str]) -> Dataset:
        """The tasks' demos in one dataset (LeRobot's ``lerobot-edit-dataset --operation.type=merge``; each
        episode keeps its task string): what a multitask protocol trains on. LeRobot 0.6.1's lerobot-train
        takes one dataset (its multi-dataset path raises NotImplementedError)."""
        parts = [self.ensure_dataset(env, t) for t in tasks]
        for part in parts:
            self.check_seeds(part)
        name = safe_name(f"{env}_multitask{len(tasks)}-{_digest([p.root.name for p in parts])}")
        root = self.work / "datasets" / name
        marker = self.work / "datasets" / f"{name}.done.json"
        cmd = [
            executable("lerobot-edit-dataset"),
            f"--new_repo_id=local/{name}",
            f"--new_root={root}",
            "--operation.type=merge",
            f"--operation.repo_ids={json.dumps([p.repo_id for p in parts])}",
            f"--operation.roots={json.dumps([str(p.root) for p in parts])}",
        ]
        frames = sum(int(p.info.get("total_frames", 0)) for p in parts)
        info = {**parts[0].info, "total_frames": frames, "total_episodes": len(tasks) * self.cfg.n_demos}
        merged = Dataset(root, f"local/{name}", info, None, None, merge_command=shlex.join(cmd))
        if self.cfg.dry_run:
            print(shlex.join(cmd))
            return merged
        with _exclusive(self.work / "datasets" / f"{name}.lock"):
            if _read_json(marker) is None or not (root / "meta" / "info.json").exists():
                _move_aside(root)
                res = self._run(
                    cmd, self.work / "logs" / f"merge_{name}.log", f"merge {len(tasks)} tasks' demos"
                )
                if res.returncode != 0:
                    raise self._fail(f"lerobot-edit-dataset merge of {[str(p.root) for p in parts]}", res)
                episodes = json.loads((root / "meta" / "info.json").read_text()).get("total_episodes")
                if episodes != len(tasks) * self.cfg.n_demos:
                    raise BenchError(
                        f"merge wrote {episodes} episodes to {root}, "
                        f"expected {len(tasks)} x {self.cfg.n_demos}"
                    )
                _write_json(marker, {"command": shlex.join(cmd), "tasks": tasks, "wall_s": res.wall_s})
        merged.info = json.loads((root / "meta" / "info.json").read_text())
        return merged

    def check_seeds(self, ds: Dataset) -> None:
        """Eval seeds must never coincide with a seed the recorder tried (accepted or rejected)."""
        tried = ds.tried_seeds
        lo, hi = self.cfg.eval_seed_start, self.cfg.eval_seed_start + self.cfg.n_eval_episodes - 1
        clash = sorted(s for s in tried if lo <= s <= hi)
        if clash:
            raise BenchError(
                f"eval seeds {lo}..{hi} overlap demo seeds {clash[:5]} of {ds.root}: raise --eval_seed_start"
            )

    def training_view(self, ds: Dataset, preset: PolicyPreset) -> tuple[Dataset, list[str] | None]:
        """The dataset with only the columns the policy reads (LeRobot's official remove_feature tool).

        Why: with delta timestamps LeRobot queries every ``observation.*`` key separately and each query
        formats whole rows, so unused heavy columns (1024x6 point clouds, 16x100x3 scene flow) make an
        RGB policy's data loading many times slower (docs/benchmark.md). Dropping them changes no
        value the policy sees.
        Columns kept: the preset's ``dataset_keys`` or, for presets with ``input_keys``, the selected
        inputs + ``action``; presets with neither train on the full dataset.
        """
        import fnmatch

        patterns = preset.dataset_keys
        if patterns is None and preset.input_keys:
            patterns = list(preset.input_keys)
        if not patterns or not ds.info.get("features"):
            return ds, None
        feats = ds.info["features"]
        meta_cols = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
        keep = {k for k in feats if k in meta_cols or k == "action" or k.startswith("next.")}
        for k in feats:
            if any(fnmatch.fnmatchcase(k, p) for p in patterns) and not any(
                fnmatch.fnmatchcase(k, p) for p in preset.exclude_input_keys
            ):
                keep.add(k)
        drop = sorted(k for k in feats if k not in keep)
        if not drop:
            return ds, None
        digest = hashlib.sha1(json.dumps(drop).encode()).hexdigest()[:8]
        name = f"{ds.root.name}__view-{digest}"
        root = ds.root.parent / name
        marker = ds.root.parent / f"{name}.done.json"
        cmd = [
            executable("lerobot-edit-dataset"),
            f"--repo_id={ds.repo_id}",
            f"--root={ds.root}",
            f"--new_repo_id=local/{name}",
            f"--new_root={root}",
            "--operation.type=remove_feature",
            f"--operation.feature_names={json.dumps(drop)}",
        ]
        view = Dataset(root, f"local/{name}", ds.info, ds.record_command, ds.record_wall_s, ds.root)
        if self.cfg.dry_run:
            print(shlex.join(cmd))
            return view, sorted(keep)
        with _exclusive(ds.root.parent / f"{name}.lock"):
            if _read_json(marker) is None or not (root / "meta" / "info.json").exists():
                _move_aside(root)
                res = self._run(
                    cmd, self.work / "logs" / f"view_{name}.log", f"dataset view ({len(keep)} columns)"
                )
                if res.returncode != 0:
                    raise self._fail(f"lerobot-edit-dataset remove_feature on {ds.root}", res)
                _write_json(marker, {"command": shlex.join(cmd), "dropped": drop, "wall_s": res.wall_s})
        view.info = json.loads((root / "meta" / "info.json").read_text())
        view.view_command = shlex.join(cmd)
        return view, sorted(keep)

    # -- 2. training ------------------------------------------------------------------------------
    def train_command(
        self,
        run: RunSpec,
        ds: Dataset,
        out_dir: Path,
        steps: int,
        save_freq: int,
        log_freq: int,
        extra: list[str] = (),
    ) -> list[str]:
        p = run.preset
        cmd = [
            executable("lerobot-train"),
            f"--policy.type={p.policy_type}",
            *p.policy_args(),
            f"--policy.device={self.cfg.device}",
            "--policy.push_to_hub=false",
        ]
        if p.input_keys and ds.info.get("features"):
            feats = select_input_features(ds.info["features"], p.input_keys, p.exclude_input_keys)
            cmd.append(f"--policy.input_features={json.dumps(feats, separators=(',', ':'))}")
        elif p.input_keys:  # dry run before recording: show what will be selected
            cmd.append(
                f"--policy.input_features=<{p.input_keys} minus {p.exclude_input_keys}, from the dataset>"
            )
        train = {
            "batch_size": self.cfg.batch_size,
            "num_workers": self.cfg.num_workers,
            **p.train_overrides,
        }
        cmd += [
            f"--dataset.repo_id={ds.repo_id}",
            f"--dataset.root={ds.root}",
            f"--output_dir={out_dir}",
            f"--steps={steps}",
            f"--save_freq={save_freq}",
            f"--log_freq={log_freq}",
            f"--seed={run.seed}",
            "--env_eval_freq=0",
            "--wandb.enable=false",
            *[f"--{k}={cli_value(v)}" for k, v in train.items()],
            *self.cfg.train_args,
            *extra,
        ]
        return cmd

    def batch_size_for(self, run: RunSpec) -> int:
        return int(run.preset.train_overrides.get("batch_size", self.cfg.batch_size))

    def fixed_steps(self, run: RunSpec) -> int | None:
        """The protocol's fixed step count for this preset (``policy_train_steps``), if it lists one."""
        preset = run.preset
        if preset.label != preset.train_label and preset.label in self.cfg.policy_train_steps:
            raise ValueError(
                f"policy_train_steps lists {preset.label!r}, an evaluation-only preset: it trains nothing "
                f"of its own but is evaluated on {preset.train_label!r}'s training, so give the step count "
                f"under {preset.train_label!r} (found {self.cfg.policy_train_steps})"
            )
        steps = self.cfg.policy_train_steps.get(preset.train_label)
        return None if steps is None else int(steps)

    def wall_budget(self, run: RunSpec) -> float | None:
        """The wall-clock budget of this run: none for a preset with a fixed step count."""
        return None if self.fixed_steps(run) is not None else self.cfg.train_wall_s

    def step_budget(self, run: RunSpec, ds: Dataset) -> int | None:
        """Steps implied by train_steps / train_epochs (the smaller), None when neither is set."""
        if (fixed := self.fixed_steps(run)) is not None:
            return fixed
        options = []
        if self.cfg.train_steps:
            options.append(int(self.cfg.train_steps))
        if self.cfg.train_epochs:
            frames = int(ds.info.get("total_frames", 0)) or 1
            options.append(max(1, math.ceil(self.cfg.train_epochs * frames / self.batch_size_for(run))))
        return min(options) if options else None

    def calibrate(self, run: RunSpec, ds: Dataset, run_dir: Path) -> dict:
        """Measure steps/s and startup seconds with a short real lerobot-train run.

        Measured again whenever a training starts (never taken from an earlier, interrupted attempt):
        the machine's load then may differ, and a stale rate would size the run at half or twice its budget.
        """
        out = run_dir / "calibration"
        if out.exists():
            shutil.rmtree(out)
        n = max(4, int(self.cfg.calibration_steps))
        cmd = self.train_command(run, ds, out, n, 0, 1, ["--save_checkpoint=false"])
        marks: list[tuple[int, float]] = []

        def on_line(line: str, t: float):
            m = re.search(r"Training:.*?(\d+)/(\d+) \[", line)
            if m:
                marks.append((int(m.group(1)), t))

        res = self._run(
            cmd, run_dir / "calibration.log", f"calibrate {run.preset.label}", b"Training", on_line=on_line
        )
        if res.returncode != 0:
            raise self._fail(f"calibration training of {run.preset.label}", res)
        if self.cfg.dry_run:
            return {"steps_per_s": 1.0, "startup_s": 0.0, "wall_s": 0.0, "command": shlex.join(cmd)}
        marks = [m for m in marks if m[0] >= 1]
        first = next((m for m in marks if m[0] >= 2), None) or (marks[0] if marks else None)
        last = marks[-1] if marks else None
        if first is None or last is None or last[0] <= first[0]:
            # No usable tqdm marks (e.g. tqdm disabled): whole run / steps, a pessimistic estimate.
            rate, startup = n / res.wall_s, 0.0
        else:
            rate = (last[0] - first[0]) / max(1e-6, last[1] - first[1])
            startup = max(0.0, first[1] - first[0] / rate)
        # Startup also includes the exit (writing the final checkpoint): measure it from the wall.
        startup = max(startup, res.wall_s - n / rate)
        cal = {
            "steps_per_s": rate,
            "startup_s": startup,
            "steps": n,
            "wall_s": res.wall_s,
            "command": shlex.join(cmd),
        }
        _write_json(run_dir / "calibration.json", cal)
        shutil.rmtree(out, ignore_errors=True)
        return cal

    def resumable(self, run: RunSpec, ds: Dataset, run_dir: Path) -> tuple[dict, int, Path] | None:
        """(plan, step, checkpoint) when an interrupted training of exactly this run left a checkpoint.

        The plan (written before lerobot-train starts) holds the resolved steps and the command; a
        resume is only taken when the command this configuration builds now is the same, so a changed
        preset or protocol starts over instead of continuing someone else's run.
        """
        plan = _read_json(run_dir / "train_plan.json")
        if plan is None or self.cfg.dry_run:
            return None
        train_dir = run_dir / "train"
        expected = self.train_command(run, ds, train_dir, plan["steps"], plan["save_freq"], plan["log_freq"])
        ckpts = list_checkpoints(train_dir)
        if plan.get("command") != shlex.join(expected) or not ckpts:
            return None
        step, model = ckpts[-1]
        return plan, step, model

    def train_run_dir(self, run: RunSpec) -> Path:
        """Where the run's training lives (shared by a multitask protocol's runs)."""
        return self.work / "runs" / run.train_id(self.cfg.name)

    def finished_training(self, run: RunSpec) -> TrainOutcome | None:
        """The run's finished training (``train_done.json`` and its final checkpoint), None when there is
        none."""
        return _finished_training(self.train_run_dir(run))

    def train(self, run: RunSpec, ds: Dataset, run_dir: Path) -> TrainOutcome:
        """The finished training in ``run_dir``, made first if there is none. One harness process trains a
        folder at a time: the others (a multitask protocol's other tasks, an inference-only preset
        evaluated on its parent's training) wait for it and reuse what it made."""
        with _exclusive(run_dir.parent / f"{run_dir.name}.lock"):
            return _finished_training(run_dir) or self._train(run, ds, run_dir)

    def _train(self, run: RunSpec, ds: Dataset, run_dir: Path) -> TrainOutcome:
        train_dir = run_dir / "train"
        resume = self.resumable(run, ds, run_dir)
        if resume is not None:
            # An interrupted run (session end, crash, Ctrl-C): continue from its newest checkpoint with
            # LeRobot's own --resume, keeping its plan and budget. For our three policies the resumed run
            # matches the uninterrupted one (integration/lerobot_patches.py, tests/production/test_resume.py);
            # LeRobot's own policies may differ slightly (their data order restarts at the epoch).
            plan, resumed_from, model = resume
            steps, calibration, budget = plan["steps"], plan["calibration"], plan["budget"]
            cmd = [
                executable("lerobot-train"),
                f"--config_path={model / 'train_config.json'}",
                "--resume=true",
            ]
            commands = plan["commands"] = [*plan["commands"], shlex.join(cmd)]
            spent = float(plan.get("wall_s_spent", 0.0))
            print(f"{run.run_id(self.cfg.name)}: resuming from step {resumed_from} of {steps} ({model})")
        else:
            _move_aside(train_dir)
            resumed_from, spent = None, 0.0
            steps = self.step_budget(run, ds)
            wall_budget = self.wall_budget(run)
            if self.fixed_steps(run) is not None:
                budget = {"steps": steps, "epochs": None, "wall_s": None, "fixed": True}
            else:
                budget = {
                    "steps": self.cfg.train_steps,
                    "epochs": self.cfg.train_epochs,
                    "wall_s": wall_budget,
                }
            commands: list[str] = []
            calibration = None
            save_freq = int(self.cfg.save_freq)
            if wall_budget:
                calibration = self.calibrate(run, ds, run_dir)
                commands.append(calibration["command"])
                usable = max(0.0, wall_budget - calibration["startup_s"])
                wall_steps = max(1, int(usable * calibration["steps_per_s"]))
                steps = min(steps, wall_steps) if steps else wall_steps
            if not steps:
                raise BenchError("no training budget: set train_steps, train_epochs or train_wall_s")
            if save_freq <= 0 and (wall_budget or self.fixed_steps(run) is not None):
                save_freq = max(1, steps // 5)  # checkpoints for the hard stop and for resuming
            budget["resolved_steps"] = steps
            log_freq = max(1, min(int(self.cfg.log_freq), steps))
            cmd = self.train_command(run, ds, train_dir, steps, save_freq, log_freq)
            commands.append(shlex.join(cmd))
            plan = {
                "steps": steps,
                "save_freq": save_freq,
                "log_freq": log_freq,
                "command": shlex.join(cmd),
                "calibration": calibration,
                "budget": budget,
                "commands": commands,
                "commit": git_commit(),
            }
        # the watchdog's budget counts the wall time earlier attempts already used
        wall_budget = self.wall_budget(run)
        deadline = wall_budget * self.cfg.wall_tolerance - spent if wall_budget else None
        if deadline is not None:
            deadline = max(deadline, 60.0)
        plan["wall_s_spent"] = spent
        if not self.cfg.dry_run:
            _write_json(run_dir / "train_plan.json", plan)
        last_metrics: dict = {}
        last_saved = [0.0]

        def on_line(line: str, t: float):
            if " step:" in f" {line}" and "loss:" in line:
                last_metrics.clear()
                last_metrics.update(parse_train_metrics(line[line.find("step:") :]))
            if t - last_saved[0] > 30:  # so a resume after a kill knows how much budget is left
                last_saved[0] = t
                _write_json(run_dir / "train_plan.json", {**plan, "wall_s_spent": spent + t})

        if resumed_from is not None and resumed_from >= steps:  # killed after its last checkpoint was written
            res = CommandResult(0, 0.0, False, run_dir / "train.log")
        else:
            res = self._run(
                cmd,
                run_dir / "train.log",
                f"train {run.preset.label} {run.task} s{run.seed}",
                b"Training",
                on_line=on_line,
                deadline_s=deadline,
            )
        if self.cfg.dry_run:
            return TrainOutcome(
                train_dir / "checkpoints" / "last" / "pretrained_model", steps, 0.0, commands, budget=budget
            )
        ckpts = list_checkpoints(train_dir)
        if res.returncode != 0 and not res.interrupted:
            raise self._fail(f"lerobot-train of {run.run_id(self.cfg.name)}", res)
        if not ckpts:
            raise self._fail(f"lerobot-train of {run.run_id(self.cfg.name)} left no checkpoint", res)
        final_step, final = ckpts[-1]
        stopped = res.interrupted or final_step < steps
        wall = spent + res.wall_s
        outcome = TrainOutcome(
            final,
            final_step,
            wall,
            commands,
            stopped,
            calibration,
            dict(last_metrics),
            ckpts,
            budget,
            resumed_from,
            plan.get("commit"),
        )
        _write_json(
            run_dir / "train_done.json",
            {
                "checkpoint": str(final),
                "steps": final_step,
                "wall_s": wall,
                "commands": commands,
                "stopped_early": stopped,
                "calibration": calibration,
                "metrics": outcome.metrics,
                "budget": budget,
                "resumed_from_step": resumed_from,
                "commit": outcome.commit,
            },
        )
        return outcome

    # -- 3. evaluation ----------------------------------------------------------------------------
    def observe_rgb_args(self, run: RunSpec, checkpoint: Path) -> list[str]:
        """``--env.observe_rgb=false`` for a checkpoint that reads no RGB (its own config.json decides), in an
        env that has the option: the env skips its RGB pass, the rest of the observation is the same bytes
        (docs/speed.md). A protocol that sets the flag itself (env_args, eval_args) wins."""
        given = [*self.env_args(), *self.cfg.eval_args]
        if any(a == OBSERVE_RGB_FLAG or a.startswith(OBSERVE_RGB_FLAG + "=") for a in given):
            return []
        config = _read_json(Path(checkpoint) / "config.json")
        if config is None or checkpoint_reads_rgb(config) or not _env_has_option(run.env, "observe_rgb"):
            return []
        return [f"{OBSERVE_RGB_FLAG}=false"]

    def eval_command(self, run: RunSpec, checkpoint: Path, out_dir: Path, n_episodes: int) -> list[str]:
        return [
            executable("lerobot-eval"),
            f"--policy.path={checkpoint}",
            *run.preset.inference_args(),
            f"--policy.device={self.cfg.device}",
            f"--env.type={run.env}",
            f"--env.task={run.task}",
            *self.env_args(),
            *self.observe_rgb_args(run, checkpoint),
            f"--eval.n_episodes={n_episodes}",
            f"--eval.batch_size={min(self.cfg.eval_batch_size, n_episodes)}",
            f"--eval.use_async_envs={cli_value(self.cfg.eval_batch_size > 1)}",
            f"--seed={self.cfg.eval_seed_start}",
            f"--output_dir={out_dir}",
            *self.cfg.eval_args,
        ]

    def evaluate(
        self, run: RunSpec, checkpoint: Path, out_dir: Path, n_episodes: int, desc: str
    ) -> tuple[dict, str, float]:
        """(eval_info.json, command, wall seconds); reuses a finished evaluation."""
        cmd = self.eval_command(run, checkpoint, out_dir, n_episodes)
        info_path = out_dir / "eval_info.json"
        if info_path.exists():
            meta = _read_json(out_dir / "bench_eval.json") or {}
            return json.loads(info_path.read_text()), shlex.join(cmd), meta.get("wall_s", float("nan"))
        if self.cfg.dry_run:
            print(shlex.join(cmd))
            return {"overall": {"pc_success": 0.0, "n_episodes": n_episodes}}, shlex.join(cmd), 0.0
        _move_aside(out_dir)
        n_batches = math.ceil(n_episodes / max(1, min(self.cfg.eval_batch_size, n_episodes)))
        # Few batches: follow the steps of the rollout in progress, else the batches done.
        pattern = b"Running rollout" if n_batches <= 3 else b"Stepping through eval batches"
        res = self._run(cmd, out_dir.parent / f"{out_dir.name}.log", desc, pattern)
        if res.returncode != 0 or not info_path.exists():
            raise self._fail(f"lerobot-eval of {checkpoint}", res)
        _write_json(out_dir / "bench_eval.json", {"wall_s": res.wall_s, "command": shlex.join(cmd)})
        return json.loads(info_path.read_text()), shlex.join(cmd), res.wall_s

    # -- 4. one run -------------------------------------------------------------------------------
    def protocol_key(self, run: RunSpec) -> dict:
        """What must match for an existing result to count as this run (resume check)."""
        c = self.cfg
        return {
            "n_demos": c.n_demos,
            "demo_seed_start": c.demo_seed_start,
            "scene_flow": c.scene_flow,
            "train_steps": c.train_steps,
            "train_epochs": c.train_epochs,
            "train_wall_s": c.train_wall_s,
            "batch_size": self.batch_size_for(run),
            "n_eval_episodes": c.n_eval_episodes,
            "eval_seed_start": c.eval_seed_start,
            "env_args": list(c.env_args),
            "train_args": list(c.train_args),
            "policy_overrides": run.preset.policy_overrides,
            "curve_eval_episodes": c.curve_eval_episodes,
            "save_freq": c.save_freq,
            # only when listed, so adding a fixed count for one preset leaves the others' rows current
            **({"fixed_steps": self.fixed_steps(run)} if self.fixed_steps(run) is not None else {}),
            **({"train_tasks": list(run.train_tasks)} if run.train_tasks else {}),
            **(
                {"inference_overrides": run.preset.inference_overrides}
                if run.preset.inference_overrides
                else {}
            ),
        }

    def is_done(self, run: RunSpec) -> bool:
        existing = _read_json(self.result_path(run))
        current = _jsonable(self.protocol_key(run))
        return bool(existing) and not self.cfg.force and existing.get("protocol_key") == current

    def run_one(self, run: RunSpec) -> dict:
        t0 = time.monotonic()
        run_id = run.run_id(self.cfg.name)
        run_dir = self.work / "runs" / run_id
        ds = self.ensure_dataset(run.env, run.task)
        self.check_seeds(ds)
        source = self.ensure_merged_dataset(run.env, list(run.train_tasks)) if run.train_tasks else ds
        train_ds, kept = self.training_view(source, run.preset)
        # multitask: one training shared by the tasks' runs (the first trains, the others reuse it)
        outcome = self.train(run, train_ds, self.train_run_dir(run))
        info, eval_cmd, eval_wall = self.evaluate(
            run,
            outcome.checkpoint,
            run_dir / "eval",
            self.cfg.n_eval_episodes,
            f"eval {run.preset.label} {run.task} ({self.cfg.n_eval_episodes} ep)",
        )
        overall = info.get("overall", {})
        records = [self.ensure_dataset(run.env, t) for t in run.train_tasks] if run.train_tasks else [ds]
        commands = (
            [d.record_command for d in records if d.record_command]
            + ([source.merge_command] if source.merge_command else [])
            + ([train_ds.view_command] if train_ds.view_command else [])
            + outcome.commands
            + [eval_cmd]
        )

        curve = []
        if self.cfg.curve_eval_episodes > 0:
            for step, ckpt in outcome.checkpoints:
                if ckpt == outcome.checkpoint:
                    continue
                c_info, c_cmd, _ = self.evaluate(
                    run,
                    ckpt,
                    run_dir / f"eval_step{step:08d}",
                    self.cfg.curve_eval_episodes,
                    f"curve eval step {step}",
                )
                commands.append(c_cmd)
                curve.append(
                    {
                        "step": step,
                        "success_rate": _rate(c_info),
                        "n_episodes": c_info["overall"].get("n_episodes"),
                    }
                )
            curve.append(
                {"step": outcome.steps, "success_rate": _rate(info), "n_episodes": overall.get("n_episodes")}
            )

        per_episode = [ep for t in info.get("per_task", []) for ep in _episodes(t)]
        eval_commit = git_commit()
        row = {
            "kind": "success",
            "schema_version": SCHEMA_VERSION,
            "run_id": run_id,
            "policy": run.preset.policy_type,
            "variant": run.preset.variant,
            "config": run.preset.config,
            "policy_label": run.preset.label,
            "env": run.env,
            "task": run.task,
            "preset": self.cfg.name,
            "seed": run.seed,
            "n_demos": self.cfg.n_demos,
            "demo_seeds": ds.recording.get("episode_seeds")
            or [self.cfg.demo_seed_start, self.cfg.demo_seed_start + self.cfg.n_demos - 1],
            "demo_acceptance_rate": ds.recording.get("acceptance_rate"),
            "n_eval_episodes": int(overall.get("n_episodes", self.cfg.n_eval_episodes)),
            "eval_seeds": [self.cfg.eval_seed_start, self.cfg.eval_seed_start + self.cfg.n_eval_episodes - 1],
            "eval_seeds_note": "lerobot-eval --seed=S gives episode k the env seed S + k",
            "success_rate": _rate(info),
            "avg_sum_reward": overall.get("avg_sum_reward"),
            "avg_max_reward": overall.get("avg_max_reward"),
            "episode_successes": per_episode or None,
            "train_steps": outcome.steps,
            "train_wall_s": round(outcome.wall_s, 2),
            "train_budget": outcome.budget,
            "stopped_early": outcome.stopped_early,
            "resumed_from_step": outcome.resumed_from,
            "calibration": outcome.calibration,
            "batch_size": self.batch_size_for(run),
            "train_metrics": outcome.metrics,
            "eval_wall_s": round(eval_wall, 2) if eval_wall == eval_wall else None,
            "eval_s_per_episode": overall.get("eval_ep_s"),
            "record_wall_s": round(ds.record_wall_s, 2) if ds.record_wall_s else None,
            "run_wall_s": round(time.monotonic() - t0, 2),
            "curve": curve or None,
            "dataset": {
                "repo_id": ds.repo_id,
                "train_repo_id": train_ds.repo_id,
                "train_columns": kept,
                "total_episodes": source.info.get("total_episodes"),
                "total_frames": source.info.get("total_frames"),
                "fps": ds.info.get("fps"),
            },
            "train_tasks": list(run.train_tasks) or None,  # multitask: the tasks the one policy learned
            "videos": [repo_relative(p) for p in overall.get("video_paths", [])][:3],
            "device": self.cfg.device,
            "num_threads": self.cfg.num_threads or None,
            "allocator": describe(self.allocator_library),
            "protocol_key": _jsonable(self.protocol_key(run)),
            # the training's commit: a --force re-run that reuses a finished training must not relabel it
            "commit": outcome.commit or eval_commit,
            "eval_commit": eval_commit,
            "machine": machine_info(),
            "versions": package_versions(),
            "created": dt.datetime.now().astimezone().isoformat(timespec="seconds"),
            "commands": commands,
        }
        if not self.cfg.dry_run:
            write_result(row, self.result_path(run))
        return row

    def run_all(self) -> list[dict]:
        runs = plan_runs(self.cfg)
        rows = []
        for i, run in enumerate(runs, 1):
            rid = run.run_id(self.cfg.name)
            if self.is_done(run):
                print(f"[{i}/{len(runs)}] {rid}: done, skipping ({self.result_path(run)})")
                rows.append(_read_json(self.result_path(run)))
                continue
            print(f"[{i}/{len(runs)}] {rid}")
            row = self.run_one(run)
            print(
                f"[{i}/{len(runs)}] {rid}: success {row['success_rate']:.2f} over {row['n_eval_episodes']} "
                f"episodes after {row['train_steps']} steps ({row['train_wall_s']:.0f} s training)"
            )
            rows.append(row)
        return rows


def _rate(info: dict) -> float:
    pc = info.get("overall", {}).get("pc_success")
    if pc is None or pc != pc:
        raise BenchError(f"eval_info.json has no overall pc_success: {list(info.get('overall', {}))}")
    return round(float(pc) / 100.0, 6)


def _episodes(task_info: dict) -> list:
    m = task_info.get("metrics", {})
    return [bool(s) for s in m.get("successes", [])]


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=str))
