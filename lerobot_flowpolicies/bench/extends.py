"""``extends`` for the harness's JSON files (policy presets and protocols).

A variant names its parent file (``"extends": "<stem>"``, in the same folder) and lists only what it
changes: the parent's keys come first, the child's override them, object values are merged key by
key (a preset's ``train``), lists and scalars are replaced. Keys starting with ``_`` are comments and
stay with the file that wrote them.
"""

from __future__ import annotations

import json
import tempfile
from contextlib import contextmanager
from pathlib import Path


def read_extending_json(path: Path, what: str, chain: tuple[Path, ...] = ()) -> dict:
    """The JSON object at ``path`` with its ``extends`` chain merged in (parent first, then this file)."""
    path = Path(path).resolve()
    if path in chain:
        names = " -> ".join(p.stem for p in (*chain, path))
        raise ValueError(f"{what} {chain[0]}: 'extends' loops ({names})")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{what} {path}: not valid JSON ({e})") from e
    if not isinstance(raw, dict):
        raise ValueError(f"{what} {path}: expected a JSON object, found {type(raw).__name__}")
    parent_name = raw.get("extends")
    if parent_name is None:
        return raw
    parent_path = path.parent / f"{parent_name}.json"
    if not isinstance(parent_name, str) or not parent_path.exists():
        available = sorted(p.stem for p in path.parent.glob("*.json"))
        raise FileNotFoundError(
            f"{what} {path}: 'extends' must name a {what} in {path.parent}, found {parent_name!r}; "
            f"available: {available}"
        )
    parent = read_extending_json(parent_path, what, (*chain, path))
    merged = {k: v for k, v in parent.items() if not k.startswith("_") and k != "extends"}
    for key, value in raw.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


@contextmanager
def resolved_protocol_file(config_path: str | None):
    """Yield a path draccus can load: a JSON protocol with ``extends`` becomes a merged temporary copy."""
    if not config_path or Path(config_path).suffix != ".json":
        yield config_path
        return
    merged = read_extending_json(Path(config_path), "protocol")
    if "extends" not in merged:  # only the file's own key survives the merge
        yield config_path
        return
    body = {k: v for k, v in merged.items() if k != "extends" and not k.startswith("_")}
    with tempfile.NamedTemporaryFile("w", suffix=".json", prefix=f"{Path(config_path).stem}-") as f:
        json.dump(body, f)
        f.flush()
        yield f.name
