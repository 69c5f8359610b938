"""Regenerate docs/commands.md from the parsers of daqd and daqctl.

Run ``python tools/commands_md.py`` after changing a command or an option; the page
is every ``--help`` at 100 columns, in the parsers' order, under the header below. Prose
written under a command's help block (after its closing fence) is kept.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

HEADER = """# Commands

Every command and option, as `--help` prints them (generated from the parsers by
`tools/commands_md.py`; `tests/test_docs.py` fails when a command or option is missing
here).

Exit codes of `daqctl`: 0 success; 1 a refusal or failure, with one line on stderr
saying why; 2 a usage error (a command group without its subcommand prints the group's
help); 130 interrupted. `daqctl` alone prints its help. `--config FILE` is accepted
before or after the subcommand. `daqd` exit codes are in [daemon.md](daemon.md).
"""


def notes(text: str) -> dict[str, str]:
    """Each section's prose after its help block, by heading line."""
    out = {}
    for m in re.finditer(r"^(#{2,3} [^\n]+)\n\n```\n.*?\n```\n(.*?)(?=^#{2,3} |\Z)", text,
                         re.S | re.M):
        if m.group(2).strip():
            out[m.group(1)] = "\n" + m.group(2).strip("\n") + "\n"
    return out


def main() -> None:
    os.environ["COLUMNS"] = "100"
    from daq.cli.main import build_parser, iter_parsers
    from daq.daemon.daqd import build_parser as daqd_parser
    from daq.liveview.bridge import build_parser as bridge_parser

    page = ROOT / "docs" / "commands.md"
    kept = notes(page.read_text(encoding="utf-8")) if page.exists() else {}
    sections = [("## daqd", daqd_parser()), ("## daqd-foxglove", bridge_parser())]
    sections += [("## daqctl" if p.prog == "daqctl" else f"### {p.prog}", p)
                 for p in iter_parsers(build_parser())]
    parts = [HEADER] + [f"{head}\n\n```\n{p.format_help()}```\n{kept.get(head, '')}"
                        for head, p in sections]
    page.write_text("\n".join(parts), encoding="utf-8")


if __name__ == "__main__":
    main()
