"""Task tables (names, descriptions, difficulty groups, scripted experts) read without importing simulators."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from importlib import resources


@dataclass(frozen=True)
class MetaWorldTaskTables:
    descriptions: dict[str, str]
    difficulty_to_tasks: dict[str, list[str]]
    expert_policy_names: dict[str, str]


@cache
def metaworld_task_tables() -> MetaWorldTaskTables:
    """LeRobot's own `metaworld_config.json`, so our names and descriptions match its wrapper."""
    raw = json.loads(resources.files("lerobot.envs").joinpath("metaworld_config.json").read_text())
    return MetaWorldTaskTables(
        raw["TASK_DESCRIPTIONS"], raw["DIFFICULTY_TO_TASKS"], raw["TASK_POLICY_MAPPING"]
    )


def expand_metaworld_tasks(spec: str) -> list[str]:
    """'easy' / 'reach-v3,drawer-open-v3' / 'metaworld-reach-v3' -> list of task names (validated)."""
    tables = metaworld_task_tables()
    tasks: list[str] = []
    for item in (s.strip() for s in spec.split(",") if s.strip()):
        if item in tables.difficulty_to_tasks:
            tasks.extend(tables.difficulty_to_tasks[item])
            continue
        name = item.removeprefix("metaworld-")
        if name not in tables.descriptions:
            raise ValueError(
                f"unknown Meta-World task or group {item!r}; groups: {sorted(tables.difficulty_to_tasks)}, "
                f"tasks: {', '.join(sorted(tables.descriptions))}"
            )
        tasks.append(name)
    if not tasks:
        raise ValueError("no Meta-World task given: pass --env.task=<task-v3> or a difficulty group")
    return tasks
