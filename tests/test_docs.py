"""The user documentation keeps up with the commands: none missing, no option forgotten."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from daq.cli.main import build_parser

ROOT = Path(__file__).resolve().parents[1]


def _commands(parser: argparse.ArgumentParser, prefix: str = "daqctl"):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield f"{prefix} {name}", sub
                yield from _commands(sub, f"{prefix} {name}")


def _sections(text: str) -> dict[str, str]:
    parts = re.split(r"^### (.+)$", text, flags=re.M)
    return {parts[i].strip(): parts[i + 1] for i in range(1, len(parts), 2)}


def test_every_command_and_option_is_in_docs_commands():
    sections = _sections((ROOT / "docs/commands.md").read_text())
    missing = []
    for path, sub in _commands(build_parser()):
        if path not in sections:
            missing.append(path)
            continue
        for action in sub._actions:
            for opt in action.option_strings:
                if opt.startswith("--") and opt not in sections[path]:
                    missing.append(f"{path} {opt}")
    assert not missing, f"docs/commands.md lacks: {', '.join(missing)}"


def test_readme_tour_names_every_top_level_command():
    readme = (ROOT / "README.md").read_text()
    tour = readme[readme.index("## A tour of the commands"):readme.index("## Documentation")]
    top = {path.split()[1] for path, _ in _commands(build_parser())}
    missing = sorted(c for c in top if f"daqctl {c}" not in tour)
    assert not missing, f"README tour lacks: {', '.join(missing)}"


def test_readme_links_point_at_files():
    readme = (ROOT / "README.md").read_text()
    for target in re.findall(r"\]\(([^)#]+)\)", readme):
        if "://" not in target:
            assert (ROOT / target).exists(), f"README links to missing {target}"


def test_the_part_names_the_docs_show_are_those_the_writer_makes():
    """``X.mcap``, ``X-002.mcap`` (and ``X-001.mcap`` when split): never ``X_001.mcap``."""
    import re
    for doc in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]:
        names = re.findall(r"[\w<>]+[-_]\d{3}\.mcap", doc.read_text(encoding="utf-8"))
        assert all(re.fullmatch(r"[\w<>]+-\d{3}\.mcap", n) for n in names), (doc.name, names)
