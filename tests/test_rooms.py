"""The rooms' one way of dependence (docs/architecture.md): ``calib/`` imports neither
``daq`` nor ``drivers``, and ``drivers/`` does not import ``daq``, not even late inside
a function; inside ``daq/`` the three programs' rooms (``daq.daemon``, ``daq.cli``,
``daq.liveview``) import only the shared modules at the top of ``daq/``, never each
other, and the shared ones import no room; and no module imports, however late, one
that imports it back."""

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


def _runs(node: ast.AST, typing_too: bool = False) -> list[ast.AST]:
    """The statements under ``node`` that run: an ``if TYPE_CHECKING:`` body never does
    (unless ``typing_too``: a type named from another room is a dependence on it too)."""
    out: list[ast.AST] = []
    for child in ast.iter_child_nodes(node):
        if (isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test)
                and not typing_too):
            out += [n for s in child.orelse for n in (s, *_runs(s))]
        else:
            out += [child, *_runs(child, typing_too)]
    return out


def import_graph(roots: list[Path], typing_too: bool = False) -> dict[str, dict[str, int]]:
    """Module -> {module of these packages it imports: line}, at any depth (a late import
    inside a function too, relative or absolute), leaving out type-checking-only imports
    unless ``typing_too``. ``from P import n`` imports the module ``P.n`` when there is
    one, else ``P``."""
    files: dict[str, tuple[Path, bool]] = {}
    for root in roots:
        for f in sorted(root.rglob("*.py")):
            parts = [root.name, *f.relative_to(root).with_suffix("").parts]
            is_pkg = parts[-1] == "__init__"
            files[".".join(parts[:-1] if is_pkg else parts)] = (f, is_pkg)
    graph: dict[str, dict[str, int]] = {}
    for name, (f, is_pkg) in files.items():
        here = name.split(".") if is_pkg else name.split(".")[:-1]
        edges = graph.setdefault(name, {})
        for node in _runs(ast.parse(f.read_text(encoding="utf-8"), str(f)), typing_too):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = (".".join(here[:len(here) - node.level + 1]
                                 + ([node.module] if node.module else []))
                        if node.level else node.module or "")
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base
                           for a in node.names]
            else:
                continue
            for t in targets:
                if t in files and t != name:
                    edges.setdefault(t, node.lineno)
    return graph


def import_cycles(roots: list[Path]) -> list[str]:
    """Every import circle among the modules of ``roots`` found by a depth-first walk,
    each as ``a -> b (line) -> a`` with the line of each import."""
    graph = import_graph(roots)
    found: list[str] = []
    done: set[str] = set()

    def walk(mod: str, path: list[str]) -> None:
        for dep, line in sorted(graph[mod].items()):
            if dep in path:
                ring = path[path.index(dep):] + [dep]
                found.append(" -> ".join([ring[0]] + [f"{b} (line {graph[a][b]})"
                                                      for a, b in zip(ring, ring[1:])]))
            elif dep not in done:
                walk(dep, path + [dep])
        done.add(mod)

    for mod in sorted(graph):
        if mod not in done:
            walk(mod, [mod])
    return found


def test_no_import_circle_in_the_tree():
    """No module of calib/, daq/ or drivers/ imports, however late, one that imports it
    back (the import that runs first would meet a half-initialised module)."""
    roots = [ROOT / "calib", ROOT / "daq", ROOT / "drivers"]
    graph = import_graph(roots)
    assert "daq.cli.commands.live_recalibrate" in graph["daq.cli.commands.calibration"]  # a late one
    assert not import_cycles(roots)


