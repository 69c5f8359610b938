"""``daqd``: the acquisition daemon (``daqd --config FILE``).

Start-up, in order: read the configuration (unknown keys and bad values refused with
the key named), recover sessions a crash left open, load the active calibration (or
the blueprint model, saying so), open the driver, start the acquisition loop, the
session writer and the control socket, and tell systemd ``READY=1`` once the first
sample has arrived. Then the main thread only waits for signals and writes
``STATUS=`` every few seconds; the acquisition loop pings the watchdog itself.

Signals: SIGABRT (systemd's watchdog), SIGSEGV, SIGFPE, SIGBUS and SIGILL write every
thread's Python stack to stderr (:mod:`faulthandler`) before the process dies.
SIGTERM and SIGINT finish an open session (a complete, indexed file) and
exit 0; SIGHUP re-reads the configuration (``[robot]`` and ``[session]``, for new
sessions; a change to ``[driver]``, ``[paths]`` or ``[control]`` needs a restart, and
until then the whole running configuration stays, so that new sessions' metadata
describe what runs; the log says so) and the active
calibration, without interrupting a recording.

Exit codes (one line on stderr saying why, for each failure): 0 after a clean stop;
78 (``EX_CONFIG``) for a configuration that cannot be read or has a bad key or value,
including the ``[driver]`` keys and an unknown driver name (the unit's
``RestartPreventExitStatus=78`` keeps systemd from restarting into the same error);
69 (``EX_UNAVAILABLE``) when the driver cannot open its device (a board not plugged
in: systemd retries); 1 for any other start-up failure (another daemon on the state
directory or socket); 2 for a usage error; 70
(``EX_SOFTWARE``) for an internal error, a bug, logged with its traceback. Expected
failures (a :class:`daq.errors.DaqError`, a driver's, model's or store's error) are
one line; nothing else is folded into one. The configuration, the ``[robot] model``
and the driver are checked before anything is created: a bad configuration exits 78
and leaves no directory behind.

A calibration never stops acquisition: a missing, unreadable or refused active
calibration at start leaves none in force (raw counts are recorded, live values come
from the blueprint model); on a reload the one in force stays. Either way the
journal, ``/daq/log`` (on reload) and ``status`` (``calibration.problem``) say why.
"""

from __future__ import annotations

import argparse
import faulthandler
import inspect
import logging
import os
import select
import signal
import sys
import time
from typing import Any, Sequence

from calib.model import ModelError
from calib.store import StoreError
from drivers.base import Driver, DriverConfigError, DriverError, DriverNotAvailable, open_driver

from .. import __version__
from .acquisition import AcquisitionLoop
from .autocal import OFF_STATUS, AutoCalibration
from .caljob import CalibrationJobs
from ..config import ConfigError, DaemonConfig, load_config
from .calibration_in_force import (ActiveCalibration, CalibrationSwitch,
                                   load_active_calibration, load_base_model, no_calibration)
from ..control import ControlError, ControlServer
from ..diagnosis import CounterWatch, Problem, problems
from ..errors import DaqError
from .health import DriftWatch
from .journal import setup_logging
from .livestream import LiveStream
from .metrics import MetricsWriter, render
from .live import LiveState
from .notify import Notifier
from .recorder import Recorder, RecordError, RecordRequest
from ..session import (SessionContext, SessionError, SessionInfo, SplitPolicy, StateLock,
                      recover_leftovers)
from .status import CalibrationInForce, Counters, DaemonStatus, DiskUsage

__all__ = ["Daemon", "StartupError", "main", "EXIT_CONFIG", "EXIT_DRIVER", "EXIT_STARTUP",
           "EXIT_SOFTWARE"]

log = logging.getLogger("daqd")

