"""The package's import rules: each heavy dependency lives in the one folder whose job needs it.

libsumo and traci only in ``sumo/``; CasADi only in ``planning/``; torch only in
``prediction/``; nothing in ``prediction/`` or ``planning/`` imports ``sumo/`` (they work on
arrays and frozen types); ``types.py`` imports nothing of the package. Every import is found,
also those inside functions (lazy imports are how the package stays light at import time).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sumo_uasmpc"


def _imports(path: Path) -> set[str]:
    """Top-level module names and ``sumo_uasmpc.*`` module paths imported anywhere in a file."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def _modules() -> list[tuple[str, set[str]]]:
    return [(p.relative_to(PACKAGE).as_posix(), _imports(p)) for p in sorted(PACKAGE.rglob("*.py"))]


def _uses(imports: set[str], root: str) -> bool:
    return any(i == root or i.startswith(root + ".") for i in imports)


@pytest.mark.parametrize("dependency, home", [("libsumo", "sumo/"), ("traci", "sumo/"), ("casadi", "planning/"),
                                              ("torch", "prediction/")])
def test_a_heavy_dependency_is_imported_only_in_its_folder(dependency, home):
    offenders = [m for m, imports in _modules() if _uses(imports, dependency) and not m.startswith(home)]
    assert not offenders, f"{dependency} imported outside {home}: {offenders}"


def test_planning_and_prediction_never_import_the_sumo_runtime():
    offenders = [m for m, imports in _modules()
                 if m.startswith(("planning/", "prediction/")) and _uses(imports, "sumo_uasmpc.sumo")]
    assert not offenders, offenders


def test_types_imports_nothing_of_the_package():
    imports = _imports(PACKAGE / "types.py")
    assert not any(i == "sumo_uasmpc" or i.startswith("sumo_uasmpc.") for i in imports), imports


def test_the_rules_see_lazy_imports_too(tmp_path):
    """The checker itself: an import inside a function is found."""
    f = tmp_path / "m.py"
    f.write_text("def f():\n    import libsumo\n    from sumo_uasmpc.sumo import bridge\n")
    assert {"libsumo", "sumo_uasmpc.sumo", "sumo_uasmpc.sumo.bridge"} <= _imports(f)