def test_an_import_circle_is_found_and_named(tmp_path):
    """A planted circle through a late relative import is named with its lines; a
    type-checking-only import (b -> c -> b) is none."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("import os\n\n\ndef f():\n    from .sub import b\n")
    (pkg / "sub" / "b.py").write_text("from typing import TYPE_CHECKING\n"
                                      "if TYPE_CHECKING:\n    from ..c import C\n"
                                      "from .. import a\n")
    (pkg / "c.py").write_text("import pkg.sub.b\n")
    assert import_cycles([pkg]) == ["pkg.a -> pkg.sub.b (line 5) -> pkg.a (line 4)"]
    (pkg / "a.py").write_text("import os\n")        # b -> a, c -> b: no circle left
    assert import_cycles([pkg]) == []


PROGRAMS = ("daq.daemon", "daq.cli", "daq.liveview")


def room_of(module: str, programs: tuple[str, ...] = PROGRAMS) -> str | None:
    """The program's room a module lives in, or None for a shared one."""
    return next((p for p in programs if module == p or module.startswith(p + ".")), None)


def room_crossings(roots: list[Path], top: str, programs: tuple[str, ...] = PROGRAMS) -> list[str]:
    """Every import, however late (and type-checking-only ones too), from one program's
    room into another's, or from a shared module of ``top`` into any room."""
    bad = []
    for mod, deps in sorted(import_graph(roots, typing_too=True).items()):
        if not (mod == top or mod.startswith(top + ".")):
            continue
        here = room_of(mod, programs)
        for dep, line in sorted(deps.items()):
            there = room_of(dep, programs)
            if there is not None and there != here:
                bad.append(f"{mod} (line {line}) imports {dep}: "
                           f"{'the shared ' + top if here is None else here} may not use {there}")
    return bad


def test_each_program_imports_only_its_own_room_and_the_shared_modules():
    """``daq.cli`` never imports ``daq.daemon`` nor ``daq.liveview``, nor they it nor each
    other; what more than one program needs sits at the top of ``daq/`` and imports no
    room."""
    roots = [ROOT / "daq"]
    graph = import_graph(roots)
    for room in PROGRAMS:
        assert any(room_of(m) == room for m in graph), room        # the rooms exist
    assert "daq.control" in graph["daq.cli.commands.tail"]             # and use the shared
    assert not room_crossings(roots, "daq")


def test_a_crossing_between_rooms_is_found_and_named(tmp_path):
    """Planted: a late import from one room into another, a type-checking-only one, and a
    shared module importing a room are each named; a room using a shared one is fine."""
    pkg = tmp_path / "pkg"
    for d in ("", "a", "b"):
        (pkg / d).mkdir(exist_ok=True)
        (pkg / d / "__init__.py").write_text("")
    (pkg / "shared.py").write_text("import os\n")
    (pkg / "a" / "x.py").write_text("from .. import shared\n\n\ndef f():\n    from ..b import y\n")
    (pkg / "b" / "y.py").write_text("from typing import TYPE_CHECKING\n"
                                    "if TYPE_CHECKING:\n    from pkg.a.x import f\n")
    programs = ("pkg.a", "pkg.b")
    assert room_crossings([pkg], "pkg", programs) == [
        "pkg.a.x (line 5) imports pkg.b.y: pkg.a may not use pkg.b",
        "pkg.b.y (line 3) imports pkg.a.x: pkg.b may not use pkg.a"]
    (pkg / "shared.py").write_text("from .a import x\n")
    assert "pkg.shared (line 1) imports pkg.a.x: the shared pkg may not use pkg.a" \
        in room_crossings([pkg], "pkg", programs)
    (pkg / "shared.py").write_text("import os\n")
    (pkg / "a" / "x.py").write_text("from .. import shared\n")
    (pkg / "b" / "y.py").write_text("import pkg.shared\n")
    assert room_crossings([pkg], "pkg", programs) == []


def test_every_package_and_its_data_is_shipped():
    """``[tool.setuptools] packages`` names every package folder (one left out is left out
    of the wheel), and every package-data pattern matches a file."""
    import tomllib
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]
    listed = set(tool["setuptools"]["packages"])
    folders = {".".join(f.parent.relative_to(ROOT).parts)
               for room in ("calib", "daq", "drivers") for f in (ROOT / room).rglob("__init__.py")}
    assert listed == folders
    for package, patterns in tool["setuptools"]["package-data"].items():
        for pattern in patterns:
            assert list((ROOT / package.replace(".", "/")).glob(pattern)), (package, pattern)