#: Seconds between ``STATUS=`` updates to systemd.
STATUS_PERIOD_S = 5.0
#: Exit code for a bad or unreadable configuration (sysexits.h ``EX_CONFIG``).
EXIT_CONFIG = 78
#: Exit code for a driver that cannot open its device (sysexits.h ``EX_UNAVAILABLE``).
EXIT_DRIVER = 69
#: Exit code for any other start-up failure.
EXIT_STARTUP = 1
#: Exit code for an internal error, a bug (sysexits.h ``EX_SOFTWARE``); logged with its
#: traceback.
EXIT_SOFTWARE = 70
#: Configuration tables a reload cannot apply: the driver, the paths and the socket.
RESTART_TABLES = ("driver", "paths", "control")
#: What an unreadable model, calibration store or version raises: expected, one line.
CALIBRATION_ERRORS = (StoreError, ModelError, OSError)
#: Python's thread switch interval in the daemon (see :meth:`Daemon.start`).
SWITCH_INTERVAL_S = 0.001
#: Seconds a ``reload`` request waits for the acquisition loop to take the new
#: calibration (it does before its next read: well under a sample period).
RELOAD_WAIT_S = 1.0


#: What the drift watch's suspect verdict says to do with ``[calibration] auto`` on.
AUTO_REMEDY = ("daqd's auto-calibration fits it once the LVDT is named (its line in "
               "daqctl status)")


class _Wakeup:
    """Wakes the main thread, from a signal handler or another thread: a self-pipe.

    A signal handler must not take a lock: ``threading.Event.set`` does, and a signal
    landing while the main thread holds that Event's lock deadlocks it. So the
    handlers only set a flag and write a byte here; the main thread sleeps in
    ``select`` until then (or until its next status update), instead of polling.
    """

    def __init__(self) -> None:
        self._r, self._w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)

    def set(self) -> None:
        try:
            os.write(self._w, b"!")
        except BlockingIOError:             # the pipe is full: a wake-up is pending anyway
            pass

    def wait(self, timeout: float) -> None:
        """Until :meth:`set` (or a set before this call) or ``timeout`` s."""
        if select.select([self._r], [], [], max(timeout, 0.0))[0]:
            try:
                while os.read(self._r, 512):
                    pass
            except BlockingIOError:
                pass

    def __del__(self) -> None:
        for fd in (self._r, self._w):
            try:
                os.close(fd)
            except OSError:
                pass


class StartupError(DaqError):
    """The daemon cannot start; one line saying why, and the exit code that says what kind."""

    def __init__(self, message: str, exit_code: int = EXIT_STARTUP) -> None:
        super().__init__(message)
        self.exit_code = exit_code


