"""What every bench script needs to report: the machine line and its docs section.

The scripts import it as a sibling (``from report import machine, write_section``):
Python puts a script's own folder first on ``sys.path``, so this works from any cwd.
"""

from __future__ import annotations

import os
import platform
import re
import subprocess
from pathlib import Path

#: The file every script writes its ``## `` section into.
BENCHMARKS_MD = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"


def machine() -> str:
    """``"<lscpu model name>, <n> cores, Python <x.y.z>"``, for the line under a heading."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        model = next(line.split(":", 1)[1].strip() for line in out.splitlines()
                     if line.startswith("Model name:"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        model = platform.processor() or "unknown CPU"
    return f"{model}, {os.cpu_count()} cores, Python {platform.python_version()}"


def write_section(title: str, text: str, path: Path = BENCHMARKS_MD) -> None:
    """Replace the section headed ``title`` in ``path`` by ``text``, or append it.

    ``title``: the heading line, e.g. ``"## Drivers"``; ``text`` starts with it. The
    section runs to the next ``## `` heading (``###`` subsections belong to it) or the
    end of the file; one blank line is kept before the next heading.
    """
    if not (title.startswith("## ") and text.startswith(title + "\n")):
        raise ValueError(f"write_section: text must start with the heading {title!r}")
    doc = path.read_text(encoding="utf-8")
    text = text.rstrip("\n")
    m = re.search(rf"^{re.escape(title)}\n.*?(?=^## |\Z)", doc, re.S | re.M)
    if m:
        tail = doc[m.end():]
        doc = doc[:m.start()] + text + ("\n\n" if tail else "\n") + tail
    else:
        doc = doc.rstrip("\n") + "\n\n" + text + "\n"
    path.write_text(doc, encoding="utf-8")


def publish(title: str, lines: list[str], write: bool) -> None:
    """Print the section made of ``lines`` (starting with its heading ``title``) and,
    with ``write``, put it in docs/benchmarks.md (:func:`write_section`)."""
    text = "\n".join(lines)
    print("\n" + text)
    if write:
        write_section(title, text)
