"""The recorder: a listener of the acquisition loop with a session-writer thread.

The loop never waits on disk: :meth:`Recorder.on_sample` puts the tagged sample in a
bounded :class:`~daq.daemon.listeners.Mailbox` and a full one drops the sample, counts it
and says so on ``/daq/log`` (an overflow is never hidden). The writer thread owns the
:class:`~daq.session.SessionWriter`. Every ``chunk_seconds`` it takes what is
queued, derives the live values of those samples in one vectorised call per
calibration (:func:`daq.daemon.derive.derive`), writes samples, events and calibration changes
in the order the loop produced them, and closes the chunk (fsync): a kill -9 loses at
most the last ``chunk_seconds``. It ends a session by itself after ``--duration``.
``record start``/``stop`` come from the control socket. The thread also draws
``/shoulder/scene`` (:mod:`daq.scene`) from the values it derives: the static shoulder at
the start of each part and when another calibration comes into force, the legs of one
sample a second (``RECORDED_LEGS_HZ``).

The disk (its state machine: :class:`daq.daemon.diskspace.DiskSpace`). Before each chunk the
thread checks the free space of the sessions' file system: below ``[session]
min_free_mb`` the open part is finished cleanly and the session *pauses* (index status
``paused``; ``status``, the journal, ``STATUS=`` and the finished part's ``/daq/log``
say why); samples meanwhile are counted, not queued. When space returns the session goes
on by itself in a new part, and the gap is logged. A write that fails with ENOSPC anyway
cuts the part back to its last flushed chunk (a readable file), pauses the same way, and
that part is made complete (recovered in place) as soon as space returns, even after the
session has ended; a session stopped before that is indexed ``incomplete``, never
``complete``, until it is. The samples a cut takes with it count among those "not
recorded", with the queued ones.

The thread. No exception leaves a cycle of the writer thread (a failure stops the
session, marked ``failed``, and says why); a thread that dies anyway is noticed by
:meth:`Recorder.supervise` (from ``status``, the daemon's status tick and ``record
stop``), said in the journal and ``status`` (PROBLEM), and restarted, so a stop never
waits on a dead thread. Retention (opt-in) runs when the thread starts and after each
session, outside the lock that ``status`` takes.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Union

import numpy as np

from drivers.base import Sample

from ..config import SessionSettings
from .diskspace import DiskSpace
from ..errors import DaqError
from ..labels import session_label
from .. import scene
from .listeners import CalibrationChange, Listener, LogEvent, Mailbox, TaggedSample
from .calibration_in_force import ActiveCalibration
from .derive import derive
from ..session import SessionContext, SessionInfo, SessionWriter, SplitPolicy, check_name
from ..session.retention import apply_retention
from ..session.writer import check_split

__all__ = ["Recorder", "RecordError", "RecordRequest", "TopicMessage"]

log = logging.getLogger("daq.recorder")  # the journal's name, kept when the module moved


class RecordError(DaqError):
    """A record command that cannot be carried out; one line saying why."""


@dataclass(frozen=True)
class RecordRequest:
    """``record start`` arguments: a label, an optional duration (s) and split policy."""

    name: str | None = None
    duration_s: float | None = None
    split: SplitPolicy | None = None


@dataclass(frozen=True, slots=True)
class TopicMessage:
    """A message for an on-demand channel of the open session (``/calibration/progress``)."""

    topic: str
    payload: dict[str, Any]
    t_wall_ns: int


@dataclass(frozen=True, slots=True)
class _Stop:
    """Finish the session; ``done`` is set once the file is complete."""

    done: threading.Event


@dataclass(slots=True)
class _NewPart:
    """Finish the open part of session ``session`` (what was queued before it included)
    and go on in a new one; ``files`` then names that session's finished parts."""

    session: str
    reason: str
    done: threading.Event
    files: list[str] | None = None


#: What the recorder's queue carries, in the order the loop produced it.
_Item = Union[TaggedSample, LogEvent, CalibrationChange, TopicMessage, _Stop, _NewPart]