class Daemon:
    """Everything ``daqd`` runs, wired together; :meth:`run` until a stop signal."""

    def __init__(self, config: DaemonConfig, notifier: Notifier | None = None) -> None:
        self.config = config
        self.notifier = notifier or Notifier()
        self._stop_requested = False
        self._stop_signal: str | None = None   # the signal that asked for the stop
        self._serving = False                  # start() went through
        self.watch = CounterWatch()
        self._problems: list[Problem] = []     # as last logged
        self._reload_requested = False
        self._wakeup = _Wakeup()
        self.started_ns = time.time_ns()
        self.driver: Driver | None = None
        self.control: ControlServer | None = None
        self.loop: AcquisitionLoop | None = None
        self.recorder: Recorder | None = None
        self.health: DriftWatch | None = None
        self.stream = LiveStream()             # subscribers: the Foxglove bridge
        self.metrics: MetricsWriter | None = None
        self.jobs: CalibrationJobs | None = None
        self.auto: AutoCalibration | None = None   # [calibration] auto, when on
        self.lock = StateLock(config.paths.sessions_dir)
        #: Why the active calibration is not in force (None: it is), for ``status``.
        self.calibration_problem: str | None = None

    # -- signals ----------------------------------------------------------------------------
    def request_stop(self, signum: int | None = None, _frame: object = None) -> None:
        """SIGTERM/SIGINT (or any thread): finish and exit. Lock-free, see :class:`_Wakeup`."""
        if signum is not None:
            self._stop_signal = signal.Signals(signum).name
        self._stop_requested = True
        self._wakeup.set()

    def request_reload(self, *_: object) -> None:
        """SIGHUP: re-read the configuration and the active calibration."""
        self._reload_requested = True
        self._wakeup.set()

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)
        signal.signal(signal.SIGHUP, self.request_reload)

    # -- start-up ---------------------------------------------------------------------------
    def start(self) -> None:
        """Everything up to READY (except waiting for the first sample).

        Raises
        ------
        StartupError
        """
        cfg = self.config
        paths = cfg.paths
        where = f"{cfg.source}: " if cfg.source else ""
        log.info("daqd %s starting (pid %d, configuration %s)", __version__, os.getpid(),
                 cfg.source or "built-in defaults")
        # A frame is stamped when the acquisition thread gets the GIL back after its
        # read; while the recorder derives a batch, that takes up to one switch
        # interval (5 ms by default); 1 ms shortens that wait fivefold.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        # What the configuration names (the model, the driver and its keys) is checked
        # before anything is created: a bad configuration leaves nothing behind.
        try:
            self.base_model = load_base_model(cfg.robot.model)
        except ModelError as exc:
            raise StartupError(f"{where}key robot.model: {exc}", EXIT_CONFIG) from exc
        if cfg.metrics.textfile is not None:
            self.metrics = MetricsWriter(cfg.metrics.textfile, self._status)
            try:
                render({})
            except ImportError:
                raise StartupError(f"{where}key metrics.textfile: prometheus-client is not "
                                   "installed (pip install 'shoulder-daq[metrics]')",
                                   EXIT_CONFIG) from None
        if StateLock.held(paths.sessions_dir):    # before opening a device it may be using
            raise StartupError(f"another daqd is using {paths.sessions_dir}")
        try:
            self.driver = open_driver(cfg.driver)
        except DriverError as exc:
            code = EXIT_CONFIG if isinstance(exc, (DriverConfigError, DriverNotAvailable)) \
                else EXIT_DRIVER
            raise StartupError(f"{where}{exc}", code) from exc
        driver = self.driver
        log.info("driver open: %s", driver.describe())
        try:
            paths.sessions_dir.mkdir(parents=True, exist_ok=True)
            paths.runtime_dir.mkdir(parents=True, exist_ok=True, mode=0o750)
        except OSError as exc:
            raise StartupError(f"cannot create {exc.filename}: {exc.strerror}") from exc
        try:
            self.lock.acquire()               # before recovering: never another daemon's file
            leftovers = recover_leftovers(paths.sessions_dir)
        except SessionError as exc:
            raise StartupError(str(exc)) from exc
        except OSError as exc:
            raise StartupError(f"{exc.filename or paths.sessions_dir}: "
                               f"{exc.strerror or exc}") from exc
        for info, results in leftovers:
            lost = "; ".join(r.stopped for r in results if r.data_lost)
            log.warning("recovered session %s left unfinished by an earlier run: %d samples kept "
                        "(damaged originals kept as %s)%s", info.id, info.samples,
                        ", ".join(str(r.backup) for r in results if r.backup) or "-",
                        f"; data lost: {lost}" if lost else "")
        try:
            self.calibration = load_active_calibration(paths.state_dir, self.base_model)
        except CALIBRATION_ERRORS as exc:     # never stop acquiring over a calibration
            self.calibration_problem = f"{exc}"
            self.calibration = no_calibration(self.base_model, self.calibration_problem)
            log.error("calibration refused: %s; acquiring with no calibration in force "
                      "(raw counts recorded; live values from the blueprint model)", exc)
        if self.calibration.version is None and self.calibration_problem is None:
            log.warning("no calibration in %s yet: using the blueprint model (%s) for live "
                        "values", paths.calibrations_dir, self.base_model.source)
        elif self.calibration.version is not None:
            log.info("calibration %s in force", self.calibration.label)
        self.live = LiveState()
        self.switch = CalibrationSwitch(self.calibration)
        self.recorder = Recorder(paths.sessions_dir, cfg.session, self._session_context,
                                 rate_hz=driver.rate_hz)
        self.loop = AcquisitionLoop(driver, self.switch, (self.live, self.recorder, self.stream),
                                    watchdog=self.notifier.watchdog)
        self.jobs = CalibrationJobs(loop=self.loop, recorder=self.recorder, switch=self.switch,
                                    state_dir=paths.state_dir, reload=self.reload_calibration,
                                    model_source=self.base_model.source,
                                    rate_hz=driver.rate_hz, live=self.stream,
                                    stall_timeout_s=cfg.calibration.worker_stall_s)
        self.health = DriftWatch(self.loop.event, remedy=(
            None if cfg.calibration.auto == "off" else AUTO_REMEDY))
        self.loop.add_listener(self.health)
        self.health.start()
        self._start_auto()
        self.recorder.start_thread()
        self.loop.start()
        c = cfg.control
        self.control = ControlServer(paths.socket_path, self.handle, mode=c.socket_mode,
                                     max_request_bytes=c.max_request_bytes,
                                     max_clients=c.max_clients)
        try:
            self.control.start()
        except ControlError as exc:
            raise StartupError(str(exc)) from exc
        log.info("control socket %s", paths.socket_path)
        if self.metrics is not None:
            self.metrics.start()
            log.info("metrics every %g s in %s", self.metrics.period_s, self.metrics.path)

    def _parts(self) -> tuple[Driver, AcquisitionLoop, Recorder]:
        """The driver, loop and recorder, for what runs only after :meth:`start`."""
        if self.driver is None or self.loop is None or self.recorder is None:
            raise RuntimeError("daqd has not started")
        return self.driver, self.loop, self.recorder

    def _session_context(self) -> SessionContext:
        cal = self.switch.current
        driver, _, _ = self._parts()
        return SessionContext(robot_id=self.config.robot.id, operator=self.config.robot.operator,
                              driver=driver.describe(), config_text=self.config.text,
                              calibration_version=cal.version, calibration_json=cal.json_text,
                              device_name=self.config.robot.name,
                              device_id=self.config.robot.id if self.config.robot.id_set else "")

    # -- running ------------------------------------------------------------------------------
    def run(self) -> int:
        """Start, serve until SIGTERM/SIGINT, stop cleanly; the exit code."""
        try:
            self.start()
            return self.serve()
        finally:
            self.shutdown()

    def serve(self) -> int:
        """After :meth:`start`: READY=1 once the first sample is in, then sleep until a
        stop request (0), waking only for a reload or the next ``STATUS=`` update."""
        driver, loop, _ = self._parts()
        self._serving = True
        waits = 0                           # of 0.5 s
        while not loop.first_sample.wait(0.5):
            if self._stop_requested:
                return 0
            self.notifier.watchdog()        # the loop passes too; this covers the wait
            waits += 1
            if waits == 20:
                log.warning("no sample from %s after 10 s; still waiting", driver.describe())
            if waits % int(2 * STATUS_PERIOD_S) == 0:   # what is wrong, as soon as it shows
                self._log_problems()
                self.notifier.status("waiting for the first sample" + "".join(
                    f"; {p.message}" for p in self._problems))
        self.notifier.ready(status=self.status_line())
        log.info("acquiring (%s)", driver.describe())
        next_status = time.monotonic() + STATUS_PERIOD_S
        while True:                          # asleep until a signal or a status update
            self._wakeup.wait(next_status - time.monotonic())
            if self._stop_requested:
                return 0
            if self._reload_requested:
                self._reload_requested = False
                try:
                    self.reload_all()
                except Exception:  # noqa: BLE001 - a bug: on record, and acquisition goes on
                    log.exception("reload failed by an internal error; the running "
                                  "configuration stays")
            if time.monotonic() >= next_status:
                self._log_problems()
                self.notifier.status(self.status_line())
                next_status = time.monotonic() + STATUS_PERIOD_S

    def shutdown(self) -> None:
        """Stop acquiring, finish the open session, close the socket.

        The driver is closed before the loop is joined: that makes a read blocked in
        it (a board gone silent, a hung device) return at once, so a stop never waits
        for the loop's join timeout. The session then gets every sample read before
        the stop and is finalised as usual.
        """
        why = f"on {self._stop_signal}" if self._stop_signal else "by request" \
            if self._serving else "after a start-up failure"
        log.info("stopping %s (up %.0f s)", why, (time.time_ns() - self.started_ns) / 1e9)
        self.notifier.stopping(status="finishing the session" if self.recorder
                               and self.recorder.recording else "stopping")
        if self.jobs is not None:
            self.jobs.shutdown()             # before the loop: a job writes nothing half-done
        self._stop_auto()
        if self.loop is not None:
            self.loop.request_stop()
        if self.driver is not None:
            self.driver.close()
        if self.loop is not None and not self.loop.stop():
            log.warning("the acquisition loop did not end after the driver was closed; "
                        "finishing the session anyway")
        if self.health is not None:
            self.health.stop()
        if self.recorder is not None:
            info = self.recorder.shutdown()
            if info is not None:
                log.info("session %s finished at shutdown (%d samples)", info.id, info.samples)
        if self.metrics is not None:
            self.metrics.stop()
        if self.control is not None:
            self.control.close()
        self.lock.release()
        log.info("daqd stopped %s", why)

    def status_line(self) -> str:
        """The one line for ``systemctl status``, ending with what is wrong, if anything."""
        st = self.driver.stats if self.driver else None
        rec = self.recorder.status() if self.recorder else {}
        dropped = (st.missing if st else 0) + rec.get("overflows", 0)
        state = rec.get("state") or "idle"    # "recording ID", or why it is paused
        return (f"{self.live.rate_hz():.1f} Hz, {dropped} dropped, "
                f"{st.crc_errors if st else 0} CRC errors, calibration "
                f"{self.switch.current.label}, {state}"
                + "".join(f"; {p.message}" for p in self.current_problems()))

    def counters(self) -> Counters:
        """Every counter that can move: the driver's, the writer queue's, the loop's."""
        driver, loop, recorder = self._parts()
        return Counters(driver.stats.as_dict(), queue_overflows=recorder.overflows,
                        loop_errors=loop.errors, writer_deaths=recorder.supervise())

    def current_problems(self) -> list[Problem]:
        """What the counters' movement over the last seconds says is wrong."""
        if self.driver is None or self.loop is None or self.recorder is None:
            return []
        return problems(self.watch.movement(time.monotonic(), self.counters().as_dict()))

    def _log_problems(self) -> None:
        """A journal line when a problem appears, and one when it is gone (not every tick)."""
        now = self.current_problems()
        kinds = {p.kind for p in now}
        was = {p.kind for p in self._problems}
        for p in now:
            if p.kind not in was:
                log.warning("%s", p.message)
        for p in self._problems:
            if p.kind not in kinds:
                log.info("no longer: %s", p.message)
        self._problems = now

    # -- autonomous calibration ----------------------------------------------------------
    def _start_auto(self) -> None:
        """``[calibration] auto`` on: the auto-calibrator and its worker process."""
        cfg = self.config
        _, loop, _ = self._parts()
        if cfg.calibration.auto == "off" or self.health is None or self.jobs is None:
            return
        self.auto = AutoCalibration(
            cfg.calibration, loop=loop, switch=self.switch, health=self.health,
            jobs=self.jobs, state_dir=cfg.paths.state_dir, session=cfg.session,
            context=self._session_context, reload=self.reload_calibration,
            model_source=self.base_model.source, rate_hz=self._parts()[0].rate_hz)
        self.auto.start()
        log.info("auto-calibration %s (poses of the last %g h)", cfg.calibration.auto,
                 cfg.calibration.auto_window_h)

    def _stop_auto(self) -> None:
        if self.auto is not None:
            self.auto.stop()
            self.auto = None

    # -- reloading ------------------------------------------------------------------------
    def reload_calibration(self) -> ActiveCalibration:
        """Load the active calibration and swap it in between two samples.

        Raises
        ------
        ControlError
            The store cannot be read; the calibration in force stays.
        """
        try:
            cal = load_active_calibration(self.config.paths.state_dir, self.base_model)
        except CALIBRATION_ERRORS as exc:     # keep the one in force
            self.calibration_problem = f"{exc}; {self.switch.current.label} stays in force"
            msg = f"reload: cannot load the active calibration: {self.calibration_problem}"
            self._parts()[1].event("error", msg)        # the journal and /daq/log
            raise ControlError(msg) from exc
        self.calibration_problem = None
        self.calibration = cal
        self._parts()[1].swap_calibration(cal)
        log.info("calibration %s loaded; in force from the next sample", cal.label)
        return cal

    def reload_all(self) -> None:
        """SIGHUP: the configuration (what can change live) and the calibration.

        A file whose ``[driver]``, ``[paths]`` or ``[control]`` changed is not applied
        at all (they need a restart): applying its ``[robot]`` and ``[session]`` alone
        would record in new sessions a configuration text naming a driver that is
        not the one running."""
        _, loop, recorder = self._parts()
        self.notifier.reloading(status="reloading")
        source = self.config.source
        try:
            new = load_config(source) if source else self.config
        except ConfigError as exc:
            log.error("reload refused, keeping the running configuration: %s", exc)
            loop.event("error", f"configuration reload refused: {exc}")
            new = self.config
        restart = [f"[{what}]" for what in RESTART_TABLES
                   if getattr(new, what) != getattr(self.config, what)]
        if restart:                           # all or nothing: sessions describe what runs
            msg = (f"reload: {' and '.join(restart)} changed in {source}, which needs a "
                   f"restart; until then the running configuration stays, all of it "
                   f"(driver {self._parts()[0].describe()}), and new sessions record it")
            log.warning("%s", msg)
            loop.event("warning", msg)
            new = self.config
        if new is not self.config:
            if new.robot.model != self.config.robot.model:
                try:
                    self.base_model = load_base_model(new.robot.model)
                except ModelError as exc:     # keep the model in force
                    log.error("reload: model %s: %s; keeping the one in force",
                              new.robot.model, exc)
            auto_changed = new.calibration != self.config.calibration
            self.config = new
            recorder.settings = new.session
            if auto_changed:                  # [calibration]: the auto-calibrator anew
                self._stop_auto()
                self._start_auto()
            loop.event("info", "configuration reloaded")
        try:
            self.reload_calibration()
        except ControlError:
            pass                              # logged there; the one in force stays
        self.notifier.ready(status=self.status_line())

    # -- control requests -----------------------------------------------------------------
    def handle(self, cmd: str, args: dict[str, Any]) -> Any:
        """Serve one control request (runs in a control-socket thread)."""
        handlers = {"ping": self._ping, "status": self._status, "live": self._live,
                    "record_start": self._record_start, "record_stop": self._record_stop,
                    "reload": self._reload_cmd, "subscribe": self.stream.subscribe,
                    **(self.jobs.handlers if self.jobs else {})}
        fn = handlers.get(cmd)
        if fn is None:
            raise ControlError(f"unknown command {cmd[:40]!r} "
                               f"(expected one of: {', '.join(handlers)})")
        return fn(**_only(cmd, args, tuple(inspect.signature(fn).parameters)))

    def _ping(self) -> dict[str, Any]:
        return {"pid": os.getpid(), "version": __version__}

    def _live(self) -> dict[str, Any]:
        return self.live.snapshot()

    def status(self) -> DaemonStatus:
        """A snapshot of everything running, each counter read once."""
        driver, loop, recorder = self._parts()
        rec = recorder.status()
        counters = self.counters()
        cal = self.switch.current
        return DaemonStatus(
            pid=os.getpid(), version=__version__,
            uptime_s=(time.time_ns() - self.started_ns) / 1e9, driver=driver.describe(),
            counters=counters, rate_hz=self.live.rate_hz(), samples=self.live.samples,
            last_error=loop.last_error,
            moved=self.watch.movement(time.monotonic(), counters.as_dict()),
            calibration=CalibrationInForce(cal.version, cal.label, cal.source,
                                           self.calibration_problem),
            calibration_health=self.health.status(cal) if self.health else None,
            recording=rec, disk=DiskUsage.of(self.config.paths.state_dir),
            live_stream=self.stream.status(),
            calibration_job=self.jobs.status() if self.jobs else None,
            auto=self.auto.status() if self.auto else dict(OFF_STATUS),
            state_dir=self.config.paths.state_dir, socket=self.config.paths.socket_path)

    def _status(self) -> dict[str, Any]:
        return self.status().as_json()

    def _record_start(self, name: Any = None, duration_s: Any = None,
                      split_duration_s: Any = None, split_size_mb: Any = None) -> dict[str, Any]:
        if name is not None and not isinstance(name, str):
            raise ControlError(f"name: expected a string, got {type(name).__name__}")
        duration = _positive("duration_s", duration_s)
        split = None
        if split_duration_s is not None or split_size_mb is not None:
            split = SplitPolicy(_positive("split_duration_s", split_duration_s) or 0.0,
                                _positive("split_size_mb", split_size_mb) or 0.0)
        try:
            info = self._parts()[2].start(RecordRequest(name=name, duration_s=duration,
                                                        split=split))
        except RecordError as exc:
            raise ControlError(str(exc)) from exc
        return _info(self, info)

    def _record_stop(self) -> dict[str, Any]:
        try:
            info = self._parts()[2].stop()
        except RecordError as exc:
            raise ControlError(str(exc)) from exc
        return _info(self, info)

    def _reload_cmd(self) -> dict[str, Any]:
        cal = self.reload_calibration()
        in_force = self.switch.wait_taken(RELOAD_WAIT_S)
        return {"version": cal.version, "label": cal.label, "in_force": in_force}


