"""What the three policies add to LeRobot's `PreTrainedPolicy`: strict loading and a model card.

LeRobot 0.6.1 loads `model.safetensors` with ``strict=False`` and only logs what did not match, so a
renamed, dropped or resized parameter silently stays randomly initialised and the policy "loads"
fine. `FlowPolicyPretrained` checks the file against the model built from ``config.json`` first and
refuses to load on any difference, naming the file and the keys.

`push_model_to_hub` (called by ``lerobot-train --policy.push_to_hub=true``) writes LeRobot's model
card; ours keeps that card (license, tags, ``library_name: lerobot``, dataset and training tables)
and adds the policy type, the paper, the exact ``lerobot-train`` command and how to load the plugin.

Mix it in before LeRobot's base: ``class XPolicy(FlowPolicyPretrained, PreTrainedPolicy)`` with a
``paper = PaperInfo(...)`` class attribute. (It cannot subclass `PreTrainedPolicy` itself: LeRobot's
``__init_subclass__`` demands ``config_class`` and ``name`` on every subclass, abstract or not.)
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import draccus
import torch
from safetensors import safe_open

from lerobot_flowpolicies._version import __version__
from lerobot_flowpolicies.integration.recording import RECORDING_META, env_config_from_recording

if TYPE_CHECKING:
    from huggingface_hub import ModelCard
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

PLUGIN_DIST = "lerobot_policy_flowpolicies"
# How many keys of each kind a mismatch error lists before "(+N more)".
SHOWN_KEYS = 5


# ---------------------------------------------------------------------------------------------
# paper facts (one per policy class)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PaperInfo:
    """The method a policy implements, as the model card and its citation name it."""

    title: str
    authors: tuple[str, ...]
    year: int
    arxiv_id: str

    @property
    def url(self) -> str:
        return f"https://arxiv.org/abs/{self.arxiv_id}"

    @property
    def short_authors(self) -> str:
        last = self.authors[0].split()[-1]
        return f"{last} et al." if len(self.authors) > 1 else last

    def bibtex(self) -> str:
        key = f"{self.authors[0].split()[-1].lower()}{self.year}_{self.arxiv_id.replace('.', '_')}"
        return (
            f"@article{{{key},\n"
            f"    title = {{{self.title}}},\n"
            f"    author = {{{' and '.join(self.authors)}}},\n"
            f"    journal = {{arXiv preprint arXiv:{self.arxiv_id}}},\n"
            f"    year = {{{self.year}}}\n"
            "}"
        )


# ---------------------------------------------------------------------------------------------
# strict loading
# ---------------------------------------------------------------------------------------------
class CheckpointMismatchError(RuntimeError):
    """`model.safetensors` does not hold exactly the tensors of the model built from `config.json`."""


def _listing(items: list[str]) -> str:
    shown = ", ".join(items[:SHOWN_KEYS])
    return shown + (f" (+{len(items) - SHOWN_KEYS} more)" if len(items) > SHOWN_KEYS else "")


def checkpoint_mismatches(model: torch.nn.Module, model_file: str | Path) -> dict[str, list]:
    """Missing keys, unexpected keys and shape mismatches between a safetensors file and a model.

    Reads only the file's header (names and shapes). A model tensor reachable under several names
    (tied weights) is stored once by `safetensors.torch.save_model`; any of its names counts.
    """
    with safe_open(str(model_file), framework="pt") as f:
        stored = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118 (safe_open has no __iter__)
    expected = model.state_dict()
    aliases: dict[tuple, list[str]] = {}
    for name, t in expected.items():
        if t.device.type != "meta" and t.numel():
            aliases.setdefault(
                (t.untyped_storage().data_ptr(), t.storage_offset(), t.shape, t.stride()), []
            ).append(name)
    alias_of = {n: names for names in aliases.values() for n in names}
    missing = [k for k in expected if k not in stored and not any(a in stored for a in alias_of.get(k, ()))]
    unexpected = [k for k in stored if k not in expected]
    shapes = [
        (k, stored[k], tuple(expected[k].shape))
        for k in expected
        if k in stored and stored[k] != tuple(expected[k].shape)
    ]
    return {"missing": missing, "unexpected": unexpected, "shape": shapes}


def check_checkpoint_matches(model: torch.nn.Module, model_file: str | Path, policy_type: str) -> None:
    """Raise `CheckpointMismatchError` unless every model tensor is in the file with its shape, and nothing else."""
    found = checkpoint_mismatches(model, model_file)
    if not any(found.values()):
        return
    lines = [f"{model_file} does not match the {policy_type!r} model built from its config.json:"]
    if found["missing"]:
        lines.append(
            f"  {len(found['missing'])} missing key(s) (in the model, not in the file): {_listing(found['missing'])}"
        )
    if found["unexpected"]:
        lines.append(
            f"  {len(found['unexpected'])} unexpected key(s) (in the file, not in the model): {_listing(found['unexpected'])}"
        )
    if found["shape"]:
        shapes = [f"{k}: file {list(s)} vs model {list(m)}" for k, s, m in found["shape"]]
        lines.append(f"  {len(shapes)} shape mismatch(es): {_listing(shapes)}")
    lines.append(
        "Nothing was loaded (LeRobot's non-strict load would have left these parameters randomly initialised). "
        "The checkpoint was written by a different version of the policy code, or config.json was edited: "
        "load it with the code and config that wrote it."
    )
    raise CheckpointMismatchError("\n".join(lines))


# ---------------------------------------------------------------------------------------------
# the training command for the card
# ---------------------------------------------------------------------------------------------
TRAIN_SCRIPT_NAMES = ("lerobot-train", "lerobot_train.py", "lerobot_train")
# Top-level fields a rerun should not copy: per-run paths/names, and what validate() fills in from
# the policy presets (optimizer, scheduler) or from --config_path (checkpoint_path).
_RUN_FIELDS = {
    "policy",
    "reward_model",
    "dataset",
    "env",
    "output_dir",
    "job_name",
    "resume",
    "checkpoint_path",
    "optimizer",
    "scheduler",
}
# Policy fields make_policy fills from the dataset.
_FILLED_POLICY_FIELDS = {"input_features", "output_features", "pretrained_path"}
# Env fields its __post_init__ derives from the others.
_DERIVED_ENV_FIELDS = {"features", "features_map"}


def _cli_value(value: Any) -> str:
    encoded = draccus.encode(value)
    if isinstance(encoded, bool):
        return "true" if encoded else "false"
    if encoded is None:
        return "null"
    if isinstance(encoded, (list, dict)):
        return json.dumps(encoded, separators=(",", ":"))
    return str(encoded)


def _default_of(obj: Any) -> Any:
    try:
        return type(obj)()
    except Exception:  # noqa: BLE001  (a class with required fields has no default: list every field)
        return None


def _override_args(prefix: str, obj: Any, default: Any, skip: set[str] = frozenset()) -> list[str]:
    """`--prefix.field=value` for every field of a config dataclass that differs from `default`."""
    args = []
    for f in dataclasses.fields(obj):
        if not f.init or f.name.startswith("_") or f.name in skip:
            continue
        value = getattr(obj, f.name)
        base = getattr(default, f.name, dataclasses.MISSING) if default is not None else dataclasses.MISSING
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            if isinstance(value, draccus.ChoiceRegistry) and (
                base is dataclasses.MISSING or type(base) is not type(value)
            ):
                args.append(f"--{name}.type={type(value).get_choice_name(type(value))}")
                base = _default_of(value)
            elif base is dataclasses.MISSING or base is None:
                base = _default_of(value)
            args += _override_args(f"{name}.", value, base)
        elif base is dataclasses.MISSING or draccus.encode(value) != draccus.encode(base):
            args.append(f"--{name}={_cli_value(value)}")
    return args


def _env_args(env) -> list[str]:
    """The env's type and task (always: a default task is easy to miss), then its non-default fields."""
    overrides = _override_args("env.", env, _default_of(env), skip=_DERIVED_ENV_FIELDS | {"task"})
    return [f"--env.type={env.type}", f"--env.task={env.task}", *overrides]


