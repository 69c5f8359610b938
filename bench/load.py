"""The two machines the timing benches compare: quiet, and with every core busy.

The benches import it as ``from .load import ...``, as they do ``report``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time
from typing import Callable, Iterator

#: Condition names, in the order the benches run them.
CONDITIONS = ("quiet", "loaded")
CORES = os.cpu_count() or 1


class CpuLoad:
    """One busy-looping child process per core, for the duration of a ``with``."""

    def __init__(self, processes: int = CORES) -> None:
        self.processes = processes
        self._children: list[subprocess.Popen[bytes]] = []

    def __enter__(self) -> "CpuLoad":
        for _ in range(self.processes):
            self._children.append(subprocess.Popen([sys.executable, "-c", "while True: pass"]))
        time.sleep(1.0)                                # let them reach full speed
        return self

    def __exit__(self, *exc: object) -> None:
        for child in self._children:                   # ours, by handle
            child.kill()
        for child in self._children:
            child.wait()


@contextlib.contextmanager
def machine_as(condition: str) -> Iterator[None]:
    """The machine in ``condition`` (one of :data:`CONDITIONS`) for a ``with`` block."""
    if condition == "loaded":
        with CpuLoad():
            yield
    else:
        yield


def timed_run_args(doc: str, section: str, seconds: float, quick_s: float,
                   more: Callable[[argparse.ArgumentParser], None] | None = None
                   ) -> tuple[argparse.Namespace, float]:
    """The options every such bench takes: ``--seconds``, ``--quick``, ``--write-docs``
    (and what ``more`` adds); returns the parsed options and the seconds per run."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=seconds, help="per run")
    ap.add_argument("--quick", action="store_true", help=f"{quick_s:g} s per run")
    ap.add_argument("--write-docs", action="store_true",
                    help=f"replace the '{section}' section of docs/benchmarks.md")
    if more is not None:
        more(ap)
    args = ap.parse_args()
    return args, quick_s if args.quick else args.seconds
