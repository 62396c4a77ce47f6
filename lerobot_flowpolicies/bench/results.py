"""Result files under docs/results/: the schema, writing, loading and validation.

One JSON object per file. ``REQUIRED`` is the contract with readers of the results (the fields
every row has); the harness adds more fields (versions, wall times, curves, extra metrics), never fewer.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from pathlib import Path

SCHEMA_VERSION = 1

REQUIRED: dict[str, list[str]] = {
    "success": [
        "policy",
        "variant",
        "config",
        "env",
        "task",
        "preset",
        "seed",
        "n_demos",
        "n_eval_episodes",
        "success_rate",
        "train_steps",
        "train_wall_s",
        "commit",
        "machine",
        "commands",
    ],
    "latency": [
        "policy",
        "variant",
        "device",
        "batch_size",
        "chunk_ms_median",
        "chunk_ms_p90",
        "baseline",
        "baseline_chunk_ms_median",
        "speedup",
        "commit",
        "machine",
    ],
}

# Our own kinds beyond the contract (the report reads them).
EXTRA_REQUIRED: dict[str, list[str]] = {
    "flow_error": [
        "policy",
        "variant",
        "config",
        "env",
        "task",
        "preset",
        "seed",
        "heldout_seeds",
        "flow_epe_mm",
        "zero_flow_epe_mm",
        "commit",
        "machine",
        "commands",
    ],
}


class ResultSchemaError(ValueError):
    pass


def validate_row(row: dict, where: str = "result") -> None:
    """Raise ResultSchemaError naming every missing field (and a success rate outside [0, 1])."""
    if not isinstance(row, dict):
        raise ResultSchemaError(f"{where}: expected a JSON object, found {type(row).__name__}")
    kind = row.get("kind")
    required = {**REQUIRED, **EXTRA_REQUIRED}
    if kind not in required:
        raise ResultSchemaError(f"{where}: 'kind' must be one of {sorted(required)}, found {kind!r}")
    missing = [k for k in required[kind] if k not in row]
    if missing:
        raise ResultSchemaError(f"{where}: {kind} row lacks {', '.join(missing)}")
    if kind == "success":
        rate = row["success_rate"]
        if not isinstance(rate, (int, float)) or not 0 <= float(rate) <= 1 or math.isnan(float(rate)):
            raise ResultSchemaError(f"{where}: success_rate must be a fraction in [0, 1], found {rate!r}")
        if not isinstance(row["commands"], list) or not all(isinstance(c, str) for c in row["commands"]):
            raise ResultSchemaError(f"{where}: commands must be a list of shell command strings")


def safe_name(text: str) -> str:
    """File-name-safe slug (keeps letters, digits, '-', '_', '.')."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", str(text)).strip("-") or "x"


def write_result(row: dict, path: Path) -> Path:
    """Validate, then write atomically (a crash never leaves a half-written file that resume would trust)."""
    validate_row(row, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(row, f, indent=2, sort_keys=False, default=str)
        f.write("\n")
    os.replace(tmp, path)
    return path


def load_results(root: Path, kind: str | None = None) -> list[dict]:
    """Every valid row under ``root`` (recursively), each with ``_path`` set; malformed files raise."""
    rows = []
    for path in sorted(Path(root).glob("**/*.json")):
        data = json.loads(path.read_text())
        for row in data if isinstance(data, list) else [data]:
            if not isinstance(row, dict) or row.get("kind") not in REQUIRED:
                continue
            validate_row(row, str(path))
            if kind is None or row["kind"] == kind:
                rows.append({**row, "_path": str(path)})
    return rows
