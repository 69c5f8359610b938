"""The ADC board, emulated on a pseudo-terminal (``daqctl emulate-board``).

It speaks the board's side of spec 5: binary (5.1) or ASCII (5.2) frames on a serial
line, or it plays a LAWICEL/SLCAN serial-CAN adapter carrying the 5.3 frames, so that
python-can's ``slcan`` interface (and with it the ``can`` driver) reads it from
another process. A symlink at ``link`` points at the pty's slave, as
``/dev/serial/by-id/...`` points at a USB adapter; "unplugging" removes the link and
the pty, "replugging" makes a new pty and re-points the link.

Samples come from :class:`calib.simulate.SimulatedShoulder` or from recorded counts
(``daqctl emulate-board --from`` reads a CSV of spec 2 or an MCAP session of spec 3). Sample ``k`` is due at
``t0 + k / rate`` (monotonic deadlines). Every sample's fate can be written to a
*sent log* (JSON lines), so a test can check that everything a driver delivered was
sent intact, and that nothing else is missing.

Sent-log lines: ``{"seq": s, "counts": [c1..c4], "status": st, "t_ns": T, "fate": F}``
(``T``: wall clock, ns, when the frame was queued for the pty) with ``F``
one of ``sent`` (all its bytes are in the pty or queued for it), ``dropped`` (a
``--drop-rate`` fault: never sent), ``corrupted`` (sent with one byte flipped: must
not be delivered), ``truncated`` (cut short: must not be delivered), ``unsent`` (the reader was not keeping up and the pty was full, or
the SLCAN channel was closed); and ``{"event": "unplug" | "replug", "link": path,
"tty": slave}``.
"""

from __future__ import annotations

import errno
import json
import os
import select
import signal
import subprocess
import sys
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Iterator

import numpy as np

from .base import Frame
from .framing import encode_ascii, encode_binary, encode_can

if TYPE_CHECKING:
    from calib.model import ShoulderModel

__all__ = ["EmulatorFaults", "PtyLink", "BoardEmulator", "EmulatorProcess", "read_sent_log",
           "frames_from_counts", "frames_from_simulation", "EMULATOR_FRAMINGS"]

EMULATOR_FRAMINGS = ("binary", "ascii", "slcan")
#: Bytes queued for a pty nobody reads before new samples count as ``unsent``.
_MAX_BACKLOG = 1 << 16
#: With --baud, how far ahead of the line the emulator writes, s.
_LINE_AHEAD_S = 0.001
_SLCAN_VERSION = b"V1013\r"
_SLCAN_SERIAL = b"NEMU1\r"


@dataclass(frozen=True)
class EmulatorFaults:
    """Fault injection. Rates are probabilities per sample.

    ``garbage_rate``: random noise bytes (1..40) before a frame; for serial framings
    they never contain a sync byte (``A5``) or ``$`` (noise that does is a frame
    boundary and may legitimately merge with what follows); for SLCAN the noise is a
    frame of another identifier (``7FF``, other traffic on the bus) or a line with a
    garbled identifier (``tZZZ...``, which python-can cannot parse).
    ``corrupt_rate``: a frame sent with one byte altered (serial) or with a wrong
    length of 7 bytes (SLCAN).
    ``truncate_rate``: a frame cut short (serial framings only), its start and sync
    intact, so the parser's window over it runs into the next frame: the false-sync
    case, which must not cost that next frame.
    ``drop_rate``: a sample never sent (its seq is skipped).
    ``unplug_after_s``: seconds of streaming before the link is removed, then
    ``replug_after_s`` later a new pty and link appear; ``unplug_count`` times
    (0: forever).
    """

    garbage_rate: float = 0.0
    corrupt_rate: float = 0.0
    truncate_rate: float = 0.0
    drop_rate: float = 0.0
    unplug_after_s: float | None = None
    replug_after_s: float = 1.0
    unplug_count: int = 1


