"""The lock (constraints.txt) is what a fresh machine installs: it must pin every
dependency pyproject.toml names, at a version its specifier allows, and the suite must be
running under it (else CI tested something a user will not get)."""

from __future__ import annotations

import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]


def _lock() -> dict[str, Version]:
    pins: dict[str, Version] = {}
    for number, line in enumerate((ROOT / "constraints.txt").read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        assert sep and version, f"constraints.txt:{number}: not an exact pin: {line!r}"
        pins[canonicalize_name(name)] = Version(version)
    return pins


def _declared() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        names += extra
    return [Requirement(r) for r in names]


def test_lock_pins_every_declared_dependency_within_its_specifier():
    pins = _lock()
    missing = [str(r) for r in _declared() if canonicalize_name(r.name) not in pins]
    assert not missing, f"constraints.txt does not pin {missing}: run tools/update_lock.py"
    outside = [f"{r} (locked {pins[canonicalize_name(r.name)]})" for r in _declared()
               if not r.specifier.contains(pins[canonicalize_name(r.name)], prereleases=True)]
    assert not outside, f"locked versions outside pyproject.toml's bounds: {outside}"


def test_build_backend_is_bounded_above():
    requires = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]["requires"]
    for req in map(Requirement, requires):
        assert any(s.operator in ("<", "<=", "==") for s in req.specifier), \
            f"build requirement {req} has no upper bound: a future release could break install"


def test_suite_runs_under_the_lock():
    """Every locked package that is installed here has the locked version."""
    wrong = []
    for name, version in _lock().items():
        try:
            installed = Version(metadata.version(name))
        except metadata.PackageNotFoundError:
            wrong.append(f"{name} not installed (locked {version})")
            continue
        if installed != version:
            wrong.append(f"{name} {installed} (locked {version})")
    assert not wrong, ("the suite is not running under constraints.txt "
                       "(pip install -c constraints.txt -e '.[test]'): " + ", ".join(wrong))
