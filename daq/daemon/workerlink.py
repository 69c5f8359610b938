"""The daemon's end of a calibration worker process: started, fed, watched, ended.

Both calibration workers, the live job's (:mod:`daq.daemon.calworker`, for
:mod:`daq.daemon.caljob`) and the auto-calibrator's (:mod:`daq.daemon.autoworker`, for
:mod:`daq.daemon.autocal`), are processes of their own started with ``spawn`` at
:data:`WORKER_NICE`, so a fit of seconds never holds the acquisition loop's
interpreter lock. What the daemon does with one is the same for both and lives here:

- the process starts with :data:`WORKER_ENV` (one BLAS thread) in its environment;
- samples go in batches of at most :data:`BATCH_SAMPLES`, numbered by
  :class:`SampleNumbers` (samples since the first forwarded, gaps counted: seconds
  of motion are that over the board's rate), with at most :data:`IN_FLIGHT` batches
  unacknowledged: a send never blocks the daemon's thread, even on a worker that
  stopped reading (what cannot go waits in the caller's bounded mailbox);
- the worker's last word is timed (:attr:`WorkerProcess.silent_s`): silent for
  :data:`STALL_NOTE_S` it counts as stalled, and the caller kills it at its limit;
- ending it asks first (:class:`~daq.daemon.jobprotocol.Cancel`), and kills a worker
  that does not end within a second, or at once when it is stalled (a stopped
  process reads no message). Either way it is joined: none outlives its caller.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, Callable, Iterator, Sequence

import numpy as np

from .jobprotocol import Cancel, Samples

if TYPE_CHECKING:
    from multiprocessing.connection import Connection

    from .listeners import Mailbox, TaggedSample

__all__ = ["WORKER_ENV", "WORKER_NICE", "IN_FLIGHT", "BATCH_SAMPLES", "STALL_NOTE_S",
           "START_TIMEOUT_S", "SampleNumbers", "WorkerProcess", "lower_priority", "serve"]

#: The worker process's BLAS and OpenMP pools: one thread each. OpenBLAS reads this
#: when numpy loads, which in a spawned process happens before any code of the worker
#: runs (the daemon's main module is imported first), so it goes into the environment
#: the process starts with. On two cores a fit's second BLAS thread (which spin-waits
#: between calls) takes the core the acquisition loop wakes on; one thread costs the
#: fit little (its matrices are 1200 x 23).
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: The worker process's niceness: the scheduler gives the daemon's threads a busy
#: core first (a fit of seconds then waits, acquisition does not). ``daqd.service``
#: allows exactly ``setpriority`` out of the ``@resources`` it denies, for this.
WORKER_NICE = 10
#: Samples per message to the worker process: a backlog (the samples collected while
#: it started) arrives in pieces it takes between two of its own messages.
BATCH_SAMPLES = 100
#: Messages of samples sent to the worker process that it has not acknowledged yet (it
#: acknowledges each one it takes): at most this many, each at most BATCH_SAMPLES
#: samples (about 5 kB pickled), far below what the pipe (a socket pair) buffers.
IN_FLIGHT = 8
#: Seconds without a word from the worker process (it speaks at least twice a second,
#: and while a fit runs too) after which it counts as stalled.
STALL_NOTE_S = 3.0
#: Seconds the worker process may take to start (imports).
START_TIMEOUT_S = 60.0

#: Columns of :attr:`Samples.stamps`.
INDEX, SEQ, STATUS, T_MONO, T_WALL, GAP, DELAY = range(7)
STAMPS = 7

_environ_lock = threading.Lock()


@contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """``values`` in ``os.environ`` while a child process starts, then as they were."""
    with _environ_lock:
        saved = {k: os.environ.get(k) for k in values}
        os.environ.update(values)
        try:
            yield
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


def serve(work: "Callable[[Connection, Any], None]", conn: "Connection", spec: Any) -> None:
    """A worker process's main around ``work(conn, spec)``: Ctrl-C at daqd's terminal is
    daqd's, and a daemon that died (EOF, also mid-message: a reset connection, a broken
    pipe) is a quiet end: nothing to report, no traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        work(conn, spec)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        pass


