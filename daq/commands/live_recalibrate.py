"""``daqctl recalibrate --live`` and ``--cancel``: the client of the daemon's calibration job.

The job runs in ``daqd`` (:mod:`daq.caljob`); this only starts it, shows its progress
and, on Ctrl-C, cancels it. Closing the terminal does not cancel it (``daqctl
status`` shows it; ``daqctl recalibrate --cancel`` stops it).

Progress: on a terminal one line updated in place (elapsed time, usable poses, each
fitted parameter's predicted 1-sigma against the target, workspace coverage, where
to move next); plain lines, one a second, when not a terminal; with ``--json`` only
the final record. Exit code 0 when a version was accepted (written, or would be with
``--dry-run``), 1 when refused or failed, 130 when cancelled with Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from typing import Any, TextIO

from ..errors import CliError
from . import not_running, socket_path

__all__ = ["run", "job_line", "progress_line"]

#: Seconds between two status requests while a job runs.
POLL_S = 0.5
#: Job states that end it (daq.caljob.FINAL_STATES, without importing numpy here).
FINAL = ("accepted", "refused", "cancelled", "failed")


def _sigma(p: dict[str, Any]) -> str:
    s = p.get("sigma")
    return "?" if s is None else (f"{s:.3f}" if p.get("unit") == "mm" else f"{s:.4f}")


def progress_line(st: dict[str, Any]) -> str:
    """One line of progress from a job's status (or a ``/calibration/progress`` record)."""
    params = st.get("parameters") or []
    sigmas = " ".join(f"{p['name']} {_sigma(p)}" for p in params)
    target = st.get("target_sigma")
    parts = [f"{st.get('elapsed_s', 0.0):5.1f} s", f"{st.get('usable_poses', 0)} poses"]
    if st.get("phase", st.get("state")) == "deciding":
        parts.insert(0, "deciding on the kept poses:")
    if sigmas:
        parts.append(f"sigma {sigmas} (target {target:g} mm)")
    parts.append(f"coverage {100 * st.get('coverage', 0.0):.0f} %")
    if st.get("next_move"):
        parts.append(f"next: {st['next_move']}")
    return "  ".join(parts)


def job_line(job: dict[str, Any] | None) -> str | None:
    """``daqctl status``'s line for the running (or last) calibration job."""
    if not job:
        return None
    head = f"calib job    {job['job']} {job['state']}"
    if job["state"] in FINAL:
        return f"{head}: {job.get('message', '')}"
    return f"{head}: {progress_line(job)}"


def _call(args: argparse.Namespace, cmd: str, **kw: Any) -> Any:
    from ..control import ControlError, DaemonNotRunning, request
    sock = socket_path(args)
    try:
        return request(sock, cmd, **kw)
    except DaemonNotRunning:
        raise CliError(f"{not_running(args, sock)}; --live needs the daemon") from None
    except ControlError as exc:
        raise CliError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    """``--cancel``, or ``--live`` until the job ends."""
    if args.cancel:
        st = _call(args, "recalibrate_cancel")
        print(f"calibration job {st['job']} {st['state']}: {st['message']}"
              + (f" (capture session {st['session']} kept)" if st.get("session") else ""))
        return 0
    request: dict[str, Any] = {"params": args.params, "dry_run": bool(args.dry_run)}
    if args.replaced is not None:
        request["replaced"] = args.replaced
    if args.gains:
        from .calibration import parse_gains
        request["gains"] = parse_gains(args.gains)
    if args.target_sigma is not None:
        request["target_sigma_mm"] = args.target_sigma
    if args.duration is not None:
        request["duration_s"] = args.duration
    st = _call(args, "recalibrate_start", **request)
    job = st["job"]
    out = sys.stdout
    tty = not args.json and out.isatty()
    if not args.json:
        print(f"calibration job {job} started in daqd: move the joint by hand through the "
              "whole workspace (Ctrl-C cancels; closing this terminal does not)", flush=True)
    try:
        st = _follow(args, job, out, tty)
    except KeyboardInterrupt:
        if tty:
            out.write("\n")
        st = _call(args, "recalibrate_cancel")
        if args.json:
            print(json.dumps(_final(st), indent=2))
        else:
            print(f"calibration job {job} cancelled: nothing written"
                  + (f" (capture session {st['session']} kept)" if st.get("session") else ""))
        return 130
    if args.json:
        print(json.dumps(_final(st), indent=2))
    else:
        print(_summary(st))
    return 0 if st["state"] == "accepted" else 1


def _follow(args: argparse.Namespace, job: str, out: TextIO, tty: bool) -> dict[str, Any]:
    """Poll the job until it ends, showing its progress; its final status."""
    from ..control import ControlClient, ControlError
    last_plain = 0.0
    try:
        with ControlClient(socket_path(args), timeout=10.0) as client:
            while True:
                st = client.call("recalibrate_status")
                if st is None or st["job"] != job:
                    raise CliError(f"calibration job {job} is no longer known to daqd "
                                   "(restarted?)")
                if st["state"] in FINAL:
                    if tty:
                        out.write("\r\x1b[K")
                    return dict(st)
                if args.json:
                    pass
                elif tty:
                    width = shutil.get_terminal_size((100, 20)).columns
                    out.write("\r\x1b[K" + progress_line(st)[:max(width - 1, 20)])
                    out.flush()
                elif time.monotonic() - last_plain >= 1.0 and st.get("parameters"):
                    print(progress_line(st), flush=True)
                    last_plain = time.monotonic()
                time.sleep(POLL_S)
    except ControlError as exc:
        raise CliError(f"calibration job {job}: lost the daemon ({exc}); the job may still "
                       "run: see daqctl status") from None


def _final(st: dict[str, Any]) -> dict[str, Any]:
    """The ``--json`` record: the job's end, its last progress and the version."""
    keys = ("job", "state", "message", "session", "elapsed_s", "usable_poses", "kept_poses",
            "target_sigma", "parameters", "coverage", "started_from", "version")
    return {k: st[k] for k in keys if k in st}


def _summary(st: dict[str, Any]) -> str:
    lines = [f"calibration job {st['job']} {st['state']}: {st['message']}",
             f"  capture session {st.get('session')}: {st.get('elapsed_s', 0.0):.1f} s of "
             f"motion, {st.get('usable_poses', 0)} usable poses, {st.get('kept_poses', 0)} "
             f"kept, coverage {100 * st.get('coverage', 0.0):.0f} %"]
    rec = st.get("version")
    old = (st.get("started_from") or {}).get("parameters", {})
    if rec:
        lines.append(f"  parameter        old  ->      new     1-sigma    change   (from "
                     f"{st['started_from']['label']})")
        for n in rec.get("identified", []):
            new, was = rec["parameters"][n], old.get(n, float("nan"))
            lines.append(f"  {n:<9} {was:10.4f} -> {new:10.4f}  +- {rec['std'][n]:<8.4f} "
                         f"{new - was:+9.4f}")
    return "\n".join(lines)
