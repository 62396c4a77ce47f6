"""`flowpolicies-bench`: the benchmark harness CLI (draccus, LeRobot style).

    flowpolicies-bench run --config_path=configs/protocols/cpu-smoke.json [--field=value ...]
    flowpolicies-bench report [--results_dir=docs/results]
    flowpolicies-bench latency [--policies='[3dfdp_cpu]'] [--devices='[auto]']
    flowpolicies-bench flow-error --config_path=configs/protocols/cpu.json --policies='[3dfdp_cpu]' [--tasks=...]
    flowpolicies-bench quickstart [--task=faucet-open-v3] [--train_steps=450] [--force=true]
    flowpolicies-bench flags configs/policies/diffusion_cpu.json [--dataset_root=DIR] [--quote=true]
    flowpolicies-bench machine

Each subcommand's fields are the dataclass fields in ``bench/configs.py``; ``--config_path`` loads a
JSON/YAML file of them first (a protocol preset), later flags override it.
"""

from __future__ import annotations

import json
import logging
import re
import shlex
import sys
from pathlib import Path

from lerobot_flowpolicies.bench.allocator import reexec_with, resolve_allocator
from lerobot_flowpolicies.bench.configs import (
    FlowErrorConfig,
    LatencyConfig,
    QuickstartConfig,
    ReportConfig,
    RunConfig,
)
from lerobot_flowpolicies.bench.extends import resolved_protocol_file
from lerobot_flowpolicies.bench.machine import REPO_ROOT
from lerobot_flowpolicies.bench.shipped import shipped_path

SUBCOMMANDS = ("run", "report", "latency", "flow-error", "quickstart", "flags", "machine")


def _parse(cls, args: list[str]):
    import draccus

    config_path = None
    rest = []
    for a in args:
        if a.startswith("--config_path="):
            config_path = a.split("=", 1)[1]
        else:
            rest.append(a)
    if config_path and not Path(config_path).exists():
        # `configs/protocols/x.json` names a shipped protocol from any working directory
        found = shipped_path(config_path) or (
            REPO_ROOT / config_path if (REPO_ROOT / config_path).exists() else None
        )
        config_path = str(found) if found else config_path
    with resolved_protocol_file(config_path) as path:
        return draccus.parse(config_class=cls, config_path=path, args=rest)


def _readme_for(results_dir: Path) -> Path | None:
    """Only the repository's own docs/results feeds the repository README (tests use tmp dirs)."""
    if Path(results_dir).resolve() == (REPO_ROOT / "docs" / "results").resolve():
        return REPO_ROOT / "README.md"
    return None


def cmd_run(args: list[str]) -> int:
    from lerobot_flowpolicies.bench.report import generate
    from lerobot_flowpolicies.bench.runner import Bench

    cfg = _parse(RunConfig, args)
    rows = Bench(cfg).run_all()
    if cfg.report and not cfg.dry_run:
        out = generate(cfg.results_dir, readme=_readme_for(cfg.results_dir))
        print(
            f"tables: {out['table']}; plots: {[str(p) for p in out['plots']]}; README sections: {out['readme_sections']}"
        )
    return 0 if rows is not None else 1


def cmd_report(args: list[str]) -> int:
    from lerobot_flowpolicies.bench.report import generate

    cfg = _parse(ReportConfig, args)
    readme = Path(cfg.readme) if cfg.readme else None
    out = generate(cfg.results_dir, cfg.table_path, cfg.plots_dir, readme, cfg.plots)
    print(f"{out['n_success']} success rows, {out['n_latency']} latency rows -> {out['table']}")
    for p in out["plots"]:
        print(f"  plot {p}")
    if readme is not None:
        if out["readme_sections"]:
            print(f"  regenerated README sections {out['readme_sections']} in {readme}")
        else:
            print(f"  {readme}: no <!-- headline/results/speed:start --> markers found, left unchanged")
    return 0


def cmd_latency(args: list[str]) -> int:
    from lerobot_flowpolicies.bench.latency import run_latency

    cfg = _parse(LatencyConfig, args)
    # the allocator is chosen at process start: restart under it, so all policies share it
    reexec_with(resolve_allocator(cfg.allocator), ["-m", "lerobot_flowpolicies.bench.cli", "latency", *args])
    run_latency(cfg)
    return 0


def cmd_flow_error(args: list[str]) -> int:
    from lerobot_flowpolicies.bench.report import generate
    from lerobot_flowpolicies.studies.flow_error import run_flow_errors  # the one study the harness CLI runs

    cfg = _parse(FlowErrorConfig, args)
    run_flow_errors(cfg, args)
    if cfg.report:
        generate(cfg.results_dir, readme=_readme_for(cfg.results_dir))
    return 0


