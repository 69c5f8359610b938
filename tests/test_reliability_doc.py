"""docs/reliability.md names real tests: every ``tests/file.py::test`` in it exists, and
every row of its tables names at least one or says it is not yet covered."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "reliability.md"


def test_every_test_the_reliability_table_names_exists():
    text = DOC.read_text(encoding="utf-8")
    named = re.findall(r"`(tests/[\w/]+\.py)::(\w+)`", text)
    assert len(named) > 40
    missing = [f"{f}::{name}" for f, name in named
               if not (ROOT / f).is_file()
               or not re.search(rf"^\s*def {name}\(", (ROOT / f).read_text(), re.M)]
    assert not missing, f"docs/reliability.md names tests that do not exist: {missing}"


def test_every_row_names_a_test_or_says_it_has_none():
    rows = [ln for ln in DOC.read_text(encoding="utf-8").splitlines()
            if ln.startswith("| ") and not ln.startswith("| fault |")]
    assert rows
    for row in rows:
        assert "::" in row or "**not yet covered**" in row, row