def reconstruct_train_args(cfg: TrainPipelineConfig) -> list[str]:
    """`lerobot-train` arguments that rebuild `cfg`: dataset, env and policy choice, then every non-default field."""
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    args = [f"--dataset.repo_id={cfg.dataset.repo_id}"]
    args += _override_args(
        "dataset.", cfg.dataset, DatasetConfig(repo_id=cfg.dataset.repo_id), skip={"repo_id"}
    )
    if cfg.env is not None:
        args += _env_args(cfg.env)
    policy = cfg.policy
    if policy.pretrained_path:
        args.append(f"--policy.path={policy.pretrained_path}")
    else:
        args.append(f"--policy.type={policy.type}")
    args += _override_args("policy.", policy, _default_of(policy), skip=_FILLED_POLICY_FIELDS)
    args += _override_args("", cfg, TrainPipelineConfig(dataset=cfg.dataset), skip=_RUN_FIELDS)
    return args


def training_command(
    cfg: TrainPipelineConfig | None, argv: list[str] | None = None
) -> tuple[str | None, str]:
    """The `lerobot-train` command line behind a push, and where it came from.

    Inside `lerobot-train` (console script, ``python -m lerobot.scripts.lerobot_train`` or
    ``accelerate launch``) that is `sys.argv` verbatim; otherwise it is rebuilt from the config.
    """
    argv = sys.argv if argv is None else argv
    if argv and Path(argv[0]).name in TRAIN_SCRIPT_NAMES:
        args, source = list(argv[1:]), "the command line as run"
    elif cfg is not None and cfg.policy is not None:
        args, source = reconstruct_train_args(cfg), "rebuilt from the training config"
    else:
        return None, "unknown"
    return " \\\n  ".join(["lerobot-train", *(shlex.quote(a) for a in args)]), source