def cmd_quickstart(args: list[str]) -> int:
    from lerobot_flowpolicies.bench.quickstart import run_quickstart

    run_quickstart(_parse(QuickstartConfig, args), args)
    return 0


# What an unquoted `$(...)` does not hand over as one literal word: word splitting (whitespace) and
# pathname expansion (`*`, `?`). A `[...]` list is a glob pattern too, but bash keeps a pattern that
# matches no file as written (unless `nullglob`/`failglob` is set), and no file is named like a flag.
_NOT_ONE_WORD = re.compile(r"[\s*?]")
FLAGS_USAGE = "usage: flowpolicies-bench flags <preset name or file> [--dataset_root=DIR] [--quote=true]"


def preset_flags(spec: str, dataset_root: str | None = None) -> list[str]:
    """The lerobot-train flags a preset stands for (inputs selected from ``dataset_root`` if it has input_keys)."""
    from lerobot_flowpolicies.bench.presets import cli_value, resolve_preset, select_input_features

    preset = resolve_preset(spec)
    flags = [f"--policy.type={preset.policy_type}", *preset.policy_args()]
    flags += [f"--{k}={cli_value(v)}" for k, v in preset.train_overrides.items()]
    if preset.input_keys:
        if dataset_root is None:
            print(
                f"# {preset.label} selects inputs {preset.input_keys} minus {preset.exclude_input_keys}: "
                "pass --dataset_root=DIR to print --policy.input_features",
                file=sys.stderr,
            )
        else:
            info = json.loads((Path(dataset_root) / "meta" / "info.json").read_text())
            feats = select_input_features(info["features"], preset.input_keys, preset.exclude_input_keys)
            flags.append(f"--policy.input_features={json.dumps(feats, separators=(',', ':'))}")
    if preset.inference_overrides:  # not training flags: what lerobot-eval adds to this preset's checkpoint
        print(
            f"# {preset.label} trains as {preset.train_label}; evaluate with lerobot-eval "
            f"--policy.path=... {' '.join(preset.inference_args())}",
            file=sys.stderr,
        )
    return flags


def cmd_flags(args: list[str]) -> int:
    """Print the lerobot-train flags a preset stands for (to use it without the harness).

    The output is meant for an unquoted command substitution, ``lerobot-train $(flowpolicies-bench flags
    3dfdp_cpu) ...``, which splits on whitespace and keeps quotes as literal characters: so the flags
    are printed as they are, unquoted (JSON lists and objects have no spaces). A flag that would not
    survive that (a value with a space, ``*`` or ``?``) is refused; ``--quote=true`` prints shell-quoted
    words for ``eval "lerobot-train $(flowpolicies-bench flags NAME --quote=true) ..."`` instead.
    """
    if not args or args[0].startswith("--"):
        print(FLAGS_USAGE, file=sys.stderr)
        return 2
    options = {"dataset_root": None, "quote": "false"}
    for a in args[1:]:
        key, sep, value = a.removeprefix("--").partition("=")
        if not a.startswith("--") or not sep or key not in options:
            print(f"unknown argument {a!r}; {FLAGS_USAGE}", file=sys.stderr)
            return 2
        options[key] = value
    if options["quote"] not in ("true", "false"):
        print(f"--quote must be true or false, found {options['quote']!r}", file=sys.stderr)
        return 2
    flags = preset_flags(args[0], options["dataset_root"])
    if options["quote"] == "true":
        print(shlex.join(flags))
        return 0
    unsafe = [f for f in flags if _NOT_ONE_WORD.search(f)]
    if unsafe:
        print(
            f"{args[0]}: {unsafe} would be split or glob-expanded by an unquoted $(...); use "
            f'eval "lerobot-train $(flowpolicies-bench flags {args[0]} --quote=true) ..."',
            file=sys.stderr,
        )
        return 2
    print(" ".join(flags))
    return 0


def cmd_machine(args: list[str]) -> int:
    from lerobot_flowpolicies.bench.machine import git_commit, machine_info, package_versions

    print(
        json.dumps(
            {"machine": machine_info(), "commit": git_commit(), "versions": package_versions()}, indent=2
        )
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0
    sub = argv[0] if not argv[0].startswith("--") else "run"
    rest = argv[1:] if not argv[0].startswith("--") else argv
    if sub not in SUBCOMMANDS:
        print(f"unknown subcommand {sub!r}; expected one of {', '.join(SUBCOMMANDS)}", file=sys.stderr)
        return 2
    import lerobot_flowpolicies  # noqa: F401  (registers our env/policy types for parsing)

    return globals()[f"cmd_{sub.replace('-', '_')}"](rest)


if __name__ == "__main__":
    sys.exit(main())
