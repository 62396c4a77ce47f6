"""The tiny CLI shared by the per-policy analysis scripts (``python -m ...flow_eval`` / ``...action_eval``).

They take a checkpoint path and LeRobot-style ``--key=value`` options, print a JSON dict, and write it
to ``--output`` when given.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def parse_checkpoint_args(argv: list[str] | None, usage: str) -> tuple[str, dict[str, str]]:
    """(checkpoint, {key: value}) from ``CKPT --key=value ...``; no checkpoint prints ``usage`` and exits 2."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0].startswith("--"):
        print(usage, file=sys.stderr)
        raise SystemExit(2)
    bad = [a for a in args[1:] if not a.startswith("--") or "=" not in a]
    if bad:
        raise SystemExit(f"options must look like --key=value, got {bad}")
    opts = dict(a.removeprefix("--").split("=", 1) for a in args[1:])
    if "dataset.root" not in opts:
        raise SystemExit("--dataset.root=DIR (the LeRobotDataset to evaluate on) is required")
    return args[0], opts


def int_list(value: str | None) -> list[int] | None:
    return [int(v) for v in value.split(",")] if value else None


def dataset_options(opts: dict[str, str], batch_size: int) -> dict:
    """The keyword arguments every analysis function shares: which frames, how batched, seed, device."""
    return {
        "dataset_root": opts["dataset.root"],
        "repo_id": opts.get("dataset.repo_id", "local/dataset"),
        "episodes": int_list(opts.get("episodes")),
        "max_frames": int(opts["max_frames"]) if "max_frames" in opts else None,
        "batch_size": int(opts.get("batch_size", batch_size)),
        "seed": int(opts.get("seed", 0)),
        "device": opts.get("device", "cpu"),
    }


def emit_json(result: dict, opts: dict[str, str]) -> None:
    text = json.dumps(result, indent=2)
    print(text)
    if "output" in opts:
        Path(opts["output"]).write_text(text)