def frames_from_simulation(seed: int = 0, rate_hz: float | None = None,
                           truth: dict[str, float] | None = None,
                           model: "ShoulderModel | None" = None) -> Iterator[Frame]:
    """Endless frames of a simulated shoulder (``model``: default the blueprint, with
    ``truth`` applied); seq wraps at 65536.

    Raises
    ------
    calib.model.ModelError
        An unknown parameter in ``truth``, at once (not at the first frame).
    """
    from calib.model import default_model

    true_model = (model or default_model()).with_values(truth or {})
    return _simulated(true_model, seed, rate_hz)


def _simulated(true_model: "ShoulderModel", seed: int, rate_hz: float | None
               ) -> Iterator[Frame]:
    from calib.simulate import SimulatedShoulder

    sim = SimulatedShoulder(true_model, seed=seed, rate_hz=rate_hz)
    block = max(1, min(1000, int(sim.rate_hz)))
    k = 0
    while True:
        for c in sim.take(block).counts.tolist():
            yield Frame((c[0], c[1], c[2], c[3]), k % 65536, 0)
            k += 1


def frames_from_counts(counts: np.ndarray, seq: np.ndarray | None = None,
                       status: np.ndarray | None = None) -> Iterator[Frame]:
    """Frames of recorded samples, in order: ``counts`` (n, 4); without ``seq`` the row
    index is the seq (wrapped at 65536 as the board's); a missing status is 0; status
    bits 4..7, which the board never sets, are cleared.

    The file formats are the daemon's (``daqctl emulate-board --from`` reads the file
    with :func:`daq.rawfile.read_raw` and hands over its arrays): drivers/ reads no
    session files.
    """
    n = len(counts)
    seq = (seq if seq is not None else np.arange(n)) % 65536
    status = (status if status is not None else np.zeros(n, dtype=np.int64)) & 0x0F
    return (Frame((c[0], c[1], c[2], c[3]), s, st)
            for c, s, st in zip(counts.tolist(), seq.tolist(), status.tolist()))


class PtyLink:
    """A pseudo-terminal whose slave is reachable through a symlink at ``link``.

    The emulator keeps its own slave descriptor open (raw mode), so the pty lives and
    keeps its settings while readers come and go; the master is non-blocking.
    """

    def __init__(self, link: str | Path) -> None:
        self.link = Path(link)
        self.master: int | None = None
        self._slave: int | None = None
        self.tty: str | None = None

    def plug(self) -> None:
        """Make a new pty and point the link at it (replacing an older link, never a file).

        Raises
        ------
        OSError
            The link's directory is missing or not writable, or a non-link is in the way.
        """
        if self.link.exists() and not self.link.is_symlink():
            raise FileExistsError(f"{self.link}: exists and is not a symlink; not replacing it")
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self._slave, self.tty = master, slave, os.ttyname(slave)
        tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
        try:
            tmp.unlink(missing_ok=True)
            os.symlink(self.tty, tmp)
            os.replace(tmp, self.link)       # atomic re-point, like udev
        except OSError:
            os.close(master)
            os.close(slave)
            self.master = self._slave = None
            raise

    def unplug(self) -> None:
        if self.master is None:
            return
        try:
            if self.link.is_symlink() and os.readlink(self.link) == self.tty:
                self.link.unlink()
        except OSError:
            pass
        for fd in (self.master, self._slave):
            try:
                os.close(fd)                 # type: ignore[arg-type]
            except OSError:
                pass
        self.master = self._slave = None

    @property
    def plugged(self) -> bool:
        return self.master is not None


