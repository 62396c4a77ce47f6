"""The README and docs/ are complete inside the repository: every relative link, anchor and file reference
resolves, and no project file points at anything outside the repository."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]

FENCE = re.compile(r"^```.*?^```[ \t]*$", re.S | re.M)
CODE = re.compile(r"`[^`\n]+`")
LINK = re.compile(r"!?\[[^\]\n]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6}[ \t]+(.+?)[ \t]*#*[ \t]*$", re.M)
# A path into the repository: a top-level folder, then anything a file name holds. Followed by `<`, `*` or
# `{` it is a pattern (`docs/results/<protocol>__...`), and only its folder must exist.
REPO_PATH = re.compile(
    r"(?<![\w./<>-])((?:configs|docs|examples|tests|lerobot_flowpolicies|lerobot_policy_flowpolicies"
    r"|\.ci)/[\w./-]*)(::\w+)?(.?)"
)
# `T = tests/production/test_bad_input.py` lets a page write `T::test_name`.
ALIAS = re.compile(r"`(\w+) = (tests/[\w./-]+\.py)`")
# What points outside the repository: the workspace's private notes and tools, or the absolute paths of
# the machine it was written on. Written so that this file does not match itself.
OUTSIDE = re.compile(r"\b(?:METHODS|DESIGN)\.md\b|LEROBOT[_]NOTES|SIM[_]NOTES|(?<!\w)shared[/]")
ABSOLUTE = re.compile(r"[/]work[/]")


def github_slug(heading: str, seen: dict[str, int]) -> str:
    """The anchor GitHub gives a heading: markup dropped, lower case, punctuation out, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).replace("`", "")
    slug = re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")
    n = seen.get(slug, 0)
    seen[slug] = n + 1
    return slug if n == 0 else f"{slug}-{n}"


def anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    return {github_slug(h, seen) for h in HEADING.findall(FENCE.sub("", page.read_text()))}


def prose(text: str) -> str:
    """The page without fenced code, inline code blanked out (a link's text may hold code)."""
    return CODE.sub(lambda m: "x" * len(m.group()), FENCE.sub("", text))


def rel(page: Path) -> str:
    return page.relative_to(REPO).as_posix()


def test_the_pages_exist():
    names = {rel(p) for p in PAGES}
    for page in (
        "README.md",
        "docs/index.md",
        "docs/usage.md",
        "docs/production.md",
        "docs/real-robot.md",
        "docs/errors.md",
        "docs/benchmark.md",
        "docs/results/README.md",
        "docs/notes.md",
        "docs/design.md",
        "docs/policies/3dfdp.md",
        "docs/policies/3dfa.md",
        "docs/policies/h3dp.md",
    ):
        assert page in names, f"{page} is missing; pages found: {sorted(names)}"


@pytest.mark.parametrize("page", PAGES, ids=rel)
def test_relative_links_and_anchors_resolve(page):
    broken = []
    for target in LINK.findall(prose(page.read_text())):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        dest = (page.parent / path_part).resolve() if path_part else page
        if not dest.is_relative_to(REPO):
            broken.append(f"{target} (leaves the repository)")
        elif not dest.exists():
            broken.append(f"{target} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target} (no heading #{anchor} in {rel(dest)}; it has {sorted(anchors(dest))})")
    assert not broken, f"{rel(page)}: broken links {broken}"


@pytest.mark.parametrize("page", PAGES, ids=rel)
def test_file_references_resolve(page):
    """Paths and `file.py::test_name` references in prose, code spans and commands name files that exist."""
    text = page.read_text()
    aliases = {name: REPO / path for name, path in ALIAS.findall(text)}
    missing = []
    for path, test, after in REPO_PATH.findall(text):
        path = path.rstrip(".")
        if after and after in "<*{":
            path = path.rsplit("/", 1)[0] + "/"
        if not (REPO / path).exists():
            missing.append(path)
        elif test and f"def {test[2:]}(" not in (REPO / path).read_text():
            missing.append(f"{path}{test}")
    for name, test in re.findall(r"(?<![\w/])(\w+)::(\w+)", text):
        if name in aliases and f"def {test}(" not in aliases[name].read_text():
            missing.append(f"{name}::{test} ({rel(aliases[name])})")
    assert not missing, f"{rel(page)}: references to files or tests that do not exist: {sorted(set(missing))}"


def project_files() -> list[Path]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        files = [REPO / f for f in out]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: walk it
        skip = {".git", ".venv", "outputs", "build", "dist"}
        files = [p for p in REPO.rglob("*") if p.is_file() and not skip & set(p.relative_to(REPO).parts)]
    return [f for f in files if f.is_file()]


def test_no_project_file_points_outside_the_repository():
    hits = []
    for path in project_files():
        try:
            text = path.read_text()
        except UnicodeDecodeError:  # images
            continue
        # Result rows record their commands exactly as they ran, with that machine's absolute paths.
        row = path.suffix == ".json" and rel(path).startswith("docs/results/")
        for m in [*OUTSIDE.finditer(text), *([] if row else ABSOLUTE.finditer(text))]:
            line = text.count("\n", 0, m.start()) + 1
            hits.append(f"{rel(path)}:{line}: {m.group()!r}")
    assert not hits, "references to files outside the repository:\n" + "\n".join(hits)


def test_the_checks_catch_what_they_are_for(tmp_path):
    """The patterns above find a dead link target, a missing heading and an outside reference."""
    page = tmp_path / "p.md"
    page.write_text(
        "# Top\n## A `b` c (d)\n[x](#a-b-c-d) [y](#top) ![z](missing.png)\n```\n[q](not-a-link)\n```\n"
    )
    assert anchors(page) == {"top", "a-b-c-d"}
    assert LINK.findall(prose(page.read_text())) == ["#a-b-c-d", "#top", "missing.png"]
    assert (
        github_slug("Which entry points load plugins (lerobot 0.6.1)", {})
        == "which-entry-points-load-plugins-lerobot-061"
    )
    assert [m[0] for m in REPO_PATH.findall("see `configs/policies/x.json`, docs/results/<p>.json.")] == [
        "configs/policies/x.json",
        "docs/results/",
    ]
    for bad in ("see ../sha" + "red/docs", "METHODS" + ".md", "SIM" + "_NOTES"):
        assert OUTSIDE.search(bad), bad
    assert ABSOLUTE.search("/wo" + "rk/main/README.md")
    assert not OUTSIDE.search("the shared encoder; shared by every policy")
