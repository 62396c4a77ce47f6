"""The floors of the package (docs/design.md#layers): no module imports up, no import circles, no policy
imports another.

Every module of ``lerobot_flowpolicies``, the discovery shim ``lerobot_policy_flowpolicies`` and the start-up
hook ``_flowpolicies_startup`` is parsed with ``ast`` (nothing is imported). Every import statement counts, at
module level or inside a function (a lazy import is a dependency all the same) or under ``TYPE_CHECKING``,
and so does a module name a module hands to ``importlib.import_module`` / ``__import__`` (the registry's
list of registering modules). A package's ``__init__`` counts where it is named; the package root's is run
before any of its modules anyway, which is why it may sit on top and register everything.
"""

from __future__ import annotations

import ast
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOT = "lerobot_flowpolicies"
OUR_TOP_LEVEL = (ROOT, "lerobot_policy_flowpolicies", "_flowpolicies_startup")

# Lowest first. A module imports only its own part and parts on lower floors: parts that share a floor
# are independent of each other. docs/design.md's layer table gives each folder the same floor.
FLOORS = (
    ("spatial", "version", "startup"),
    ("nn", "integration"),
    ("envs", "policies"),
    ("data",),
    ("tools",),
    ("deploy",),
    ("bench",),
    ("studies",),
    ("entry",),
)
FLOOR = {part: i for i, parts in enumerate(FLOORS) for part in parts}
# Modules that are not in a package folder of the table.
SPECIAL_PARTS = {
    "_flowpolicies_startup": "startup",  # run by the .pth at interpreter start: stdlib only
    f"{ROOT}._version": "version",  # imports nothing
    ROOT: "entry",  # the package root registers everything (_registry): LeRobot's plugin discovery runs it
    f"{ROOT}._registry": "entry",
    "lerobot_policy_flowpolicies": "entry",  # the module LeRobot's discovery imports
}
# Console-script modules that sit on top, above their folder, with why (each must be a [project.scripts]
# target; then nothing below may import it).
CLI_ON_TOP = {f"{ROOT}.bench.cli": "flowpolicies-bench flow-error runs a study (studies/ is above bench/)"}
# Parts holding nothing but modules that import no module of ours.
LEAF_PARTS = ("startup", "version")


@dataclass(frozen=True)
class Edge:
    source: str
    target: str
    line: int  # the first import of target
    eager_line: int | None = None  # the first one that runs when source is imported (module level)

    def __str__(self) -> str:
        return f"{self.source} -> {self.target} (line {self.line})"


# ---------------------------------------------------------------------------------------------
# the checker
# ---------------------------------------------------------------------------------------------
def _ours(name: str) -> bool:
    return name.split(".")[0] in OUR_TOP_LEVEL


def _absolute(module: str | None, level: int, package: str) -> str:
    if not level:
        return module or ""
    base = package.split(".")
    base = base[: len(base) - (level - 1)]
    return ".".join([*base, module] if module else base)


def _is_dynamic_import(func: ast.expr) -> bool:
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
    return name in ("import_module", "__import__")


def _runtime_nodes(tree: ast.Module):
    """(node, eager) for every node: eager when it runs at import, outside functions and TYPE_CHECKING."""

    def walk(node, eager):
        yield node, eager
        for child in ast.iter_child_nodes(node):
            inner = eager and not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test) and child in node.body:
                inner = False
            yield from walk(child, inner)

    yield from walk(tree, True)


