"""The layout's rules (docs/architecture.md), checked on every import statement (module level,
inside a function, or for type checking only):

- controllers/ is the vehicle's software and runs unchanged on the vehicle: it imports neither
  the twin, the sensors, MuJoCo, OpenCV nor Rerun; sensors/ imports no twin and no controllers;
- no import circle anywhere in twin/, controllers/ and sensors/;
- loading a scenario and building its autopilot settings import no MuJoCo (a fresh process);
- no folder of twin/ holds more than eight modules (controllers/ is the vehicle's software in
  one flat room, as its block diagram), no function in twin/, controllers/ or sensors/ is
  longer than 120 lines, none in the loop's modules longer than 80.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

ALLOWED = {
    "controllers": {"numpy", "scipy", "casadi", "filterpy", "controllers"},
    "sensors": {"numpy", "mujoco", "cv2", "sensors"},
}
PACKAGES = ("twin", "controllers", "sensors")
MAX_MODULES = 8
MAX_FUNCTION_LINES = 120
MAX_LOOP_FUNCTION_LINES = 80
LOOP_MODULES = ("twin/run/loop.py", "twin/run/clocks.py")


def _import_nodes(path: Path) -> list[tuple[int, str, list[str]]]:
    """(line, module, names imported from it) of every import in a file (a relative import names
    its package)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = path.parent.name if node.level else (node.module or "")  # relative: its package
            out.append((node.lineno, module, [a.name for a in node.names]))
    return out


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, top-level module) of every import in a file; relative imports name their package."""
    return [(line, module.split(".")[0]) for line, module, _ in _import_nodes(path)]


def _module_file(name: str) -> Path | None:
    """The file of a project module (a package's __init__.py), None outside the project."""
    base = ROOT.joinpath(*name.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _graph() -> dict[Path, set[Path]]:
    """The project's modules and the project modules each imports: ``from a.b import c`` goes to
    a/b/c.py when c is a module, else to a/b."""
    files = [f for p in PACKAGES for f in sorted((ROOT / p).rglob("*.py"))]
    graph: dict[Path, set[Path]] = {}
    for f in files:
        edges = set()
        for _, module, names in _import_nodes(f):
            if module.split(".")[0] not in PACKAGES:
                continue
            targets = [_module_file(f"{module}.{n}") for n in names] if names else []
            if not names or not all(targets):
                targets = [_module_file(module)]
            edges |= {t for t in targets if t is not None and t != f}
        graph[f] = edges
    return graph


def _cycle(graph: dict[Path, set[Path]]) -> list[Path] | None:
    """One import circle of the graph, or None."""
    state: dict[Path, int] = {}
    stack: list[Path] = []

    def visit(node: Path) -> list[Path] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)) is not None:
            return found
    return None


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_a_package_imports_only_what_its_boundary_allows(package: str) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, package
    bad = [
        f"{f.relative_to(ROOT)}:{line} imports {mod}"
        for f in files
        for line, mod in _imports(f)
        if mod not in ALLOWED[package] and mod not in sys.stdlib_module_names and mod != "__future__"
    ]
    assert not bad, "forbidden imports: " + "; ".join(bad)


def test_the_check_sees_a_forbidden_import(tmp_path: Path) -> None:
    """The checker itself: an import inside a function is found too."""
    f = tmp_path / "controllers" / "x.py"
    f.parent.mkdir()
    f.write_text("import numpy\n\ndef g():\n    from twin.sim import Twin\n    import mujoco.viewer\n")
    assert _imports(f) == [(1, "numpy"), (4, "twin"), (5, "mujoco")]


def test_no_import_circle() -> None:
    graph = _graph()
    assert len(graph) > 40 and sum(len(e) for e in graph.values()) > 100  # it read the project
    cycle = _cycle(graph)
    assert cycle is None, "import circle: " + " -> ".join(str(p.relative_to(ROOT)) for p in cycle)


def test_the_circle_check_finds_a_circle() -> None:
    a, b, c = ROOT / "a.py", ROOT / "b.py", ROOT / "c.py"
    assert _cycle({a: {b}, b: {c}, c: set()}) is None
    assert _cycle({a: {b}, b: {c}, c: {a}}) == [a, b, c, a]


def test_loading_a_scenario_and_its_autopilot_settings_import_no_mujoco() -> None:
    """The vehicle's computer reads its settings without the simulator: a fresh process loads a
    shipped scenario and builds its AutopilotConfig, and mujoco is never imported."""
    code = (
        "import sys\n"
        "from twin import autopilot_config, load_scenario\n"
        "sc = load_scenario('scenarios/paper_curve_2obs_robust.toml')\n"
        "cfg = autopilot_config(sc)\n"
        "assert cfg.fins.max_hz == 20.0 and cfg.obstacle_slots == 3, cfg\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('mujoco', 'cv2', 'rerun')))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]", res.stdout


def test_no_folder_of_the_twin_holds_more_than_eight_modules() -> None:
    folders = [ROOT / "twin", *(d for d in (ROOT / "twin").rglob("*") if d.is_dir())]
    sizes = {
        d.relative_to(ROOT).as_posix(): len([f for f in d.glob("*.py") if f.name != "__init__.py"])
        for d in folders
    }
    assert {"twin/scenario", "twin/physics", "twin/run", "twin/io", "twin/study"} <= set(sizes)
    assert all(n <= MAX_MODULES for n in sizes.values()), sizes


def test_functions_stay_short() -> None:
    long = []
    for package in PACKAGES:
        for f in sorted((ROOT / package).rglob("*.py")):
            rel = f.relative_to(ROOT).as_posix()
            limit = MAX_LOOP_FUNCTION_LINES if rel in LOOP_MODULES else MAX_FUNCTION_LINES
            for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    lines = node.end_lineno - node.lineno + 1
                    if lines > limit:
                        long.append(f"{rel}:{node.lineno} {node.name} ({lines} lines > {limit})")
    assert not long, "; ".join(long)


def test_the_old_module_names_still_import_with_a_warning() -> None:
    """Users' scripts that import a module by its name before the sub-packages keep working:
    the old name gives the very module at its new place, with a DeprecationWarning naming it."""
    code = (
        "import importlib, warnings\n"
        "import twin\n"
        "for old, new in sorted(twin.MOVED.items()):\n"
        "    with warnings.catch_warnings(record=True) as seen:\n"
        "        warnings.simplefilter('always')\n"
        "        module = importlib.import_module(old)\n"
        "    assert any(new in str(w.message) and w.category is DeprecationWarning for w in seen), old\n"
        "    assert module is importlib.import_module(new), old\n"
        "from twin.loop import ClosedLoop\n"
        "from twin.run.loop import ClosedLoop as New\n"
        "assert ClosedLoop is New\n"
        "print(len(twin.MOVED))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    assert int(res.stdout) >= 14