class Recorder(Listener):
    """Queue plus writer thread; one session at a time.

    Parameters
    ----------
    sessions_dir : Path
    settings : SessionSettings
        Chunking, fsync, queue size, default split.
    context : callable
        Returns the :class:`~daq.session.SessionContext` for a new session (robot,
        driver, configuration, calibration in force at that moment).
    rate_hz : float
        The board's nominal rate: ``--duration D`` keeps the samples whose arrival is
        within ``D`` minus half a period of the first (``D * rate_hz`` of them), so
        arrival jitter does not add or remove one at the end.
    """

    def __init__(self, sessions_dir: Path, settings: SessionSettings,
                 context: Callable[[], SessionContext], rate_hz: float = 20.0,
                 calibrations_dir: Path | None = None) -> None:
        self.sessions_dir = sessions_dir
        self.calibrations_dir = (calibrations_dir if calibrations_dir is not None
                                 else Path(sessions_dir).parent / "calibrations")
        self.half_period_ns = int(0.5e9 / rate_hz)
        self._q: Mailbox[_Item] = Mailbox(settings.queue_samples)
        self.settings = settings
        self._context = context
        self._lock = threading.Lock()          # guards _writer and the session fields
        self._writer: SessionWriter | None = None
        self._cutoff = _Cutoff(None, self.half_period_ns)
        self._last_pose: tuple[ActiveCalibration, Any] | None = None   # warm start
        self._scene = _SceneState()
        self.recording = False                 # read by the loop without the lock
        self._sessions = 0                     # sessions started (see _run)
        self._overflows_logged = 0
        self.last_session: SessionInfo | None = None
        self.last_error: str | None = None
        self.disk = DiskSpace(sessions_dir, self._disk_says)
        self._retention_due = False             # run after the cycle, without the lock
        self._deaths = 0                        # writer threads that died (supervise)
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._run, name="session-writer", daemon=True)

    name = "recorder"

    @property
    def settings(self) -> SessionSettings:
        return self._settings

    @settings.setter
    def settings(self, value: SessionSettings) -> None:
        """New settings (SIGHUP) apply to new sessions, and the queue bound at once."""
        self._settings = value
        self._q.capacity = value.queue_samples

    def _disk_says(self, error: str | None) -> None:
        self.last_error = error

    @property
    def overflows(self) -> int:
        """Items dropped because the queue was full, over the daemon's life."""
        return self._q.overflows

    # -- the loop's side (never blocks) -----------------------------------------------------
    def on_sample(self, item: TaggedSample) -> None:
        """Queue a sample for the open session; drop and count it if the queue is full."""
        if self.recording:
            self._q.put(item)

    def on_event(self, event: LogEvent) -> None:
        """An event for ``/daq/log`` of the open session (dropped when not recording)."""
        if self.recording:
            self._q.put(event)

    def on_calibration(self, change: CalibrationChange) -> None:
        """Attach a calibration that came into force, in sample order."""
        if self.recording:
            self._q.put(change)

    def publish(self, message: TopicMessage) -> None:
        """Put a message on its topic in the open session (from any thread; dropped and
        counted like a sample when the queue is full, dropped when not recording)."""
        if self.recording:
            self._q.put(message)

    # -- control ----------------------------------------------------------------------------
    def start_thread(self) -> None:
        self._thread.start()

    def supervise(self) -> int:
        """Restart the writer thread if it died (it should never: see :meth:`_run`),
        saying so in the journal and ``last_error``; the number of deaths so far (the
        daemon's ``writer_deaths`` counter: a PROBLEM line while it moves)."""
        t = self._thread
        if t.ident is None or t.is_alive() or self._stop.is_set():
            return self._deaths
        with self._lock:
            if self._thread is not t:           # another caller restarted it
                return self._deaths
            self._deaths += 1
            self.last_error = (f"the session writer thread died ({self._died}); "
                               "restarted")
            log.error("%s", self.last_error)
            self._thread = threading.Thread(target=self._run, name="session-writer",
                                            daemon=True)
            self._thread.start()
        return self._deaths

    def start(self, req: RecordRequest) -> SessionInfo:
        """Open a new session; returns once its file exists and samples flow into it.

        Raises
        ------
        RecordError
            Already recording, a bad name, or the file cannot be created.
        """
        if req.name is not None:
            try:
                check_name(req.name)
            except ValueError as exc:
                raise RecordError(str(exc)) from None
        s = self.settings
        split = req.split or SplitPolicy(s.split_duration_s, s.split_size_mb)
        try:
            check_split(split)
        except ValueError as exc:
            raise RecordError(str(exc)) from None
        free = self.disk.free_mb()
        if free is not None and free < s.min_free_mb:
            raise RecordError(f"only {free:.1f} MB free in {self.sessions_dir} "
                              f"(min_free_mb = {s.min_free_mb:g}); free some space first")
        with self._lock:
            if self._writer is not None:
                info = self._writer.info
                raise RecordError(f"already recording session {session_label(info.id, info.name)}"
                                  "; 'daqctl record stop' first")
            try:
                w = SessionWriter(self.sessions_dir, req.name, self._context(), split=split,
                                  chunk_size_kb=s.chunk_size_kb, fsync=s.fsync)
                w.open()
            except OSError as exc:
                raise RecordError(f"cannot create a session in {self.sessions_dir}: "
                                  f"{exc.strerror or exc}") from None
            self._writer = w
            self._cutoff = _Cutoff(int(req.duration_s * 1e9) if req.duration_s else None,
                                   self.half_period_ns)
            self.last_error = None
            self.disk.session_ended()          # a failed session's pause ends with it
            w.write_log("info", f"session {session_label(w.info.id, w.info.name)} started",
                        time.time_ns())
            # what is still queued was put for a session that ended by its duration (the
            # loop saw it recording) and must not leak into this one
            self._q.drain()
            self._sessions += 1
            self.recording = True
            self._wake.set()                   # the writer thread now wakes every chunk
            log.info("recording session %s to %s", session_label(w.info.id, w.info.name),
                     w.current_file)
            return _copy(w.info)

    def stop(self, timeout: float = 30.0) -> SessionInfo:
        """Write what is queued, finish the file(s) and return the session.

        Raises
        ------
        RecordError
            Not recording, or the writer did not finish within ``timeout``.
        """
        with self._lock:
            if self._writer is None:
                raise RecordError("not recording")
        self.recording = False
        done = threading.Event()
        self._q.put_always(_Stop(done))        # past the bound: it is not a sample
        self._wake.set()
        deadline = time.monotonic() + timeout
        deaths = self._deaths
        while not done.wait(0.1):
            if self.supervise() != deaths:     # the stop may have died with the thread
                deaths = self._deaths
                self._q.put_always(_Stop(done))
                self._wake.set()
            if time.monotonic() > deadline:
                raise RecordError(f"the session writer did not finish within {timeout:g} s")
        if self.last_session is None:
            raise RecordError("the session writer stopped without finishing a session")
        return self.last_session

    def finish_part(self, session: str, reason: str, timeout: float = 30.0) -> list[str]:
        """Finish the open part of ``session`` with everything queued so far and go on
        in a new part: the samples up to now are then in complete files that no later
        write changes (a calibration job hashes them). Returns the session's finished
        parts (file names); [] when it is not the session being recorded.

        Raises
        ------
        RecordError
            The writer did not do it within ``timeout``.
        """
        if not self.recording:
            return []
        item = _NewPart(session, reason, threading.Event())
        self._q.put_always(item)               # past the bound: it is not a sample
        self._wake.set()
        deadline = time.monotonic() + timeout
        while not item.done.wait(0.1):
            self.supervise()
            if time.monotonic() > deadline:
                raise RecordError(f"the session writer did not finish its part within "
                                  f"{timeout:g} s")
        return list(item.files or [])

    def status(self) -> dict[str, Any]:
        """Recording state for ``daqctl status``."""
        self.supervise()
        with self._lock:
            w = self._writer
            out: dict[str, Any] = {"recording": w is not None, "overflows": self.overflows,
                                   "queue": len(self._q), "last_error": self.last_error}
            out["state"] = "idle"
            out["free_mb"] = self.disk.free_mb()
            out["min_free_mb"] = self.settings.min_free_mb
            if w is not None:
                i = w.info
                paused = self.disk.paused
                out["state"] = (f"recording {i.id}" if paused is None
                                else f"paused {i.id}: {paused}")
                out["paused"] = paused
                out.update({"id": i.id, "name": i.name, "file": str(w.current_file),
                            "parts": len(i.files), "samples": i.samples,
                            "duration_s": round(i.duration_s, 3),
                            "limit_s": self._cutoff.limit_s})
            elif self.last_session is not None:
                out["last_session"] = self.last_session.id
        return out

    def shutdown(self, timeout: float = 30.0) -> SessionInfo | None:
        """Finish an open session (SIGTERM) and end the writer thread."""
        info = None
        if self._writer is not None:
            try:
                info = self.stop(timeout)
            except RecordError as exc:
                log.error("finishing the session at shutdown: %s", exc)
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        return info

    # -- the writer thread ------------------------------------------------------------------
    _died = ""                                 # why the last writer thread ended

    def _run(self) -> None:
        """Every ``chunk_seconds`` (or at once for a stop): take everything queued,
        derive the samples in batches, write, close the chunk. A cycle that fails
        stops the session (:meth:`_fail`); should even that fail, the thread ends
        saying why and :meth:`supervise` restarts it."""
        try:
            self._retention()
            while not self._stop.is_set():
                self._cycle()
                if self.disk.pending and self.disk.paused is None:
                    self.disk.mend()
                if self._retention_due:
                    self._retention_due = False
                    self._retention()
        except BaseException as exc:  # noqa: BLE001 - said, and supervise() restarts it
            self._died = f"{type(exc).__name__}: {exc}"
            log.critical("the session writer thread died: %s", self._died, exc_info=True)

    def _cycle(self) -> None:
        # asleep between sessions: start(), stop() and shutdown() wake it; a part to
        # mend after a full disk is retried every chunk
        self._wake.wait(self.settings.chunk_seconds
                        if self.recording or self._q or self.disk.pending
                        else None)
        self._wake.clear()
        sessions = self._sessions
        items = self._q.drain()
        with self._lock:
            if self._sessions != sessions:   # drained before a start(): an ended session's
                items = [i for i in items if isinstance(i, _Stop)]
            w = self._writer
            written = w.info.samples if w is not None else 0
            try:
                if self._writer is not None:
                    self.disk.check(self._writer, self.settings.min_free_mb)
                self._handle(items)
            except OSError as exc:
                if exc.errno not in (errno.ENOSPC, errno.EDQUOT) or self._writer is None:
                    self._fail_and_release(exc, items)
                    return
                fed = sum(isinstance(i, TaggedSample) for i in items)
                unwritten = max(0, fed - (self._writer.info.samples - written))
                try:
                    self.disk.write_failed(self._writer, exc, unwritten)
                    self._finish_stops(items)
                except Exception as exc2:  # noqa: BLE001
                    self._fail_and_release(exc2, items)
            except Exception as exc:  # noqa: BLE001 - a bug must not kill the thread
                self._fail_and_release(exc, items)

    def _fail_and_release(self, exc: Exception, items: list[_Item]) -> None:
        self._fail(exc)
        for item in items:
            if isinstance(item, (_Stop, _NewPart)):
                item.done.set()

    def _finish_stops(self, items: list[_Item]) -> None:
        """A stop that came with the batch a full disk interrupted: finish anyway."""
        for item in items:
            if isinstance(item, _Stop):
                if self._writer is not None:
                    self._finish("complete")
                item.done.set()
            elif isinstance(item, _NewPart):
                item.done.set()                # no finished part to name

    def _retention(self) -> None:
        """In the writer thread, never under the lock (``status`` must not wait on it)."""
        s = self.settings
        try:
            apply_retention(self.sessions_dir, self.calibrations_dir, keep_days=s.keep_days,
                            max_total_gb=s.max_total_gb)
        except Exception as exc:  # noqa: BLE001 - retention must never stop recording
            log.error("retention: %s", exc)

    def _handle(self, items: list[_Item]) -> None:
        batch: list[TaggedSample] = []
        for item in items:
            if isinstance(item, TaggedSample):
                if batch and batch[-1].cal is not item.cal:
                    self._write_samples(batch)
                    batch = []
                batch.append(item)
                continue
            self._write_samples(batch)
            batch = []
            self._handle_other(item)
        self._write_samples(batch)
        w = self._writer
        if w is None or not w.part_open:
            return
        self._log_overflows(w)
        w.flush()

    def _log_overflows(self, w: SessionWriter) -> None:
        """Put the samples dropped since the last call on the session's record."""
        if self.overflows != self._overflows_logged:
            n = self.overflows - self._overflows_logged
            self._overflows_logged = self.overflows
            w.info.overflows += n
            log.warning("session writer queue full: %d sample(s) dropped", n)
            w.write_log("warning", f"writer queue overflow: {n} sample(s) dropped "
                                   f"(slow disk?)", time.time_ns())

    def _write_samples(self, batch: list[TaggedSample]) -> None:
        """Samples taken under one calibration, up to the duration's end: derive at
        once, write in order (while paused: count); the session ends at the first
        sample past its end."""
        w = self._writer
        if not batch or w is None:
            return
        samples = [item.sample for item in batch]
        n = self._cutoff.kept(samples)
        if self.disk.paused is not None:       # no part to write to: count, keep the clock
            self.disk.paused_samples += n
        elif n:
            cal = batch[0].cal
            start = (self._last_pose[1] if self._last_pose and self._last_pose[0] is cal
                     else None)
            values, last = derive(cal, np.array([s.counts for s in samples[:n]]), start)
            self._last_pose = (cal, last)
            times = [w.log_time(s) for s in samples[:n]]
            legs = set(scene.due(times, scene.RECORDED_LEGS_HZ, self._scene.legs_ns))
            for i, (sample, derived) in enumerate(zip(samples, values)):
                w.write_sample(sample, derived)
                self._draw(w, cal, derived if i in legs else None, times[i])
        if n < len(samples):
            self._finish("complete")

    def _draw(self, w: SessionWriter, cal: ActiveCalibration, legs: Any, t_ns: int) -> None:
        """``/shoulder/scene`` after a sample (time ``t_ns``): the static shoulder when
        the part or the calibration is new since it was last drawn, and the legs of
        ``legs`` (a :class:`~daq.daemon.derive.Derived`; None: not due)."""
        st = self._scene
        key = (w.info.id, len(w.info.files))
        if st.part != key or st.cal is not cal:
            st.part, st.cal = key, cal
            w.write_message(scene.SCENE_TOPIC, t_ns,
                            scene.shoulder_update(cal.model, t_ns, cal.version))
        if legs is not None:
            st.legs_ns = t_ns
            w.write_message(scene.SCENE_TOPIC, t_ns, scene.legs_update(
                cal.model, legs.quaternion, legs.lengths_mm, legs.residual_mm, t_ns,
                lifetime_s=scene.legs_lifetime_s(scene.RECORDED_LEGS_HZ)))

    def _handle_other(self, item: LogEvent | CalibrationChange | TopicMessage | _Stop | _NewPart
                      ) -> None:
        w = self._writer
        if isinstance(item, _Stop):
            if w is not None:
                self._finish("complete")
            item.done.set()
        elif isinstance(item, _NewPart):
            self._new_part(w, item)
        elif w is None:
            return                            # left in the queue after a duration stop
        elif isinstance(item, LogEvent):
            w.write_log(item.level, item.message, item.t_wall_ns)
        elif isinstance(item, TopicMessage):
            if w.part_open:
                w.write_message(item.topic, item.t_wall_ns, item.payload)
        else:
            cal, t = item.cal, item.t_wall_ns
            w.write_calibration(cal.version, cal.json_text, t)
            w.write_log("info", f"calibration {cal.label} in force from here on", t)

    def _new_part(self, w: SessionWriter | None, item: _NewPart) -> None:
        """:meth:`finish_part` in the writer thread. A paused session has no open part:
        its parts are all finished already."""
        try:
            if w is None or w.info.id != item.session:
                item.files = []
                return
            if w.part_open:
                w.write_log("info", f"part {len(w.info.files)} finished: {item.reason}",
                            time.time_ns())
                w.flush()
                w.end_part()
                w.new_part(time.time_ns())
                log.info("session %s: part %d finished (%s)", w.info.id,
                         len(w.info.files) - 1, item.reason)
            item.files = list(w.info.files[:-1] if w.part_open else w.info.files)
        finally:
            item.done.set()

    def _finish(self, status: str) -> None:
        w = self._writer
        assert w is not None, "_finish without an open session"
        self._writer = None
        self.recording = False
        self._log_overflows(w)                 # drops up to the end count in this session
        w.write_log("info", f"session {w.info.id} {status}: {w.info.samples} samples",
                    w.info.end_ns or time.time_ns())
        self.disk.session_ended()
        self.last_session = self._close(w, status)
        log.info("session %s %s: %d samples in %s", w.info.id, self.last_session.status,
                 w.info.samples, ", ".join(w.info.files))
        self._retention_due = True

    def _close(self, w: SessionWriter, status: str) -> SessionInfo:
        """Close ``w``; if that fails (a full disk), cut the part back to its last chunk
        (readable, recoverable, mended when space returns). The index says ``status``
        only when every part is complete: else ``incomplete`` until they are mended."""
        try:
            w.close(status)
        except Exception as exc:  # noqa: BLE001 - the disk is gone; keep what is there
            log.error("could not finish %s: %s", w.current_file, exc)
            try:
                self.disk.abandon(w)
            except Exception as exc2:  # noqa: BLE001
                log.error("could not cut %s back: %s", w.current_file, exc2)
            w.release_reserve()
        self.disk.closed(w.info, status)
        return _copy(w.info)

    def _fail(self, exc: Exception) -> None:
        self.last_error = f"{type(exc).__name__}: {exc}"
        log.error("session writer failed, recording stopped: %s", self.last_error)
        w, self._writer = self._writer, None
        self.recording = False
        self.disk.session_ended()
        if w is not None:
            self.last_session = self._close(w, "failed")


