"""`flowpolicies-bench flags`: its output, split the way the shell splits an unquoted `$(...)`, parses as
lerobot-train's config for every shipped preset and for every documented command that uses it.

lerobot-train's ``--help`` exits before parsing (``lerobot.configs.parser.wrap``), so the tests parse the
words with draccus into ``TrainPipelineConfig`` as lerobot-train does. The splitting is done by bash
itself: an unquoted substitution splits on whitespace, globs, and keeps quote characters literally,
which is neither ``str.split`` nor ``shlex.split``.
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
from pathlib import Path

import pytest

from lerobot_flowpolicies.bench import cli
from lerobot_flowpolicies.bench.machine import REPO_ROOT
from lerobot_flowpolicies.bench.presets import PRESET_DIR, resolve_preset
from tests.conftest import run_cli

# The columns a metaworld_3d recording has that the baselines' input_keys select from.
FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [4], "names": None},
    "observation.point_cloud": {"dtype": "float32", "shape": [1024, 6], "names": None},
    "observation.images.corner2": {
        "dtype": "video",
        "shape": [128, 128, 3],
        "names": ["height", "width", "channels"],
    },
    "observation.images.corner2_depth": {
        "dtype": "video",
        "shape": [128, 128, 1],
        "names": ["height", "width", "channels"],
    },
    "action": {"dtype": "float32", "shape": [4], "names": None},
}
DOCUMENTED = [
    REPO_ROOT / "README.md",
    REPO_ROOT / "configs" / "README.md",
    *sorted((REPO_ROOT / "docs").glob("**/*.md")),
]
FLAGS_CALL = re.compile(r"\$\(flowpolicies-bench flags ([^)]*)\)")
FLAGS_MENTION = re.compile(r"flowpolicies-bench flags ([\w./-]+)")


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("flags_dataset")
    (root / "meta").mkdir()
    (root / "meta" / "info.json").write_text(json.dumps({"features": FEATURES}))
    return root


def flags_output(capsys, *args: str) -> str:
    assert cli.main(["flags", *args]) == 0, capsys.readouterr().err
    return capsys.readouterr().out.strip()


def shell_words(outputs: list[str], cwd: Path) -> list[list[str]]:
    """Each string as bash splits an unquoted ``$(printf %s "$s")`` (one bash process for all of them)."""
    script = 'for f in "$@"; do printf "%s\\0" $(cat "$f"); printf "\\n"; done'
    files = []
    for i, text in enumerate(outputs):
        files.append(cwd / f"out{i}.txt")
        files[-1].write_text(text + "\n")
    done = subprocess.run(
        ["bash", "-c", script, "bash", *map(str, files)], cwd=cwd, capture_output=True, text=True, check=True
    )
    return [[w for w in line.split("\0") if w] for line in done.stdout.split("\n")[:-1]]


def plain(value):
    """A parsed config value as JSON has it (tuples as lists, enums as their values)."""
    return json.loads(json.dumps(value, default=lambda o: getattr(o, "value", str(o))))


def parse_train_config(words: list[str]):
    """lerobot-train's own parse of its flags (raises on an unrecognised or badly typed flag)."""
    import draccus
    import lerobot.policies  # noqa: F401  (registers LeRobot's own policy types, as lerobot-train's imports do)
    from lerobot.configs.train import TrainPipelineConfig

    try:
        return draccus.parse(config_class=TrainPipelineConfig, args=words)
    except SystemExit as e:  # argparse's "unrecognized arguments"
        raise AssertionError(f"lerobot-train rejects {words} (exit {e.code}); see the captured stderr") from e


def documented_flag_calls() -> list[tuple[str, str, list[str]]]:
    """(file:line, the `flags` arguments, the rest of a `lerobot-train $(...)` command) in README and docs.

    A call whose preset is a placeholder (``<preset>``) shows a shape, not a command, and is left out.
    """
    calls = []
    for path in DOCUMENTED:
        text = path.read_text().replace("\\\n", " ")  # shell line continuations
        for lineno, line in enumerate(text.splitlines(), 1):
            for m in FLAGS_CALL.finditer(line):
                if m.group(1).startswith("<"):
                    continue
                rest = []
                train = re.search(r"lerobot-train\s+" + re.escape(m.group(0)) + r"(.*?)(?:`|$)", line)
                if train:
                    rest = shlex.split(train.group(1))
                calls.append((f"{path.relative_to(REPO_ROOT)}:{lineno}", m.group(1), rest))
    return calls


def parse_policy_flags(policy_type: str, words: list[str]):
    """The ``--policy.*`` words parsed by the policy's own config class (what lerobot-train does for them,
    at a tenth of the cost of building its whole parser)."""
    import draccus
    import lerobot.policies  # noqa: F401
    from lerobot.configs.policies import PreTrainedConfig

    cls = PreTrainedConfig.get_choice_class(policy_type)
    args = [
        w.replace("--policy.", "--", 1)
        for w in words
        if w.startswith("--policy.") and w != f"--policy.type={policy_type}"
    ]
    try:
        return draccus.parse(config_class=cls, args=args)
    except SystemExit as e:
        raise AssertionError(f"{cls.__name__} rejects {args} (exit {e.code}); see the captured stderr") from e