def _info(d: Daemon, info: SessionInfo) -> dict[str, Any]:
    return info.as_json(d.config.paths.sessions_dir)


def _only(cmd: str, args: dict[str, Any], allowed: tuple[str, ...]) -> dict[str, Any]:
    for key in args:
        if key not in allowed:
            raise ControlError(f"{cmd}: unknown argument {str(key)[:40]!r}"
                               + (f" (expected: {', '.join(allowed)})" if allowed else ""))
    return args


def _positive(key: str, value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 \
            or value != value or value == float("inf"):
        raise ControlError(f"{key}: expected a positive number, got {value!r}")
    return float(value)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="daqd", description="The shoulder DAQ acquisition daemon.")
    p.add_argument("--config", metavar="FILE",
                   help="configuration (default: $DAQD_CONFIG or /etc/daqd/daqd.toml if it "
                        "exists, else built-in defaults)")
    p.add_argument("--log-level", default="info",
                   choices=("debug", "info", "warning", "error"), help="default: info")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # systemd's watchdog kills a hung loop with SIGABRT (WatchdogSignal=): dump every
    # thread's stack to stderr (the journal) first, so the stuck call is on record
    faulthandler.enable(file=sys.stderr, all_threads=True)
    setup_logging(args.log_level.upper())
    notifier = Notifier(unset_environment=True)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        log.error("%s", exc)
        return EXIT_CONFIG
    daemon = Daemon(config, notifier)
    daemon.install_signal_handlers()
    try:
        return daemon.run()
    except StartupError as exc:
        log.error("cannot start: %s", exc)
        return exc.exit_code
    except Exception:  # noqa: BLE001 - a bug: on record with its traceback, then exit
        log.critical("daqd stopped by an internal error", exc_info=True)
        return EXIT_SOFTWARE

