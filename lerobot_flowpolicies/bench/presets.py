"""Policy presets: a policy type, or a `configs/policies/<name>.json` file of `--policy.<field>` overrides.

Preset file format (flat JSON object; documented in configs/README.md):

- every ordinary key ``k: v`` becomes ``--policy.k=v`` for lerobot-train (lists/dicts as JSON,
  ``null``/``true``/``false`` as such);
- reserved keys: ``policy_type`` (alias ``type``; defaults to the file-name stem before the first
  ``_``, so ``3dfdp_cpu.json`` -> ``3dfdp``), ``variant`` (ablation name or null), ``train`` (dict of
  top-level lerobot-train overrides such as ``batch_size``), ``input_keys`` / ``exclude_input_keys``
  (glob patterns selecting dataset features to pass as ``--policy.input_features``, for built-in
  policies that cannot prune their inputs themselves), ``dataset_keys`` (glob patterns of the
  dataset columns the policy reads in training, inputs and training-only labels; the harness trains
  on a copy without the other columns, which LeRobot would otherwise decode for every sample),
  ``extends`` (the name of another preset in the same folder: its keys are the starting point, this
  file's keys override them, ``train`` merged key by key; an ablation then lists only what it
  changes), ``inference`` (``--policy.<field>`` overrides given to lerobot-eval only, such as fewer
  sampling steps: a preset that changes nothing else of its ``extends`` parent is evaluated on the
  parent's training instead of training a copy of it), and any key starting with ``_`` (comments).
"""

from __future__ import annotations

import fnmatch
import json
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_flowpolicies.bench.extends import read_extending_json
from lerobot_flowpolicies.bench.machine import REPO_ROOT, repo_relative
from lerobot_flowpolicies.bench.shipped import configs_root, shipped_path

PRESET_DIR = configs_root() / "policies"
RESERVED_KEYS = {
    "policy_type",
    "type",
    "variant",
    "train",
    "input_keys",
    "exclude_input_keys",
    "dataset_keys",
    "extends",
    "inference",
}


@dataclass
class PolicyPreset:
    """A resolved policy spec: what to pass to lerobot-train and what to record in the result row."""

    spec: str  # what the user wrote
    policy_type: str
    label: str  # short name for tables / run ids (preset stem or type)
    config: str  # preset file path relative to the repo, or the bare policy type
    variant: str | None = None
    policy_overrides: dict = field(default_factory=dict)
    train_overrides: dict = field(default_factory=dict)
    input_keys: list[str] | None = None
    exclude_input_keys: list[str] = field(default_factory=list)
    dataset_keys: list[str] | None = None
    path: Path | None = None
    # lerobot-eval only (the preset's ``inference`` key); the training is the one named by train_label
    inference_overrides: dict = field(default_factory=dict)
    # whose training this preset evaluates: its own label, or the parent's for an inference-only variant
    train_label: str = ""

    def __post_init__(self):
        self.train_label = self.train_label or self.label

    def policy_args(self) -> list[str]:
        return [f"--policy.{k}={cli_value(v)}" for k, v in self.policy_overrides.items()]

    def inference_args(self) -> list[str]:
        return [f"--policy.{k}={cli_value(v)}" for k, v in self.inference_overrides.items()]

    def training_fields(self) -> tuple:
        """What lerobot-train is given: two presets equal here train the same policy."""
        return (
            self.policy_type,
            self.policy_overrides,
            self.train_overrides,
            self.input_keys,
            self.exclude_input_keys,
            self.dataset_keys,
        )


