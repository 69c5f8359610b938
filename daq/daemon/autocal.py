"""Autonomous calibration, the daemon's side: ``[calibration] auto = "propose"`` or
``"activate"`` (docs/calibration.md, "Autonomous calibration").

:class:`AutoCalibration` is a :class:`~daq.daemon.listeners.Listener` whose
``on_sample`` is one ``Mailbox.put``: nothing of it runs in the acquisition loop. Its
own thread keeps one long-lived worker process (:mod:`daq.daemon.autoworker`, through
:mod:`daq.daemon.workerlink` as the live job's: nice 10, one BLAS thread, bounded
acknowledged sends, a stalled one killed) and forwards to it the samples, the drift
watch's verdict once a second (:meth:`DriftWatch.status` under the calibration in
force) and each calibration that comes into force. What comes back is a fit's
:class:`calib.auto.Outcome`:

- ``proposed``: the poses it was fitted on are written as an ordinary small session
  (``auto-YYYYmmdd-HHMMSS-d02``: part file with SHA-256, index, derived values under
  the calibration in force) and the fit as a store version with ``activate=False``
  and the ``auto`` provenance (source, mode, the watch's verdict, the evidence, the
  one-line message), naming that session and its rows, so that ``daqctl
  recalibrate --from auto-... <Outcome.recalibrate_args>`` reproduces it. The journal,
  ``/daq/log``, ``status`` and the metrics say that a proposal waits, in one line.
- In ``"activate"`` mode a proposal the watch named, that every gate passed and whose
  move is within ``auto_plausible_mm`` is accepted (``store.accept(N, by="daqd
  (auto)")``) and loaded; the journal says so with how to undo it, and then what the
  watch says under it: ``ok`` -> confirmed, ``suspect`` -> it did not help. Beyond the
  bound it stays proposed, and the line says a person must look.
- Any other outcome (unchanged, refused, unidentified) is one line in the journal and
  on ``/daq/log``; nothing is written.

While a live recalibrate job runs no verdict is forwarded and no proposal is written
(the job decides the next calibration). At start, and whenever a calibration comes
into force, the store's open proposals on it count as decided: a restart does not
propose the same correction again.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from . import autoworker
from .autoprotocol import AutoFitted, AutoSpec, AutoState, InForce, Judged
from .jobprotocol import Ack, Ready, WorkerError
from .listeners import Listener, Mailbox, TaggedSample
from .workerlink import (DELAY, GAP, SEQ, START_TIMEOUT_S, STATUS, T_MONO, T_WALL,
                         WORKER_NICE, SampleNumbers, WorkerProcess)

if TYPE_CHECKING:
    from calib.auto import Outcome
    from calib.store import CalibrationRecord

    from ..config import CalibrationSettings, SessionSettings
    from ..session import SessionContext, SessionInfo
    from .acquisition import AcquisitionLoop
    from .caljob import CalibrationJobs
    from .calibration_in_force import ActiveCalibration, CalibrationSwitch
    from .health import DriftWatch

__all__ = ["AutoCalibration", "BY", "OFF_STATUS"]

log = logging.getLogger("daq.autocal")

#: Samples the mailbox holds between two forwards (5 minutes at 20 Hz: the worker's
#: start-up is covered; a worker that falls behind drops samples for the collection,
#: never for the recording).
MAILBOX_SAMPLES = 6000
#: Seconds between two passes of the thread (the worker's messages taken, its process
#: watched).
PASS_S = 0.5
#: Seconds between two forwards of the samples collected: the collector's cost is
#: mostly per call (2 ms per second of data in batches of 2 s, 7.5 ms in batches of
#: 0.25 s), and nothing here needs them sooner.
FORWARD_S = 2.0
#: Seconds between two verdicts forwarded (the watch's own period).
VERDICT_S = 1.0
#: Seconds before a worker that died or stalled is started again.
RESTART_S = 30.0
#: Who accepts a proposal in ``"activate"`` mode (the store records it).
BY = "daqd (auto)"


#: ``status --json``'s ``"auto"`` with ``auto = "off"``.
OFF_STATUS: dict[str, Any] = {"mode": "off", "poses": 0, "pending": None, "last": None,
                              "proposal": None}


class _WorkerGone(Exception):
    """The worker process died, stalled or failed to start; one line."""


class AutoCalibration(Listener):
    """The auto-calibrator in daqd: a listener, its thread and its worker process.

    Parameters
    ----------
    settings : CalibrationSettings
        ``auto`` (``"propose"`` or ``"activate"``), ``auto_window_h``,
        ``auto_plausible_mm`` and ``worker_stall_s``.
    loop, switch, health, jobs
        The acquisition loop (samples, ``/daq/log``), the calibration in force, the
        drift watch, the live jobs (none runs while a proposal is written).
    state_dir, session
        The store's directory; how sessions are written (chunk size, fsync).
    context : callable
        The session context of now (metadata, the calibration in force).
    reload : callable
        Loads the active calibration and swaps it in (``Daemon.reload_calibration``).
    model_source : str
        The base model's source, recorded in a version.
    rate_hz : float
        The board's nominal rate: seconds of motion from sample numbers.
    """

    name = "auto-calibration"

    def __init__(self, settings: "CalibrationSettings", *, loop: "AcquisitionLoop",
                 switch: "CalibrationSwitch", health: "DriftWatch", jobs: "CalibrationJobs",
                 state_dir: Path, session: "SessionSettings",
                 context: "Callable[[], SessionContext]",
                 reload: "Callable[[], ActiveCalibration]", model_source: str,
                 rate_hz: float) -> None:
        self.settings = settings
        self.mode = settings.auto
        self.loop, self.switch, self.health, self.jobs = loop, switch, health, jobs
        self.state_dir = state_dir
        self.session = session
        self.context = context
        self.reload = reload
        self.model_source = model_source
        self.rate_hz = rate_hz
        self.box: Mailbox[TaggedSample] = Mailbox(MAILBOX_SAMPLES)
        self.fits: Counter[str] = Counter()      # outcomes by status, since start
        self.state: dict[str, Any] = {}          # the worker's last AutoState
        self.last: dict[str, Any] | None = None  # the last outcome or follow-up, as shown
        self.proposal: dict[str, Any] | None = None    # the newest open proposal
        self.open_proposals = 0
        self.worker_pid: int | None = None
        self.problem: str | None = None          # why no worker runs now
        self.restarts = 0
        self._cal: "ActiveCalibration | None" = None    # what the worker was told
        #: the calibration ``last`` and ``proposal`` are of (:meth:`_catch_up`)
        self._shown: "ActiveCalibration | None" = None
        self._shown_lock = threading.Lock()
        self._verdict: dict[str, Any] = {}       # the last verdict forwarded
        #: a version activated here, to confirm, and whether it has come into force
        self._follow: tuple[int, bool] | None = None
        self._store_stamp: int | None = None     # calibrations/'s mtime at the last look
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="auto-calibration",
                                        daemon=True)

    # -- the loop's side ------------------------------------------------------------------
    def on_sample(self, item: TaggedSample) -> None:
        self.box.put(item)

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        self.loop.add_listener(self)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Unsubscribe, end the worker (it writes nothing), join the thread."""
        self.loop.remove_listener(self)
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def status(self) -> dict[str, Any]:
        """``status --json``'s ``"auto"``, of the calibration in force (a ``calib accept``
        just swapped in is not shown as a waiting proposal until this thread's next pass)."""
        self._catch_up()
        st = self.state
        return {"mode": self.mode, "poses": int(st.get("poses", 0)),
                "usable": int(st.get("usable", 0)), "pending": st.get("pending"),
                "last": self.last, "proposal": self.proposal,
                "open_proposals": self.open_proposals, "fits": dict(self.fits),
                "window_h": self.settings.auto_window_h,
                "plausible_mm": self.settings.auto_plausible_mm,
                "worker_pid": self.worker_pid, "problem": self.problem,
                "restarts": self.restarts, "dropped": self.box.overflows}

    # -- the thread -----------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._serve()
            except _WorkerGone as gone:
                self.problem = f"{gone}; started again in {RESTART_S:g} s"
                self.loop.event("error", f"auto-calibration: {self.problem}")
            except Exception as exc:  # noqa: BLE001 - never take the daemon down
                log.error("auto-calibration failed", exc_info=True)
                self.problem = f"{type(exc).__name__}: {exc}; started again in {RESTART_S:g} s"
                self.loop.event("error", f"auto-calibration: {self.problem}")
            finally:
                self.worker_pid = None
                self.state = {}
            if self._stop.wait(RESTART_S):
                return
            self.restarts += 1

    def _serve(self) -> None:
        """One worker's life: started, fed and heard until a stop (or it is gone)."""
        cal = self.switch.current
        self._catch_up()
        link = WorkerProcess(autoworker.run, (AutoSpec(
            in_force=self._in_force(cal), rate_hz=self.rate_hz,
            window_s=self.settings.auto_window_h * 3600.0),), "daqd auto-calibration worker")
        self._cal = cal
        link.start()
        self.worker_pid = link.pid
        try:
            self._wait_ready(link)
            self.problem = None
            self._follow_worker(link)
        finally:
            link.end()

    def _wait_ready(self, link: WorkerProcess) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not link.conn.poll(PASS_S):
            if self._stop.is_set():
                return
            if time.monotonic() > deadline or not link.alive():
                raise _WorkerGone(f"the worker process did not start within "
                                  f"{START_TIMEOUT_S:g} s")
        match link.conn.recv():
            case Ready(nice=nice):
                link.heard()
                if nice < WORKER_NICE:
                    log.warning("auto-calibration: the worker process runs at nice %d, "
                                "not %d (setpriority refused): its fits compete with "
                                "acquisition for the CPU", nice, WORKER_NICE)
            case WorkerError(message=why):
                raise _WorkerGone(f"the worker process failed to start: {why}")
            case other:
                raise _WorkerGone(f"the worker process answered {type(other).__name__} "
                                  "to the start")

    def _follow_worker(self, link: WorkerProcess) -> None:
        numbers = SampleNumbers()
        next_verdict = next_forward = 0.0
        limit = self.settings.worker_stall_s
        while not self._stop.wait(PASS_S):
            self._receive(link)
            if not link.alive():
                raise _WorkerGone(f"the worker process died (exit code "
                                  f"{link.proc.exitcode})")
            if link.silent_s >= limit:
                raise _WorkerGone(f"the worker process stalled: no word from it for "
                                  f"{link.silent_s:.0f} s (limit {limit:g} s); killed")
            self._catch_up()
            cal = self.switch.current
            if cal is not self._cal:                 # a calibration came into force
                self._cal = cal
                link.send(self._in_force(cal))
            now = time.monotonic()
            if now >= next_verdict:
                next_verdict = now + VERDICT_S
                self._judge(link, cal)
            if self._store_changed():
                self._refresh_proposals()
            if now >= next_forward:
                next_forward = now + FORWARD_S
                link.forward(self.box, numbers)

    def _receive(self, link: WorkerProcess) -> None:
        conn = link.conn
        while conn.poll():
            try:
                message = conn.recv()
            except (EOFError, OSError):      # it ended; the caller sees how from its process
                return
            link.heard()
            match message:
                case Ack():
                    link.acked()
                case AutoState(state=state):
                    self.state = dict(state)
                case AutoFitted(outcome=outcome, stamps=stamps):
                    self._outcome(outcome, stamps, link)
                case WorkerError(message=why):
                    raise _WorkerGone(f"worker: {why}")
                case _:
                    log.warning("auto-calibration: ignored a %s from the worker process",
                                type(message).__name__)

    def _judge(self, link: WorkerProcess, cal: "ActiveCalibration") -> None:
        """The watch's verdict to the worker (none while a live job runs), and the
        follow-up of a version activated here."""
        verdict = self.health.status(cal)
        if self._follow is not None:
            self._confirm(cal, verdict)
        if self.jobs.running():
            return
        self._verdict = verdict
        link.send(Judged(verdict))

    # -- what the worker concluded --------------------------------------------------------
    def _outcome(self, out: "Outcome", stamps: np.ndarray, link: WorkerProcess) -> None:
        self.fits[out.status] += 1
        cal = self.switch.current
        if not out.proposed:
            self.last = {"status": out.status, "param": out.param, "version": None,
                         "message": out.message()}
            level = "info" if out.status == "unchanged" else "warning"
            self.loop.event(level, f"auto-calibration: {out.message()}")
            return
        why_not = ("a live recalibrate job runs" if self.jobs.running() else
                   f"the calibration in force changed to {cal.label}"
                   if out.since != cal.label else None)
        if why_not is None:
            try:
                rec, line = self._write(out, stamps, cal)
            except _NotWritten as exc:
                why_not = str(exc)
            else:
                self.last = {"status": "proposed", "param": out.param,
                             "version": rec.version, "message": line}
                self._refresh_proposals()
                if self.mode == "activate":
                    self._activate(out, rec, line)
                return
        line = f"auto-calibration: {out.param} proposal not written: {why_not}"
        self.last = {"status": "not written", "param": out.param, "version": None,
                     "message": line}
        self.loop.event("warning", line)
        link.send(self._in_force(cal))       # decided nothing: the worker starts again

    def _write(self, out: "Outcome", stamps: np.ndarray, cal: "ActiveCalibration"
               ) -> tuple["CalibrationRecord", str]:
        """The proposal's session and version (not active); its line, journalled."""
        from calib.store import CalibrationStore, StoreError
        from ..session import SessionError
        store = CalibrationStore(self.state_dir)
        d = out.decision
        assert d is not None and d.result is not None
        with self.jobs.commit_lock:              # one writer of versions in this daemon
            try:
                if store.active_version() != cal.version:
                    raise _NotWritten(f"the active version changed to "
                                      f"v{store.active_version()}")
                parent = None if cal.version is None else store.get(cal.version)
                info = self._session(out, stamps, cal)
                files = [self.state_dir / "sessions" / f for f in info.files]
                fit = dict(d.fit)
                fit["indices"] = ("rows of the auto session's /lvdt/raw (0-based, in "
                                  "log-time order, as 'recalibrate --from SESSION' numbers "
                                  "them)")
                if cal.version is not None:
                    fit["started_from_version"] = cal.version
                notes = [f"proposed by daqd's auto-calibration ({self.mode}) from "
                         f"{len(out.counts)} operating poses collected since the drift "
                         f"watch named LVDT {out.suspect.lvdt}'s {out.suspect.effect}, "
                         f"{len(out.rows)} used by the fit; reproduce with daqctl "
                         f"recalibrate --from {info.id} {' '.join(out.recalibrate_args)}"
                         f" (its 1-sigma {out.std_fit:.3g} {out.unit}; the version's, "
                         f"{out.std:.3g} {out.unit}, adds the spread of the parameters held at "
                         f"{out.since}'s values)",
                         *out.notes, *d.notes]
                # the 1-sigma to store is the outcome's: the fit's own with what the
                # held parameters' 1-sigma makes of it (calib.auto.Outcome.std)
                assert out.std is not None and d.covariance is not None
                std = dict(d.std, **{out.param: out.std})
                cov = (np.array([[out.std ** 2]]) if tuple(d.result.names) == (out.param,)
                       else d.covariance)
                rec = store.write(
                    parameters=dict(out.parameters), std=std,
                    identified=list(d.result.names), fit=fit, model_source=self.model_source,
                    data_source=",".join(str(f) for f in files), data_files=files,
                    samples_used=list(out.rows), t0_ns=info.start_ns, notes=notes,
                    covariance=cov, session_id=info.id,
                    forced_gates=list(d.forced), gains_from=parent, activate=False,
                    # a function of the number the store gives it: the message names it
                    auto=lambda version: {
                        "source": "auto", "mode": self.mode, "verdict": dict(self._verdict),
                        "evidence": out.evidence(), "message": out.message(version)})
            except (StoreError, SessionError, OSError) as exc:
                raise _NotWritten(f"cannot write it: {exc}") from None
        line = out.message(rec.version)
        self.loop.event("warning", f"auto-calibration: {line} (session {info.id}, "
                                   f"{info.name})")
        return rec, line

    def _session(self, out: "Outcome", stamps: np.ndarray, cal: "ActiveCalibration"
                 ) -> "SessionInfo":
        """The poses fitted, as an ordinary session of their own (oldest first)."""
        from drivers.base import Sample

        from ..session import SessionWriter
        from .derive import derive
        name = time.strftime("auto-%Y%m%d-%H%M%S", time.localtime()) + f"-{out.param}"
        s = self.session
        w = SessionWriter(self.state_dir / "sessions", name, self.context(),
                          chunk_size_kb=s.chunk_size_kb, fsync=s.fsync)
        w.open()
        try:
            derived, _ = derive(cal, out.counts)
            t = 0
            for c, st, dv in zip(np.asarray(out.counts).tolist(), stamps.tolist(), derived):
                sample = Sample((c[0], c[1], c[2], c[3]), st[SEQ], st[STATUS], st[T_MONO],
                                st[T_WALL], st[GAP], st[DELAY])
                w.write_sample(sample, dv)
                t = w.log_time(sample)
            w.write_log("info", f"auto-calibration: the {len(out.counts)} operating poses "
                                f"{out.param} was fitted on (under {out.since}), oldest "
                                "first", t)
        except BaseException:
            w.close("failed")
            raise
        return w.close()

    def _activate(self, out: "Outcome", rec: "CalibrationRecord", line: str) -> None:
        """``"activate"``: accepted and loaded when the move is plausible."""
        from calib.store import CalibrationStore, StoreError

        from ..control import ControlError
        bound = self.settings.auto_plausible_mm
        if not out.plausible(bound):
            msg = (f"{line} (not activated: the move is beyond auto_plausible_mm = "
                   f"{bound:g} mm; a person must look)")
            self.last = dict(self.last or {}, message=msg)
            self.loop.event("warning", f"auto-calibration: {msg}")
            return
        try:
            CalibrationStore(self.state_dir).accept(rec.version, by=BY)
            self.reload()
        except (StoreError, ControlError) as exc:     # it stays proposed
            msg = f"{line} (not activated: {exc})"
            self.last = dict(self.last or {}, message=msg)
            self.loop.event("error", f"auto-calibration: {msg}")
            return
        head = line.split("; accept with")[0].replace(" proposed:", " activated without "
                                                      "a person:", 1)
        msg = f"{head}; undo with daqctl calib rollback"
        self.last = {"status": "activated", "param": out.param, "version": rec.version,
                     "message": msg}
        self._follow = (rec.version, False)
        self.loop.event("warning", f"auto-calibration: {msg}")
        self._refresh_proposals()

    def _confirm(self, cal: "ActiveCalibration", verdict: dict[str, Any]) -> None:
        """After an activation: the watch's first verdict under that version."""
        assert self._follow is not None
        v, seen = self._follow
        if cal.version != v:                     # not yet swapped in, or rolled back since
            if seen:
                self._follow = None
            return
        self._follow = (v, True)
        status = verdict.get("status")
        if status == "ok":
            said, level = "confirmed", "info"
        elif status == "suspect":
            said, level = "did not help", "warning"
        else:
            return
        self._follow = None
        msg = (f"v{v} {said}: the drift watch says {status} under v{v}: "
               f"{verdict.get('message', '')}"
               + ("; undo with daqctl calib rollback" if status == "suspect" else ""))
        self.last = {"status": said, "param": (self.last or {}).get("param"),
                     "version": v, "message": msg}
        self.loop.event(level, f"auto-calibration: {msg}")

    # -- the store ------------------------------------------------------------------------
    def _in_force(self, cal: "ActiveCalibration") -> InForce:
        """``cal`` for the worker: its 1-sigma, and the parameters the store's auto
        versions on it decided already, whatever became of them: open, rejected, or
        accepted and rolled back since (a person undid it: in ``"activate"`` mode the
        same fit must not come back a minute later), superseded. Not proposed again at
        each restart either; a new calibration in force starts afresh."""
        from calib.store import CalibrationRecord, CalibrationStore, StoreError
        std: dict[str, float] = {}
        decided: list[str] = []
        if cal.version is not None:
            store = CalibrationStore(self.state_dir)
            try:
                std = dict(store.get(cal.version).std)
                # the list's summaries (verified, cached): what an auto version on this
                # calibration fitted is its identified parameter, no version read whole
                summaries = store.summaries()
                for v, status in store.statuses(summaries).items():
                    r = summaries[v]
                    if (status in ("active", "refused") or not isinstance(r, CalibrationRecord)
                            or r.auto is None or r.previous != cal.version):
                        continue
                    decided += r.identified
                    if status == "inactive" and self.last is None:   # rolled back
                        param = ",".join(r.identified)
                        self.last = {
                            "status": "rolled back", "param": param, "version": v,
                            "message": (
                                f"v{v} ({param}) was rolled back to {cal.label}: not "
                                f"proposed again under {cal.label} (daqctl calib "
                                f"activate {v} to use it after all, or recalibrate)")}
            except StoreError as exc:
                log.warning("auto-calibration: %s", exc)
        return InForce(cal.model, cal.label, std, tuple(decided))

    def _catch_up(self) -> None:
        """A calibration came into force since ``last`` and ``proposal`` were judged: what
        was said under the old one goes (unless it is an activation being followed) and
        the store's proposals are read again; from this thread or ``status``, whichever
        sees the change first."""
        with self._shown_lock:
            cal = self.switch.current
            if cal is self._shown:
                return
            self._shown = cal
            if self._follow is None:
                self.last = None
            self._refresh_proposals()

    def _store_changed(self) -> bool:
        """Whether a version or a decision was written since the last look (each is a
        file renamed into ``calibrations/``: its mtime moves)."""
        try:
            stamp = (self.state_dir / "calibrations").stat().st_mtime_ns
        except OSError:
            stamp = None
        changed, self._store_stamp = stamp != self._store_stamp, stamp
        return changed

    def _refresh_proposals(self) -> None:
        """The newest open proposal (for ``status``) and how many are open."""
        from calib.store import CalibrationStore, StoreError
        store = CalibrationStore(self.state_dir)
        try:
            open_ = store.proposals()
            last = self.last or {}
            v = last.get("version")
            if (last.get("status") == "proposed" and isinstance(v, int)
                    and v not in [r.version for r in open_]):
                status = store.status(v)          # decided since: the line says so
                self.last = dict(last, status=status,
                                 message=f"v{v} is {status} now: no proposal open")
        except StoreError as exc:
            log.warning("auto-calibration: cannot list the proposals: %s", exc)
            return
        self.open_proposals = len(open_)
        if not open_:
            self.proposal = None
            return
        rec = open_[-1]
        message = str((rec.auto or {}).get("message") or f"v{rec.version} proposed")
        self.proposal = {"version": rec.version, "message": message}


class _NotWritten(Exception):
    """A proposal the daemon did not write; one line saying why."""
