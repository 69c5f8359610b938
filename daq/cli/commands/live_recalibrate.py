"""``daqctl recalibrate --live`` and ``--cancel``: the client of the daemon's calibration job.

The job runs in ``daqd`` (:mod:`daq.daemon.caljob`); this only starts it, shows its progress
and, on Ctrl-C, cancels it. Closing the terminal does not cancel it (``daqctl
status`` shows it; ``daqctl recalibrate --cancel`` stops it).

Progress (:mod:`.jobscreen`): on a terminal a block of lines redrawn in place (each
fitted parameter's predicted 1-sigma against the target, workspace coverage, where
to move next, wrapped to the terminal's width); without one a line when something
changes, at most one every 5 s; with ``--json`` only the final record. The end is the
verdict :mod:`.verdict` words for ``recalibrate --from`` too. Exit code 0 when a
version was accepted (written, or would be with ``--dry-run``), 1 when refused or
failed, 130 when cancelled with Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, TextIO

from ...errors import CliError
from ...schemas import JOB_FINAL_STATES
from . import daemon_call, socket_path
from .fitinput import parse_gains
from ..jobscreen import PlainLog, Screen, fit_terminal, progress_line

__all__ = ["run", "job_line"]

#: Seconds between two status requests while a job runs.
POLL_S = 0.5


def job_line(job: dict[str, Any] | None) -> str | None:
    """``daqctl status``'s line for the running (or last) calibration job."""
    if not job:
        return None
    head = f"calib job    {job['job']} {job['state']}"
    if job["state"] in JOB_FINAL_STATES:
        return f"{head}: {job.get('message', '')}"
    return f"{head}: {progress_line(job)}"


def run(args: argparse.Namespace) -> int:
    """``--cancel``, or ``--live`` until the job ends."""
    if args.cancel:
        st = daemon_call(args, "recalibrate_cancel", needed_by="--live")
        print(f"calibration job {st['job']} {st['state']}: {st['message']}"
              + (f" (capture session {st['session']} kept)" if st.get("session") else ""))
        return 0
    request: dict[str, Any] = {"params": args.params, "dry_run": bool(args.dry_run)}
    if args.replaced is not None:
        request["replaced"] = args.replaced
    if args.gains:
        request["gains"] = parse_gains(args.gains)
    if args.target_sigma is not None:
        request["target_sigma_mm"] = args.target_sigma
    if args.duration is not None:
        request["duration_s"] = args.duration
    st = daemon_call(args, "recalibrate_start", needed_by="--live", **request)
    job = st["job"]
    out = sys.stdout
    tty = not args.json and out.isatty()
    if not args.json:
        print(fit_terminal(f"calibration job {job} started in daqd: move the joint by hand "
                           "through the whole workspace (Ctrl-C cancels; closing this "
                           "terminal does not)", tty), flush=True)
    try:
        st = _follow(args, job, out, tty)
    except KeyboardInterrupt:
        if tty:
            out.write("\n")
        st = daemon_call(args, "recalibrate_cancel", needed_by="--live")
        if args.json:
            print(json.dumps(_final(st), indent=2))
        else:
            print(fit_terminal(f"calibration job {job} cancelled: nothing written" + (
                f" (capture session {st['session']} kept)" if st.get("session") else ""), tty))
        return 130
    if args.json:
        print(json.dumps(_final(st), indent=2))
    else:
        print(fit_terminal(_summary(st), tty))
    return 0 if st["state"] == "accepted" else 1


def _follow(args: argparse.Namespace, job: str, out: TextIO, tty: bool) -> dict[str, Any]:
    """Poll the job until it ends, showing its progress; its final status."""
    from ...control import ControlClient, ControlError
    plain = PlainLog(out)
    try:
        with ControlClient(socket_path(args), timeout=10.0) as client, Screen(out) as screen:
            while True:
                st = client.call("recalibrate_status")
                if st is None or st["job"] != job:
                    raise CliError(f"calibration job {job} is no longer known to daqd "
                                   "(restarted?)")
                if st["state"] in JOB_FINAL_STATES:
                    if tty:
                        screen.clear()
                    return dict(st)
                if args.json:
                    pass
                elif tty:
                    screen.draw(st)
                else:
                    plain.show(st, time.monotonic())
                until = time.monotonic() + POLL_S
                while time.monotonic() < until:
                    time.sleep(0.05)
                    if tty and screen.resized:     # SIGWINCH: the same status, new width
                        screen.draw()
    except ControlError as exc:
        raise CliError(f"calibration job {job}: lost the daemon ({exc}); the job may still "
                       "run: see daqctl status") from None


def _final(st: dict[str, Any]) -> dict[str, Any]:
    """The ``--json`` record: the job's end, its last progress and the version."""
    keys = ("job", "state", "message", "session", "elapsed_s", "usable_poses", "kept_poses",
            "target_sigma", "parameters", "coverage", "started_from", "version")
    return {k: st[k] for k in keys if k in st}


def _summary(st: dict[str, Any]) -> str:
    """The job's end: what happened, the capture, and for a version its verdict
    (:func:`.verdict.verdict_lines`, as ``recalibrate --from`` says it)."""
    from ..verdict import start_label, verdict_lines
    lines = [f"calibration job {st['job']} {st['state']}: {st['message']}",
             f"  capture session {st.get('session')}: {st.get('elapsed_s', 0.0):.1f} s of "
             f"motion, {st.get('usable_poses', 0)} usable poses, {st.get('kept_poses', 0)} "
             "kept"]
    rec = st.get("version")
    if rec:
        start = st.get("started_from") or {}
        lines += verdict_lines(rec, start.get("parameters", {}), start.get("std", {}),
                               start_label(start.get("version")))
    return "\n".join(lines)