class BoardEmulator:
    """Streams frames on a :class:`PtyLink` at ``rate_hz`` with faults.

    Parameters
    ----------
    frames
        The samples to send, in order (an iterator; finite for a file).
    framing
        ``binary``, ``ascii`` or ``slcan``.
    link
        Where the symlink to the pty goes.
    rate_hz
        Samples per second.
    faults
        What to break.
    seed
        Seeds the fault draws: the same seed faults the same samples in every run.
    sent_log
        A text stream for the sent log (see the module docstring), or None.
    count
        Stop sending after this many samples (None: until the frames run out); the
        pty stays until :meth:`stop`.
    frame_id
        The CAN identifier of SLCAN frames.
    start_delay_s
        Seconds between creating the link and the first sample.
    baud
        Pace the bytes as a serial line of this many baud would (10 bits a byte, 8N1);
        None: as fast as the pty takes them. Samples the line cannot carry pile up
        and become ``unsent``, as they would on the board.
    """

    def __init__(self, frames: Iterator[Frame], framing: str, link: str | Path, rate_hz: float,
                 faults: EmulatorFaults = EmulatorFaults(), seed: int = 0,
                 sent_log: IO[str] | None = None, count: int | None = None,
                 frame_id: int = 0x181, start_delay_s: float = 0.0,
                 baud: int | None = None) -> None:
        if framing not in EMULATOR_FRAMINGS:
            raise ValueError(f"framing {framing!r}: expected one of {', '.join(EMULATOR_FRAMINGS)}")
        if not rate_hz > 0:
            raise ValueError(f"rate {rate_hz!r}: must be > 0")
        if baud is not None and not baud > 0:
            raise ValueError(f"baud {baud!r}: must be > 0")
        self.framing = framing
        self.rate_hz = float(rate_hz)
        self.faults = faults
        self.pty = PtyLink(link)
        self._frames = frames
        # each sample's fate from a stream of its own, four draws a sample whatever
        # becomes of it, so a seed faults the same samples however the run's timing
        # goes (when the host opened the port, how much noise went before); the
        # faults' details (noise, which byte, where a cut falls) from another
        self._fates = np.random.default_rng(np.random.SeedSequence([seed, 0xB0A2D]))
        self._detail = np.random.default_rng(np.random.SeedSequence([seed, 0xB0A2D, 1]))
        self._log = sent_log
        self._count = count
        self._frame_id = frame_id
        self._start_delay = float(start_delay_s)
        self._byte_s = None if baud is None else 10.0 / baud   # one byte on the line, s
        self._line_free = 0.0            # monotonic time the line finishes what it has
        self._out = bytearray()
        self._cmd = bytearray()
        self._slcan_open = False
        self._running = True
        self.sent = 0

    # -- encoding ------------------------------------------------------------------------
    def _encode(self, frame: Frame) -> bytes:
        if self.framing == "binary":
            return encode_binary(frame)
        if self.framing == "ascii":
            return encode_ascii(frame)
        return b"t%03X8%s\r" % (self._frame_id, encode_can(frame).hex().upper().encode())

    def _garbage(self) -> bytes:
        if self.framing == "slcan":              # other traffic, or a line nobody can read
            if self._detail.random() < 0.5:
                return b"t7FF8%s\r" % self._detail.bytes(8).hex().upper().encode()
            return b"tZZZ8%s\r" % self._detail.bytes(8).hex().upper().encode()
        noise = self._detail.integers(0, 256, int(self._detail.integers(1, 41)), dtype=np.uint8)
        noise = noise[(noise != 0xA5) & (noise != ord("$"))]
        return bytes(noise.tobytes())

    def _corrupt(self, data: bytes) -> bytes:
        if self.framing == "slcan":           # a 7-byte frame: the board's layout is 8
            return data[:4] + b"7" + data[5:5 + 14] + b"\r"
        b = bytearray(data)
        i = int(self._detail.integers(0, len(b) - (2 if self.framing == "ascii" else 0)))
        b[i] ^= 1 << int(self._detail.integers(0, 8))
        if self.framing == "ascii" and b[i] in b"$\r\n":  # keep the framing, break the sum
            b[i] ^= 0x40
        return bytes(b)

    # -- the sent log ----------------------------------------------------------------------
    def _record(self, **entry: object) -> None:
        if self._log is not None:
            self._log.write(json.dumps(entry, separators=(",", ":")) + "\n")
            self._log.flush()

    # -- I/O ---------------------------------------------------------------------------------
    def _flush_out(self) -> None:
        if not self._out or self.pty.master is None:
            return
        chunk = self._out
        if self._byte_s is not None:     # a line: keep ~3 ms (or a byte) in flight
            now = time.monotonic()
            if self._line_free > now + _LINE_AHEAD_S:
                return
            room = now + 3 * _LINE_AHEAD_S - max(self._line_free, now)
            chunk = self._out[:max(1, int(room / self._byte_s))]
        try:
            n = os.write(self.pty.master, chunk)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:       # nobody has the slave open: keep it queued
                return
            raise
        del self._out[:n]
        if self._byte_s is not None:
            self._line_free = max(self._line_free, time.monotonic()) + n * self._byte_s

    def _serve_slcan(self) -> None:
        """Answer LAWICEL commands from the host (python-can's slcan sends S6, O, C ...)."""
        if self.pty.master is None:
            return
        try:
            data = os.read(self.pty.master, 4096)
        except (BlockingIOError, OSError):
            return
        self._cmd += data
        while True:
            i = self._cmd.find(b"\r")
            if i < 0:
                break
            cmd = bytes(self._cmd[:i])
            del self._cmd[:i + 1]
            self._out += self._slcan_reply(cmd)

    def _slcan_reply(self, cmd: bytes) -> bytes:
        if not cmd:
            return b"\r"
        op = cmd[:1]
        if op in (b"O", b"L"):
            self._slcan_open = True
        elif op == b"C":
            self._slcan_open = False
        elif op == b"V":
            return _SLCAN_VERSION
        elif op == b"N":
            return _SLCAN_SERIAL
        elif op == b"F":
            return b"F00\r"
        elif op in (b"t", b"T", b"r", b"R"):
            return b"z\r" if op in (b"t", b"r") else b"Z\r"
        elif op not in (b"S", b"s", b"Z", b"M", b"m", b"X", b"Y"):
            return b"\a"
        return b"\r"

    def _send(self, frame: Frame) -> None:
        f = self.faults
        u_drop, u_garbage, u_corrupt, u_truncate = self._fates.random(4)
        entry = {"seq": frame.seq, "counts": list(frame.counts), "status": frame.status,
                 "t_ns": time.time_ns()}
        if u_drop < f.drop_rate:
            self._record(**entry, fate="dropped")
            return
        if (not self.pty.plugged or len(self._out) > _MAX_BACKLOG
                or (self.framing == "slcan" and not self._slcan_open)):
            self._record(**entry, fate="unsent")
            return
        data = self._encode(frame)
        fate = "sent"
        if u_garbage < f.garbage_rate:
            self._out += self._garbage()
        if u_corrupt < f.corrupt_rate:
            data = self._corrupt(data)
            fate = "corrupted"
        elif u_truncate < f.truncate_rate and self.framing != "slcan":
            data = data[:int(self._detail.integers(2, len(data)))]
            fate = "truncated"
        self._out += data
        self._record(**entry, fate=fate)

    def stop(self, *_: object) -> None:
        """Stop :meth:`run` (also a signal handler)."""
        self._running = False

    def open(self) -> None:
        """Create the pty and the link (before :meth:`run`, which does it if needed).

        Raises
        ------
        OSError
            The link cannot be made (see :meth:`PtyLink.plug`).
        """
        if not self.pty.plugged:
            self.pty.plug()
            self._record(event="plug", link=str(self.pty.link), tty=self.pty.tty)

    def run(self) -> None:
        """Stream until :meth:`stop` or a signal; the link is removed on the way out."""
        f = self.faults
        self.open()
        t0 = time.monotonic() + self._start_delay
        k = 0
        unplugs = 0
        plugged_s = f.unplug_after_s
        next_unplug = None if plugged_s is None else t0 + plugged_s
        replug_at: float | None = None
        exhausted = False
        try:
            while self._running:
                now = time.monotonic()
                if next_unplug is not None and now >= next_unplug and self.pty.plugged:
                    self.pty.unplug()
                    self._out.clear()
                    self._cmd.clear()
                    self._slcan_open = False
                    unplugs += 1
                    self._record(event="unplug", link=str(self.pty.link))
                    replug_at = now + f.replug_after_s
                    next_unplug = (None if plugged_s is None
                                   or (f.unplug_count and unplugs >= f.unplug_count)
                                   else replug_at + plugged_s)
                if replug_at is not None and now >= replug_at:
                    self.pty.plug()
                    replug_at = None
                    self._record(event="replug", link=str(self.pty.link), tty=self.pty.tty)
                if self.framing == "slcan":
                    self._serve_slcan()
                while not exhausted and t0 + k / self.rate_hz <= now:
                    if self._count is not None and k >= self._count:
                        exhausted = True
                        break
                    frame = next(self._frames, None)
                    if frame is None:
                        exhausted = True
                        break
                    self._send(frame)
                    k += 1
                self.sent = k
                self._flush_out()
                next_due = t0 + k / self.rate_hz if not exhausted else float("inf")
                wake = min(next_due, next_unplug or float("inf"), replug_at or float("inf"),
                           now + 0.1)        # 0.1 s: notice stop() soon after a signal
                # pacing a line: the next write is when it has room (a full pty: select)
                line_busy = (bool(self._out) and self._byte_s is not None
                             and self._line_free > time.monotonic() + _LINE_AHEAD_S)
                if line_busy:
                    wake = min(wake, self._line_free - _LINE_AHEAD_S)
                fds = [self.pty.master] if self.pty.master is not None else []
                timeout = max(wake - time.monotonic(), 0.0)
                if fds:
                    rd = fds if self.framing == "slcan" else []
                    wr = fds if self._out and not line_busy else []
                    select.select(rd, wr, [], timeout)
                else:
                    time.sleep(timeout)
        finally:
            self.pty.unplug()