def test_every_shipped_preset_survives_an_unquoted_substitution(capsys, dataset_root, tmp_path):
    presets = sorted(p.stem for p in PRESET_DIR.glob("*.json"))
    assert {"3dfa_cpu", "3dfdp_cpu", "h3dp_cpu_sample", "diffusion_cpu"} <= set(presets)
    outputs = [flags_output(capsys, name, f"--dataset_root={dataset_root}") for name in presets]
    whole_parse_done = set()
    for name, out, words in zip(presets, outputs, shell_words(outputs, tmp_path), strict=True):
        assert words == out.split(" "), f"{name}: the shell split {out!r} into {words}"
        assert all(re.match(r"--[\w.]+=", w) for w in words), f"{name}: not all flags: {words}"
        preset = resolve_preset(name)
        policy = parse_policy_flags(preset.policy_type, words)
        for key, value in preset.policy_overrides.items():
            got = plain(getattr(policy, key))
            assert got == value, f"{name}: --policy.{key} parsed as {got!r}, preset says {value!r}"
        if preset.input_keys:
            assert sorted(policy.input_features) == ["observation.images.corner2", "observation.state"]
            assert tuple(policy.input_features["observation.images.corner2"].shape) == (3, 128, 128)
        # lerobot-train's whole parse once per policy type and set of top-level overrides
        shape = (preset.policy_type, tuple(sorted(preset.train_overrides)))
        if shape not in whole_parse_done:
            whole_parse_done.add(shape)
            cfg = parse_train_config([*words, "--dataset.repo_id=local/x"])
            assert cfg.policy.type == preset.policy_type
            for key, value in preset.train_overrides.items():
                assert getattr(cfg, key) == value, f"{name}: --{key}"


def test_documented_flag_commands_run_as_written(capsys, dataset_root, tmp_path):
    """Every `$(flowpolicies-bench flags ...)` in README.md, configs/README.md and docs/ parses as written."""
    calls = documented_flag_calls()
    outputs = []
    for where, args, _ in calls:
        words = args.split()
        # a placeholder dataset root (DIR, <name>) stands for a recorded dataset
        words = [f"--dataset_root={dataset_root}" if w.startswith("--dataset_root=") else w for w in words]
        assert words and (PRESET_DIR / f"{words[0]}.json").exists(), (
            f"{where}: no shipped preset {words[0]!r}"
        )
        outputs.append(flags_output(capsys, *words))
    for (_, _, rest), words in zip(calls, shell_words(outputs, tmp_path), strict=True):
        if not any(w.startswith("--dataset.repo_id=") for w in rest):
            rest = [*rest, "--dataset.repo_id=local/x"]
        parse_train_config([*words, *rest])


def test_documented_presets_exist():
    for path in DOCUMENTED:
        for name in FLAGS_MENTION.findall(path.read_text()):
            assert resolve_preset(name).path is not None, f"{path.relative_to(REPO_ROOT)} names {name!r}"


def test_the_console_script_prints_unquoted_words(dataset_root, tmp_path):
    """The real `lerobot-train $(flowpolicies-bench flags 3dfdp_cpu)` shape, through bash."""
    proc = run_cli(["flowpolicies-bench", "flags", "3dfdp_cpu"], timeout=300)
    (words,) = shell_words([proc.stdout.strip()], tmp_path)
    assert "--policy.pointnet_hidden_dims=[64,128,256]" in words
    assert not any("'" in w for w in words)


def test_flags_refuses_a_value_the_shell_would_split_and_quotes_it_for_eval(capsys, tmp_path):
    preset = tmp_path / "3dfa_spaced.json"
    preset.write_text(
        json.dumps({"policy_type": "3dfa", "optimizer_lr": 1e-4, "text_prompt": "open the drawer"})
    )
    assert cli.main(["flags", str(preset)]) == 2
    err = capsys.readouterr().err
    assert "--policy.text_prompt=open the drawer" in err and "--quote=true" in err
    quoted = flags_output(capsys, str(preset), "--quote=true")
    assert shlex.split(quoted) == [
        "--policy.type=3dfa",
        "--policy.optimizer_lr=0.0001",
        "--policy.text_prompt=open the drawer",
    ]
    assert cli.main(["flags", "3dfa_cpu", "--dataset-root=x"]) == 2
    assert "unknown argument '--dataset-root=x'" in capsys.readouterr().err


def test_an_inference_only_preset_prints_its_parents_training_flags_and_its_eval_flags(capsys):
    assert flags_output(capsys, "3dfa_cpu_euler1") == flags_output(capsys, "3dfa_cpu")
    assert cli.main(["flags", "3dfa_cpu_euler1"]) == 0
    err = capsys.readouterr().err
    assert (
        "3dfa_cpu_euler1 trains as 3dfa_cpu; evaluate with lerobot-eval --policy.path=... --policy.num_inference_steps=1"
        in err
    )