def cli_value(value) -> str:
    """Render a JSON value the way draccus parses it on the command line."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(value, separators=(",", ":"))
    return str(value)


def resolve_preset(spec: str, preset_dir: Path = PRESET_DIR) -> PolicyPreset:
    """'diffusion' (a type), 'diffusion_cpu' (configs/policies/diffusion_cpu.json) or a path to a JSON file."""
    spec = str(spec).strip()
    path = None
    candidate = Path(spec)
    if candidate.suffix == ".json":
        path = (
            candidate
            if candidate.is_absolute() or candidate.exists()
            else (shipped_path(candidate) or REPO_ROOT / candidate)
        )
        if not path.exists():
            raise FileNotFoundError(f"policy preset file {spec!r} not found (looked at {path})")
    elif (preset_dir / f"{spec}.json").exists():
        path = preset_dir / f"{spec}.json"
    if path is None:
        if "/" in spec or spec.endswith("_cpu"):
            available = sorted(p.stem for p in preset_dir.glob("*.json")) if preset_dir.exists() else []
            raise FileNotFoundError(
                f"policy preset {spec!r} not found in {preset_dir}; available presets: {available}; "
                "or pass a policy type such as 'diffusion'"
            )
        return PolicyPreset(spec=spec, policy_type=spec, label=spec, config=spec)
    return load_preset_file(path, spec)


def load_preset_file(path: Path, spec: str | None = None) -> PolicyPreset:
    raw = read_extending_json(Path(path), "policy preset")
    policy_type = raw.get("policy_type", raw.get("type")) or Path(path).stem.split("_")[0]
    train = raw.get("train", {}) or {}
    if not isinstance(train, dict):
        raise ValueError(
            f"policy preset {path}: 'train' must be an object of lerobot-train overrides, found {train!r}"
        )
    input_keys = raw.get("input_keys")
    if input_keys is not None and (not isinstance(input_keys, list) or not input_keys):
        raise ValueError(
            f"policy preset {path}: 'input_keys' must be a non-empty list of glob patterns, found {input_keys!r}"
        )
    dataset_keys = raw.get("dataset_keys")
    if dataset_keys is not None and (not isinstance(dataset_keys, list) or not dataset_keys):
        raise ValueError(
            f"policy preset {path}: 'dataset_keys' must be a non-empty list of glob patterns, found {dataset_keys!r}"
        )
    inference = raw.get("inference", {}) or {}
    if not isinstance(inference, dict):
        raise ValueError(
            f"policy preset {path}: 'inference' must be an object of lerobot-eval --policy overrides, "
            f"found {inference!r}"
        )
    overrides = {k: v for k, v in raw.items() if k not in RESERVED_KEYS and not k.startswith("_")}
    preset = PolicyPreset(
        spec=spec or str(path),
        policy_type=str(policy_type),
        label=Path(path).stem,
        config=repo_relative(path),
        variant=raw.get("variant"),
        policy_overrides=overrides,
        train_overrides=dict(train),
        input_keys=input_keys,
        exclude_input_keys=list(raw.get("exclude_input_keys", []) or []),
        dataset_keys=dataset_keys,
        path=Path(path),
        inference_overrides=dict(inference),
    )
    if inference and raw.get("extends"):
        parent = load_preset_file(Path(path).parent / f"{raw['extends']}.json")
        if parent.training_fields() == preset.training_fields():
            preset.train_label = parent.train_label
    return preset


def select_input_features(dataset_features: dict, include: list[str], exclude: list[str]) -> dict:
    """Policy features (JSON-ready) of the dataset keys matching ``include`` and not ``exclude``.

    ``dataset_features`` is ``meta/info.json``'s ``features``; shapes come out channel-first exactly
    as LeRobot's ``dataset_to_policy_features`` makes them.
    """
    from lerobot.utils.feature_utils import dataset_to_policy_features

    policy_features = dataset_to_policy_features(dataset_features)
    chosen = {}
    for key, ft in policy_features.items():
        if key == "action" or not any(fnmatch.fnmatchcase(key, p) for p in include):
            continue
        if any(fnmatch.fnmatchcase(key, p) for p in exclude):
            continue
        chosen[key] = {"type": ft.type.value, "shape": list(ft.shape)}
    if not chosen:
        raise ValueError(
            f"no dataset feature matches input_keys={include} (exclude={exclude}); "
            f"dataset features: {sorted(policy_features)}"
        )
    return chosen