def imports_of(module: str, source: str, is_package: bool, known: set[str]) -> tuple[list[Edge], list[str]]:
    """The edges from ``module`` to modules in ``known``, and the imports of ours that name no module."""
    tree = ast.parse(source)
    package = module if is_package else module.rpartition(".")[0]
    named: list[tuple[str, int, bool]] = []  # (module name, line, eager)
    dynamic = False
    for node, eager in _runtime_nodes(tree):
        if isinstance(node, ast.Import):
            named += [(alias.name, node.lineno, eager) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(node.module, node.level, package)
            for alias in node.names:  # `from pkg import mod` imports the module, `from mod import name` mod
                sub = f"{base}.{alias.name}"
                named.append((sub if sub in known else base, node.lineno, eager))
        elif isinstance(node, ast.Call) and _is_dynamic_import(node.func) and node.args:
            dynamic = True
            arg = node.args[0]
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                named.append((arg.value, node.lineno, eager))
            elif isinstance(arg, ast.JoinedStr) and arg.values and isinstance(arg.values[0], ast.Constant):
                # f"lerobot_flowpolicies.data.{name}": some module of the package its constant part names
                named.append((str(arg.values[0].value).rstrip("."), node.lineno, eager))
    if dynamic:  # the names this module may hand to import_module at run time (when, the parse cannot say)
        named += [
            (node.value, node.lineno, False)
            for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in known
        ]
    lines: dict[str, list[int]] = {}
    eager_lines: dict[str, list[int]] = {}
    unresolved = []
    for name, line, eager in named:
        if not _ours(name) or name == module:
            continue
        if name not in known:
            unresolved.append(f"{module} imports {name} (line {line}), which is no module of the package")
            continue
        lines.setdefault(name, []).append(line)
        if eager:
            eager_lines.setdefault(name, []).append(line)
    edges = [
        Edge(module, name, min(ls), min(eager_lines[name]) if name in eager_lines else None)
        for name, ls in sorted(lines.items())
    ]
    return edges, unresolved


def module_graph(sources: dict[str, tuple[str, bool]]) -> tuple[list[Edge], list[str]]:
    """``{module: (source, is_package)}`` -> every edge between them, and the unresolved imports."""
    known = set(sources)
    edges, unresolved = [], []
    for module, (source, is_package) in sorted(sources.items()):
        found, bad = imports_of(module, source, is_package, known)
        edges += found
        unresolved += bad
    return edges, unresolved


def part_of(module: str) -> str:
    if module in CLI_ON_TOP:
        return "entry"
    if module in SPECIAL_PARTS:
        return SPECIAL_PARTS[module]
    parts = module.split(".")
    if parts[0] != ROOT or len(parts) < 2:
        raise AssertionError(f"{module}: expected a module of {ROOT} or one of {sorted(SPECIAL_PARTS)}")
    return parts[1]


def policy_family(module: str) -> str | None:
    parts = module.split(".")
    return parts[2] if parts[:2] == [ROOT, "policies"] and len(parts) > 2 else None


def floor_violations(edges: list[Edge]) -> list[str]:
    """Edges up a floor, or sideways between two parts of one floor; each names the edge and the floors."""
    out = []
    for e in edges:
        src, dst = part_of(e.source), part_of(e.target)
        for part, module in ((src, e.source), (dst, e.target)):
            if part not in FLOOR:
                out.append(
                    f"{module}: part {part!r} is on no floor; add it to FLOORS in "
                    "tests/test_layers.py and to the layer table of docs/design.md"
                )
        if src == dst or src not in FLOOR or dst not in FLOOR:
            continue
        if FLOOR[dst] > FLOOR[src]:
            out.append(f"{e}: {src} (floor {FLOOR[src]}) imports {dst}, a higher floor ({FLOOR[dst]})")
        elif FLOOR[dst] == FLOOR[src]:
            out.append(
                f"{e}: {src} imports {dst}, its neighbour on floor {FLOOR[src]} (parts of one floor "
                "are independent)"
            )
    return out


def policy_crossings(edges: list[Edge]) -> list[str]:
    out = []
    for e in edges:
        a, b = policy_family(e.source), policy_family(e.target)
        if a and b and a != b:
            out.append(f"{e}: policy {a!r} imports policy {b!r} (shared code goes down a floor)")
    return out


def cycles(edges: list[Edge], node=lambda module: module) -> list[str]:
    """Each circle of the graph whose nodes are ``node(module)``, as the edges that close it."""
    witness: dict[tuple[str, str], Edge] = {}
    for e in edges:
        a, b = node(e.source), node(e.target)
        if a != b:
            witness.setdefault((a, b), e)
    adjacency: dict[str, list[str]] = {}
    for a, b in witness:
        adjacency.setdefault(a, []).append(b)
    out, seen = [], set()
    for start in sorted(adjacency):
        # the shortest way back to `start` (breadth first), if any
        previous, frontier, back = {start: None}, [start], None
        while frontier and back is None:
            nxt = []
            for a in frontier:
                for b in sorted(adjacency.get(a, ())):
                    if b == start:
                        back = a
                        break
                    if b not in previous:
                        previous[b] = a
                        nxt.append(b)
                if back is not None:
                    break
            frontier = nxt
        if back is None:
            continue
        path = [back]  # back to front: back, its predecessor, ..., start
        while path[-1] != start:
            path.append(previous[path[-1]])
        path = [*reversed(path), start]
        key = frozenset(path)
        if key in seen:
            continue
        seen.add(key)
        closing = "; ".join(str(witness[(a, b)]) for a, b in zip(path, path[1:], strict=False))
        out.append(f"circle {' -> '.join(path)}: {closing}")
    return out


def check(sources: dict[str, tuple[str, bool]]) -> dict[str, list[str]]:
    edges, unresolved = module_graph(sources)
    return {
        "unresolved imports": unresolved,
        "upward or sideways imports": floor_violations(edges),
        "policies importing each other": policy_crossings(edges),
        "circles between parts": cycles(edges, node=part_of),
        # a circle closed only by a lazy import is how a light config builds its env on demand
        "circles of module-level imports": cycles(
            [Edge(e.source, e.target, e.eager_line) for e in edges if e.eager_line is not None]
        ),
        "leaf modules importing ours": [str(e) for e in edges if part_of(e.source) in LEAF_PARTS],
    }


def _failures(found: dict[str, list[str]]) -> str:
    return "\n".join(f"{kind}:\n  " + "\n  ".join(items) for kind, items in found.items() if items)


# ---------------------------------------------------------------------------------------------
# the package
# ---------------------------------------------------------------------------------------------
def _module_name(path: Path) -> tuple[str, bool]:
    parts = path.relative_to(REPO).with_suffix("").parts
    is_package = parts[-1] == "__init__"
    return ".".join(parts[:-1] if is_package else parts), is_package


def package_sources() -> dict[str, tuple[str, bool]]:
    files = [
        REPO / "_flowpolicies_startup.py",
        *sorted((REPO / "lerobot_policy_flowpolicies").rglob("*.py")),
        *sorted((REPO / ROOT).rglob("*.py")),
    ]
    sources = {}
    for path in files:
        if "__pycache__" in path.parts:
            continue
        name, is_package = _module_name(path)
        sources[name] = (path.read_text(), is_package)
    return sources


@pytest.fixture(scope="module")
def sources() -> dict[str, tuple[str, bool]]:
    return package_sources()


def test_the_package_keeps_its_floors(sources):
    assert len(sources) > 80 and f"{ROOT}.spatial.geometry" in sources  # the walk found the package
    failures = _failures(check(sources))
    assert not failures, "the import graph breaks the floors of docs/design.md#layers:\n" + failures


def test_every_part_of_the_package_is_on_a_floor(sources):
    parts = {part_of(m) for m in sources}
    assert parts <= set(FLOOR), f"parts on no floor: {sorted(parts - set(FLOOR))}; add them to FLOORS"
    folders = {p.name for p in (REPO / ROOT).iterdir() if (p / "__init__.py").is_file()}
    assert folders <= set(FLOOR), f"package folders on no floor: {sorted(folders - set(FLOOR))}"


def test_the_lazy_and_dynamic_imports_are_seen(sources):
    """Guards the parse itself (a checker that saw no edge would pass everything)."""
    edges, _ = module_graph(sources)
    targets = {(e.source, e.target) for e in edges}
    # lazy, inside register_all / a method; a name in REGISTERING_MODULES handed to import_module
    assert (f"{ROOT}._registry", f"{ROOT}.integration.lerobot_patches") in targets
    assert (f"{ROOT}._registry", f"{ROOT}.tools.flow_viz") in targets
    assert (f"{ROOT}._registry", f"{ROOT}.policies.h3dp.processor_h3dp") in targets
    assert (f"{ROOT}.data.experts", f"{ROOT}.data") in targets  # __import__(f"lerobot_flowpolicies.data.{x}")
    assert ("lerobot_policy_flowpolicies", ROOT) in targets


def test_console_scripts_on_top_are_console_scripts():
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    targets = {target.split(":")[0] for target in scripts.values()}
    extra = sorted(set(CLI_ON_TOP) - targets)
    assert not extra, f"CLI_ON_TOP names modules that are no console script: {extra} (scripts: {targets})"


def test_design_doc_gives_every_folder_the_tests_floor():
    """The layer table of docs/design.md: `| floor | folder | holds | may import |`, one row per folder."""
    table = {}
    for line in (REPO / "docs" / "design.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0].isdigit():
            for folder in (c.strip("`") for c in cells[1].split(", ")):
                table[folder] = int(cells[0])
    expected = {
        f"{ROOT}/{part}/": FLOOR[part]
        for parts in FLOORS
        for part in parts
        if (REPO / ROOT / part / "__init__.py").is_file()
    }
    assert {k: table.get(k) for k in expected} == expected, f"docs/design.md's layer table: {table}"


# ---------------------------------------------------------------------------------------------
# the checker on planted graphs
# ---------------------------------------------------------------------------------------------
def _planted(**modules: str) -> dict[str, tuple[str, bool]]:
    """``spatial__a="src"`` -> ``{"lerobot_flowpolicies.spatial.a": ("src", False)}``; ``x__init``: x/."""
    out = {}
    for key, source in modules.items():
        parts = key.split("__")
        is_package = parts[-1] == "init"
        name = ".".join([ROOT, *(parts[:-1] if is_package else parts)])
        out[name] = (source, is_package)
    return out


def test_checker_reports_an_upward_lazy_import_and_the_circle_it_closes():
    found = check(
        _planted(
            spatial__a="from lerobot_flowpolicies.nn import b\n",
            nn__b="import numpy\n\n\ndef f():\n    import lerobot_flowpolicies.spatial.a  # lazy\n",
            nn__init="",
        )
    )
    a, b = f"{ROOT}.spatial.a", f"{ROOT}.nn.b"
    assert found["upward or sideways imports"] == [
        f"{a} -> {b} (line 1): spatial (floor 0) imports nn, a higher floor (1)"
    ]
    assert found["circles between parts"] == [
        f"circle nn -> spatial -> nn: {b} -> {a} (line 5); {a} -> {b} (line 1)"
    ]
    assert not found["circles of module-level imports"]  # b imports a only when f runs
    assert not found["unresolved imports"] and not found["policies importing each other"]


def test_checker_reports_a_circle_of_module_level_imports_not_one_closed_by_a_lazy_import():
    found = check(
        _planted(
            envs__p="from lerobot_flowpolicies.envs.q import Q\n\nP = 1\n",
            envs__q="from typing import TYPE_CHECKING\n\nfrom lerobot_flowpolicies.envs import p\n\nQ = 2\n",
            envs__init="",
            envs__config="def make():\n    from lerobot_flowpolicies.envs.r import R\n",  # a light config
            envs__r="from lerobot_flowpolicies.envs.config import make\n\nR = make\n",
        )
    )
    p, q = f"{ROOT}.envs.p", f"{ROOT}.envs.q"
    assert found["circles of module-level imports"] == [
        f"circle {p} -> {q} -> {p}: {p} -> {q} (line 1); {q} -> {p} (line 3)"
    ]
    assert not any(
        found[k] for k in ("upward or sideways imports", "circles between parts", "unresolved imports")
    )


def test_checker_reports_policies_importing_each_other_and_neighbours_on_a_floor():
    found = check(
        _planted(
            policies__x__m="from ..y import n\n",  # relative, up to policies/ and into y/
            policies__x__init="",
            policies__y__init="",
            policies__init="",
            policies__y__n="from lerobot_flowpolicies.envs.e import OBS  # a neighbour on floor 2\n",
            envs__e="OBS = 'observation.x'\n",
        )
    )
    m, n, e = f"{ROOT}.policies.x.m", f"{ROOT}.policies.y.n", f"{ROOT}.envs.e"
    assert found["policies importing each other"] == [
        f"{m} -> {n} (line 1): policy 'x' imports policy 'y' (shared code goes down a floor)"
    ]
    assert found["upward or sideways imports"] == [
        f"{n} -> {e} (line 1): policies imports envs, its neighbour on floor 2 (parts of one floor are "
        "independent)"
    ]
    assert not any(found[k] for k in ("circles between parts", "circles of module-level imports"))


def test_checker_reads_dynamic_imports_and_flags_names_that_are_no_module():
    found = check(
        _planted(
            integration__k=(
                "import importlib\n\nMODULES = ('lerobot_flowpolicies.data.d',)\n\n\n"
                "def load():\n    for name in MODULES:\n        importlib.import_module(name)\n"
                "    from lerobot_flowpolicies.common.keys import X  # moved away\n"
            ),
            data__d=(
                "from typing import TYPE_CHECKING\n\n"
                "if TYPE_CHECKING:\n    from lerobot_flowpolicies import integration\n"
            ),
            integration__init="",
        )
    )
    k, d, integration = f"{ROOT}.integration.k", f"{ROOT}.data.d", f"{ROOT}.integration"
    assert found["upward or sideways imports"] == [
        f"{k} -> {d} (line 3): integration (floor 1) imports data, a higher floor (3)"
    ]
    assert found["unresolved imports"] == [
        f"{k} imports lerobot_flowpolicies.common.keys (line 9), which is no module of the package"
    ]
    # data -> integration (the package, named under TYPE_CHECKING) is down a floor, but closes a circle
    assert found["circles between parts"] == [
        f"circle data -> integration -> data: {d} -> {integration} (line 4); {k} -> {d} (line 3)"
    ]
    assert not found["circles of module-level imports"]  # integration/__init__ imports nothing


def test_checker_keeps_leaf_modules_leaves():
    found = check(
        {"_flowpolicies_startup": ("import os\nimport lerobot_flowpolicies\n", False), ROOT: ("", True)}
    )
    assert found["leaf modules importing ours"] == ["_flowpolicies_startup -> lerobot_flowpolicies (line 2)"]
    assert found["upward or sideways imports"] == [
        "_flowpolicies_startup -> lerobot_flowpolicies (line 2): startup (floor 0) imports entry, "
        "a higher floor (8)"
    ]
