"""The rooms' one way of dependence (docs/architecture.md): ``calib/`` imports neither
``daq`` nor ``drivers``, and ``drivers/`` does not import ``daq``, not even late inside
a function."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_packages(path: Path) -> set[tuple[str, int]]:
    """(top-level package, line) of every absolute import in a module, at any depth."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found |= {(a.name.split(".")[0], node.lineno) for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add((node.module.split(".")[0], node.lineno))
    return found


@pytest.mark.parametrize("room, forbidden", [("calib", {"daq", "drivers"}),
                                             ("drivers", {"daq"})])
def test_a_room_imports_only_the_rooms_it_may_use(room, forbidden):
    modules = sorted((ROOT / room).rglob("*.py"))
    assert modules
    bad = [f"{m.relative_to(ROOT)}:{line} imports {pkg}" for m in modules
           for pkg, line in sorted(imported_packages(m)) if pkg in forbidden]
    assert not bad, bad