def lower_priority() -> int:
    """In the worker process: go to :data:`WORKER_NICE`; the niceness it runs at (a
    sandbox that filters ``setpriority`` leaves it where it was: the daemon says so)."""
    try:
        return os.nice(WORKER_NICE)
    except OSError:
        return os.nice(0)


class SampleNumbers:
    """Numbers forwarded samples: index 0 is the first, a gap in the board's ``seq``
    counts its missing samples (seconds of motion are the index over the rate)."""

    def __init__(self) -> None:
        self.next_index = 0
        self.first_seq: int | None = None
        self.latest: "TaggedSample | None" = None     # the newest sample numbered

    def batch(self, items: Sequence["TaggedSample"]) -> Samples:
        """A batch's counts, status, index and every sample's stamps."""
        n = len(items)
        counts = np.empty((n, 4), dtype=np.int64)
        status = np.empty(n, dtype=np.int64)
        stamps = np.empty((n, STAMPS), dtype=np.int64)
        k = self.next_index
        for i, it in enumerate(items):
            s = it.sample
            if self.first_seq is None:
                self.first_seq = s.seq
            else:
                k += s.gap
            counts[i] = s.counts
            status[i] = s.status
            stamps[i] = (k, s.seq, s.status, s.t_mono_ns, s.t_wall_ns, s.gap, s.delay_ns)
            k += 1
        self.next_index = k
        if items:
            self.latest = items[-1]
        return Samples(counts=counts, status=status, index=stamps[:, INDEX].copy(),
                       stamps=stamps)


class WorkerProcess:
    """One worker process and the daemon's end of its pipe.

    ``target(conn, *args)`` is the process's main; ``name`` its process title.
    :meth:`start` returns at once: the caller waits for the worker's first message
    (``conn.poll``) with its own deadline and cancel.
    """

    def __init__(self, target: Callable[..., None], args: tuple[Any, ...], name: str) -> None:
        self.target, self.args, self.name = target, args, name
        self.proc: Any = None
        self.conn: Any = None
        self.pid: int | None = None
        self.in_flight = 0                   # sample messages the worker has not acknowledged
        self._heard = time.monotonic()       # the worker's last word

    def start(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=self.target, args=(child, *self.args), daemon=True,
                                name=self.name)
        with _environment(WORKER_ENV):
            self.proc.start()
        self.pid = self.proc.pid
        child.close()
        self._heard = time.monotonic()

    def alive(self) -> bool:
        return self.proc is not None and bool(self.proc.is_alive())

    def heard(self) -> None:
        """The worker said something (any message)."""
        self._heard = time.monotonic()

    def acked(self) -> None:
        """The worker took one batch of samples."""
        self.in_flight -= 1

    @property
    def silent_s(self) -> float:
        """Seconds since the worker's last word."""
        return time.monotonic() - self._heard

    @property
    def stalled(self) -> bool:
        return self.silent_s >= STALL_NOTE_S

    def forward(self, box: "Mailbox[TaggedSample]", numbers: SampleNumbers,
                keep: "Callable[[np.ndarray], None] | None" = None) -> None:
        """Send what ``box`` holds, a batch at a time, while at most :data:`IN_FLIGHT`
        are unacknowledged (``keep`` sees each batch's stamps)."""
        try:
            while self.in_flight < IN_FLIGHT and len(box):   # a backlog in pieces
                batch = numbers.batch(box.drain(BATCH_SAMPLES))
                if keep is not None and batch.stamps is not None:
                    keep(batch.stamps)
                self.conn.send(batch)
                self.in_flight += 1
        except OSError:                      # it ended or died: the caller's next look at
            pass                             # the process tells which

    def send(self, message: object) -> bool:
        """Send a control message; False when the worker is gone."""
        try:
            self.conn.send(message)
        except OSError:
            return False
        return True

    def end(self) -> None:
        """Ask a live worker to end; kill it if it has not within a second, or at once
        when it is stalled. Joined either way; the pipe closed."""
        proc = self.proc
        if proc is None:
            return
        if proc.is_alive() and self.conn is not None and not self.stalled:
            self.send(Cancel())              # room for it: see IN_FLIGHT
            proc.join(1.0)
        if proc.is_alive():
            proc.kill()
        proc.join(5.0)
        self.pid = None
        if self.conn is not None:
            self.conn.close()