@dataclass(slots=True)
class _SceneState:
    """What the recorder last drew on ``/shoulder/scene``: the static shoulder in part
    ``part`` (session id, part number) under ``cal``, the legs at ``legs_ns``."""

    part: tuple[str, int] | None = None
    cal: ActiveCalibration | None = None
    legs_ns: int | None = None


def _copy(info: SessionInfo) -> SessionInfo:
    return dataclasses.replace(info, files=list(info.files))


class _Cutoff:
    """``--duration``: a session keeps the samples whose arrival is within the duration
    minus half a period of its first one (``duration * rate_hz`` of them), so that
    arrival jitter does not add or remove one at the end; the rest are not its own."""

    def __init__(self, duration_ns: int | None, half_period_ns: int) -> None:
        self.duration_ns = duration_ns
        self._end_ns = duration_ns - half_period_ns if duration_ns else None
        self._first_mono: int | None = None

    @property
    def limit_s(self) -> float | None:
        """The duration asked for (s), for ``status``; None: until ``record stop``."""
        return self.duration_ns / 1e9 if self.duration_ns else None

    def kept(self, samples: list[Sample]) -> int:
        """How many of ``samples`` (the next ones in arrival order) fall before the
        end; fewer than all: the session is over."""
        for n, sample in enumerate(samples):
            if self._first_mono is None:
                self._first_mono = sample.t_mono_ns
            elif self._end_ns is not None and sample.t_mono_ns - self._first_mono >= self._end_ns:
                return n
        return len(samples)
