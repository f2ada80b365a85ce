"""The package boundaries of ARCHITECTURE.md, checked on every import statement (module level or
inside a function): controllers/ is the vehicle's software and runs unchanged on the vehicle, so
it imports neither the twin, the sensors, MuJoCo, OpenCV nor Rerun."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest
from conftest import ROOT

ALLOWED = {
    "controllers": {"numpy", "scipy", "casadi", "filterpy", "controllers"},
    "sensors": {"numpy", "mujoco", "cv2", "sensors"},
}


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, top-level module) of every import in a file; relative imports name their package."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            out.append((node.lineno, path.parent.name if node.level else (node.module or "").split(".")[0]))
    return out


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_a_package_imports_only_what_its_boundary_allows(package: str) -> None:
    files = sorted((ROOT / package).glob("*.py"))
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