class EmulatorProcess:
    """``daqctl emulate-board`` in a child process, for tests and benchmarks.

    A context manager: enters once the link exists (or raises RuntimeError with the
    child's stderr), leaves by SIGTERM (the child removes its link). ``args`` are the
    command's options after ``--link``, e.g. ``["--framing", "ascii", "--rate", "200"]``.
    """

    def __init__(self, link: str | Path, args: list[str], startup_s: float = 30.0) -> None:
        self.link = Path(link)
        self.args = list(args)
        self.startup_s = startup_s
        self.proc: subprocess.Popen[str] | None = None
        self.stderr = ""                       # the child's stderr, once stopped

    def __enter__(self) -> "EmulatorProcess":
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "daq.cli", "emulate-board", "--link", str(self.link),
             *self.args], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        deadline = time.monotonic() + self.startup_s
        while not self.link.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"emulator did not start: {self.stderr}")
            time.sleep(0.01)
        return self

    def stop(self) -> int:
        """SIGTERM the child and wait; its exit code."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(10)
        except Exception:  # noqa: BLE001 - never leave a child behind
            self.proc.kill()
            self.proc.wait()
        if self.proc.stderr is not None:
            self.stderr = self.proc.stderr.read()
            self.proc.stderr.close()
        return self.proc.returncode

    def __exit__(self, *exc: object) -> None:
        self.stop()


def read_sent_log(path: str | Path) -> list[dict[str, Any]]:
    """The sent log's entries, in order."""
    with open(path, encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]


def install_signal_handlers(emulator: BoardEmulator) -> None:
    """SIGTERM and SIGINT end :meth:`BoardEmulator.run` cleanly (the link is removed)."""
    signal.signal(signal.SIGTERM, emulator.stop)
    signal.signal(signal.SIGINT, emulator.stop)


def report(message: str) -> None:
    """One status line on stderr (tests wait for the link, users read it)."""
    print(f"emulate-board: {message}", file=sys.stderr, flush=True)
