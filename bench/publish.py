"""What every bench script needs to report: the machine line and its docs section.

The benches are modules of the ``bench`` package, run from the repository's root as
``python -m bench.bench_X`` against the installed ``daq``/``calib``/``drivers``; they
import this one as ``from .publish import machine, write_section``.
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
from pathlib import Path
from typing import Iterable

import numpy as np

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


def raw_arrivals(files: Iterable[Path]) -> dict[str, np.ndarray]:
    """``/lvdt/raw`` of a session's files, in log-time order: ``arrival`` (ns, when the
    acquisition loop read the sample: what its jitter is measured on; the log time is
    the board's clock), ``log_time`` (ns) and ``seq``. Read through the product's one
    CRC-checked read path (daq.mcapfile); a file that lost data is refused by name."""
    from daq.mcapfile import read_mcap_file
    arrival, log_time, seq = [], [], []
    for f in files:
        c = read_mcap_file(f, channels_of={"/lvdt/raw"})
        if c.data_lost:
            raise RuntimeError(f"{f}: lost data: {c.damage or c.cut}")
        for m in c.messages:
            d = json.loads(m.data)
            arrival.append(d["arrival"]["sec"] * 1_000_000_000 + d["arrival"]["nsec"])
            log_time.append(m.log_time)
            seq.append(d["seq"])
    order = np.argsort(np.array(log_time, dtype=np.int64), kind="stable")
    return {k: np.array(v, dtype=np.int64)[order]
            for k, v in (("arrival", arrival), ("log_time", log_time), ("seq", seq))}