# ---------------------------------------------------------------------------------------------
# the model card
# ---------------------------------------------------------------------------------------------
def _eval_env_args(cfg: TrainPipelineConfig | None, dataset_meta: LeRobotDatasetMetadata | None) -> str:
    """`--env.*` for lerobot-eval: the training env if one was set, else the env that recorded the dataset."""
    if cfg is not None and cfg.env is not None:
        return " ".join(shlex.quote(a) for a in _env_args(cfg.env))
    root = getattr(dataset_meta, "root", None)
    if root is not None:
        meta_file = Path(root) / RECORDING_META
        if meta_file.is_file():
            env = env_config_from_recording(json.loads(meta_file.read_text()))
            return " ".join(shlex.quote(a) for a in _env_args(env))
    return "--env.type=<metaworld_3d|aloha_3d> --env.task=<task>"


def _insert_after_title(text: str, section: str) -> str:
    lines = text.split("\n")
    for i, line in enumerate(lines):
        if line.startswith("# "):
            return "\n".join([*lines[: i + 1], "", section, *lines[i + 1 :]])
    return section + "\n" + text


class FlowPolicyPretrained:
    """Mixin for the three policies: strict `from_pretrained` and a model card with the paper and command."""

    paper: ClassVar[PaperInfo]

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if not isinstance(getattr(cls, "paper", None), PaperInfo):
            raise TypeError(f"{cls.__name__} must define `paper = PaperInfo(...)` (the model card names it)")

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """LeRobot's loader (device mapping, safetensors), after checking the file matches the model exactly.

        `strict` is ignored: LeRobot passes False by default, which is the silent failure this prevents.
        """
        check_checkpoint_matches(model, model_file, cls.name)
        return super()._load_as_safetensor(model, model_file, map_location, True)

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg: TrainPipelineConfig | None = None,
        dataset_meta: LeRobotDatasetMetadata | None = None,
    ) -> ModelCard:
        """LeRobot's card (metadata validated by the Hub), with our section under the title and the paper's BibTeX."""
        tags = sorted(set(tags or []) | {"lerobot-flowpolicies", "3d", f"arxiv:{self.paper.arxiv_id}"})
        card = super().generate_model_card(
            dataset_repo_id, model_type, license, tags, cfg=cfg, dataset_meta=dataset_meta
        )
        card.text = _insert_after_title(
            card.text, self._card_section(dataset_repo_id, model_type, cfg, dataset_meta)
        )
        card.text += f"\nThe method:\n\n```bibtex\n{self.paper.bibtex()}\n```\n"
        return card

    def _card_section(self, dataset_repo_id, model_type, cfg, dataset_meta) -> str:
        paper, cls = self.paper, type(self)
        repo_id = getattr(self.config, "repo_id", None) or "<hf_user>/<policy_repo_id>"
        command, source = training_command(cfg)
        size = ""
        if dataset_meta is not None:
            size = f" ({dataset_meta.total_episodes} episodes, {dataset_meta.total_frames} frames)"
        out = [
            f"**`--policy.type={model_type}`**: {paper.title} ({paper.short_authors}, {paper.year}, "
            f"[arXiv:{paper.arxiv_id}]({paper.url})), implemented as a LeRobot plugin "
            f"(`{PLUGIN_DIST}` {__version__}, class `{cls.__module__}.{cls.__name__}`).",
            "",
            f"- **Policy type:** `{model_type}`",
            f"- **Paper:** [{paper.title}]({paper.url}), {', '.join(paper.authors)} ({paper.year})",
            f"- **Dataset:** `{dataset_repo_id}`{size}",
            "",
            "### Load it",
            "",
            f"Install the plugin (distribution `{PLUGIN_DIST}`, e.g. `pip install -e .` in its repository) next to "
            "LeRobot 0.6.1; `lerobot-eval`, `lerobot-train` and `lerobot-record` discover it on their own:",
            "",
            "```bash",
            f"lerobot-eval --policy.path={repo_id} {_eval_env_args(cfg, dataset_meta)} --eval.n_episodes=10",
            "```",
            "",
            "From Python, import the plugin first (it registers the policy types, their processor steps and "
            "the 3D envs):",
            "",
            "```python",
            "import lerobot_flowpolicies  # registers 3dfdp, 3dfa, h3dp, metaworld_3d, aloha_3d",
            "from lerobot.policies.factory import make_pre_post_processors",
            f"from {cls.__module__} import {cls.__name__}",
            "",
            f'policy = {cls.__name__}.from_pretrained("{repo_id}")',
            f'preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path="{repo_id}")',
            "```",
            "",
            "Loading is strict: if `model.safetensors` does not hold exactly the parameters of the model that "
            "`config.json` describes (a key renamed, missing or of another shape), `from_pretrained` raises "
            "and names them instead of leaving them random.",
            "",
        ]
        if command is not None:
            out += [
                "### Training command",
                "",
                f"This checkpoint was trained with ({source}):",
                "",
                "```bash",
                command,
                "```",
                "",
                "`train_config.json` in this repository is the full resolved configuration.",
                "",
            ]
        return "\n".join(out)
