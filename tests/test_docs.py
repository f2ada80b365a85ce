"""The documentation holds together: README.md is a map of at most 150 lines, every relative link
and every repository path or module named in backticks in README.md and docs/*.md exists (a
link's #anchor too), and nothing tracked points outside the repository or at our tracker."""

from __future__ import annotations

import glob
import importlib.util
import re
import subprocess
from pathlib import Path

import pytest
from conftest import ROOT

PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
# What a repository path in backticks starts with (outputs such as runs/... are not in it).
TOP = ("models/", "twin/", "controllers/", "sensors/", "scenarios/", "tests/", "bench/", "docs/", ".ci/")
TOP_FILES = ("README.md", "CHANGELOG.md", "Makefile", "pyproject.toml")
LINK = re.compile(r"(?<!\!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")
CODE = re.compile(r"`([^`\n]+)`")


def _anchors(page: Path) -> set[str]:
    """GitHub's anchors of a markdown page's headings."""
    out = set()
    for line in page.read_text(encoding="utf-8").splitlines():
        m = re.match(r"#{1,6}\s+(.*)", line)
        if m:
            text = re.sub(r"[`*_]", "", m.group(1)).strip().lower()
            out.add(re.sub(r"\s", "-", re.sub(r"[^\w\s-]", "", text)))
    return out


def _links(page: Path) -> list[str]:
    text = page.read_text(encoding="utf-8")
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # code blocks are not links
    return [a or b for a, b in LINK.findall(text)]


def _code_spans(page: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)
    return CODE.findall(text)


def test_the_readme_is_a_short_map() -> None:
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines; at most 150 (reference goes to docs/)"
    text = "\n".join(lines)
    assert "make demo" in text and "make test" in text
    for page in ("method", "architecture", "results", "scenarios", "cli", "testing"):
        assert f"docs/{page}.md" in text, page


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_exists(page: Path) -> None:
    assert page.is_file(), page
    bad = []
    for target in _links(page):
        if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not bad, f"{page.relative_to(ROOT)}: " + "; ".join(bad)


def _moved() -> set[str]:
    import twin

    return set(twin.MOVED)


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ModuleNotFoundError, ValueError):  # a parent that is a module, not a package
        return False


def _scenario_key(token: str) -> bool:
    from twin.scenario.table import settings_rows

    return any(key == token or key.startswith(token + ".") for key, *_ in settings_rows())


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_path_and_module_in_backticks_exists(page: Path) -> None:
    bad = []
    for span in _code_spans(page):
        token = span.strip()
        if " " in token:
            continue
        if token.startswith(TOP) or token in TOP_FILES:
            if not glob.glob(str(ROOT / token.rstrip("/"))):
                bad.append(token)
        elif (
            re.fullmatch(r"(twin|controllers|sensors)(\.[A-Za-z_]\w*)+", token)
            and token not in _moved()
            and not _scenario_key(token)  # sensors.sonar.gate_m is a key, not a module
        ):
            parts = token.split(".")
            # the longest importable module prefix; the rest must be attributes of it
            for n in range(len(parts), 0, -1):
                name = ".".join(parts[:n])
                if _is_module(name):
                    if n < len(parts):
                        obj = importlib.import_module(name)
                        for attr in parts[n:]:
                            if not hasattr(obj, attr):
                                bad.append(token)
                                break
                            obj = getattr(obj, attr)
                    break
            else:
                bad.append(token)
    assert not bad, f"{page.relative_to(ROOT)}: no such path or name: " + ", ".join(sorted(set(bad)))


def test_nothing_tracked_points_outside_the_repository_or_at_the_tracker() -> None:
    files = subprocess.run(["git", "ls-files"], capture_output=True, text=True, cwd=ROOT).stdout.split()
    files = [f for f in files if not f.endswith((".png", ".rrd", ".jsonl", ".csv"))]
    outside = re.compile(r"\.\./shared|\b(PAPER|FACTS|STYLE|ARCHITECTURE)\.md")
    tracker = re.compile(r"\b[Ii]ssues? [0-9]+")
    bad = []
    for f in files:
        try:
            text = (ROOT / f).read_text(encoding="utf-8")
        except (UnicodeDecodeError, FileNotFoundError):
            continue
        if f == "tests/test_docs.py":
            continue  # the patterns themselves
        for pattern in (outside, tracker):
            m = pattern.search(text)
            if m:
                bad.append(f"{f}: {m.group(0)!r}")
    assert not bad, "; ".join(bad)


def test_the_link_checks_see_a_broken_link(tmp_path: Path) -> None:
    page = tmp_path / "p.md"
    page.write_text("# A heading\n\n[x](missing.md) [y](#a-heading) [z](#nowhere) `twin/nowhere.py`\n")
    assert _links(page) == ["missing.md", "#a-heading", "#nowhere"]
    assert _anchors(page) == {"a-heading"}
    assert _code_spans(page) == ["twin/nowhere.py"]
