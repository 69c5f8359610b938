"""The recorder's disk-space state machine: a session pauses when its file system runs
low or full and goes on by itself, in a new part, when space returns.

Two states, :attr:`DiskSpace.paused` ``None`` (writing) or the reason (paused: no part
open, samples counted, not recorded), and one method per transition, named for what
causes it; each says so in the journal, the session's index and ``/daq/log``:

- :meth:`DiskSpace.low_space`: free space under ``min_free_mb`` before a chunk; the
  open part is finished cleanly (writing -> paused).
- :meth:`DiskSpace.write_failed`: ENOSPC (or a quota) while writing anyway; the part
  is cut back to its last flushed chunk, a readable file, and put on the list of parts
  to mend (-> paused; the samples the cut took count as not recorded).
- :meth:`DiskSpace.space_back`: free space above the limit plus a margin, so that a
  disk at the limit does not make a part per chunk (paused -> writing, in a new part).
- :meth:`DiskSpace.session_ended`: the session finished or failed (-> writing, for
  the next one).

Beside the states, the work that waits for space: the parts a full disk cut (completed
in place by :meth:`DiskSpace.mend`, even after their session ended; such a session is
indexed ``incomplete`` until then) and index writes a full disk refused (retried).
Everything here runs in the session-writer thread, under the recorder's lock except
:meth:`~DiskSpace.mend`.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import Callable

from ..session import SessionError, SessionInfo, SessionWriter, recover_file, write_info

__all__ = ["DiskSpace"]

log = logging.getLogger("daq.recorder")


class DiskSpace:
    """Whether the open session waits for disk space, and what a full disk left to do.

    Parameters
    ----------
    sessions_dir : Path
        Where the sessions are written: the file system whose free space counts.
    report : callable
        Called with the recorder's ``last_error`` on each transition: why it paused,
        or None once it resumed.
    """

    def __init__(self, sessions_dir: Path, report: Callable[[str | None], None]) -> None:
        self.sessions_dir = sessions_dir
        self._report = report
        self.paused: str | None = None          # why the open session waits for space
        self.paused_samples = 0                 # samples not recorded during this pause
        self._pause_mono_ns = 0
        self._unmended: list[tuple[SessionInfo, Path]] = []   # parts cut by ENOSPC
        self._owed: list[SessionInfo] = []      # finished sessions' index writes to retry
        self._stopped_as: dict[str, str] = {}   # an incomplete session's status once mended
        self._index_due = False                 # the open session's index write failed

    def free_mb(self) -> float | None:
        """Free space (MB) for unprivileged writers on the sessions' file system."""
        try:
            return shutil.disk_usage(self.sessions_dir).free / 1e6
        except OSError:
            return None

    @property
    def pending(self) -> bool:
        """Parts to mend or indexes to write: the writer thread wakes every chunk."""
        return bool(self._unmended or self._owed)

    # -- transitions --------------------------------------------------------------------------
    def check(self, w: SessionWriter, min_free_mb: float) -> None:
        """Before each chunk: retry a refused index write, then :meth:`low_space` or
        :meth:`space_back` as the free space says."""
        if self._index_due:
            self._write_index(w)
        free = self.free_mb()
        if free is None:
            return
        if self.paused is None and free < min_free_mb:
            self.low_space(w, free, min_free_mb)
        elif self.paused is not None and free >= min_free_mb + max(1.0, 0.05 * min_free_mb):
            self.space_back(w, free)

    def low_space(self, w: SessionWriter, free: float, min_free_mb: float) -> None:
        """Writing -> paused: finish the open part cleanly."""
        reason = (f"only {free:.1f} MB free in {self.sessions_dir} (min_free_mb "
                  f"{min_free_mb:g}); recording resumes when space returns")
        w.write_log("warning", f"recording paused: {reason}", time.time_ns())
        w.flush()
        w.end_part()
        self._pause(w, reason)

    def write_failed(self, w: SessionWriter, exc: OSError, unwritten: int) -> None:
        """A write failed with ENOSPC (or a quota): keep what was flushed, pause. The
        samples the cut took and the ``unwritten`` ones of the batch count as not
        recorded."""
        cut = self.abandon(w)
        w.release_reserve()                   # room for the index to say 'paused'
        if self.paused is None:
            self._pause(w, f"the disk is full ({exc.strerror or exc}) writing "
                           f"{w.current_file}; recording resumes when space returns")
        self.paused_samples += cut + unwritten

    def space_back(self, w: SessionWriter, free: float) -> None:
        """Paused -> writing, in a new part; the gap on ``/daq/log``."""
        gap_s = (time.monotonic_ns() - self._pause_mono_ns) / 1e9
        w.new_part(time.time_ns())
        text = (f"recording resumed in part {len(w.info.files)} after {gap_s:.1f} s "
                f"without disk space ({self.paused_samples} sample(s) not recorded; "
                f"{free:.1f} MB free)")
        w.write_log("warning", text, time.time_ns())
        log.warning("session %s: %s", w.info.id, text)
        self.paused = None
        self._report(None)
        self._write_index(w, "recording")

    def session_ended(self) -> None:
        """The session finished or failed: the next one starts writing."""
        self.paused = None

    def _pause(self, w: SessionWriter, reason: str) -> None:
        self.paused = reason
        self._report(f"recording paused: {reason}")
        self._pause_mono_ns = time.monotonic_ns()
        self.paused_samples = 0
        log.warning("session %s paused: %s", w.info.id, reason)
        self._write_index(w, "paused")

    def _write_index(self, w: SessionWriter, status: str | None = None) -> None:
        try:
            w.write_index(status or w.info.status)
            self._index_due = False
        except OSError:
            if status:
                w.info.status = status
            self._index_due = True            # the disk is full: next time

    # -- what a full disk left to do ----------------------------------------------------------
    def abandon(self, w: SessionWriter) -> int:
        """Cut ``w``'s open part back to its last flush and put it on the list of parts
        to mend; the samples cut off."""
        try:
            cut = w.abandon_part()
        except OSError as exc2:
            log.error("cutting %s back to its last chunk: %s", w.current_file, exc2)
            cut = None
        if cut is None:
            return 0
        self._unmended.append((w.info, cut[0]))
        return cut[1]

    def closed(self, info: SessionInfo, status: str) -> None:
        """A session closed as ``status``: its index says so only when every part is
        complete, else ``incomplete`` until :meth:`mend` has completed them."""
        info.status = status
        if any(i is info for i, _ in self._unmended):
            self._stopped_as[info.id], info.status = status, "incomplete"
        self._index_owed(info)

    def _index_owed(self, info: SessionInfo) -> None:
        """Write a finished session's index; on a full disk, again when space returns."""
        try:
            write_info(self.sessions_dir, info)
        except OSError as exc:
            log.error("session %s: index not written (%s); written when space returns",
                      info.id, exc.strerror or exc)
            if info not in self._owed:
                self._owed.append(info)

    def mend(self) -> None:
        """Outside the lock, when space is back: complete the parts a full disk cut back
        (recovered in place through the one atomic write: no ``.damaged`` copy, the cut
        part is its own backup) and write the index a full disk kept from being
        written. One part per call (a stop waits for one part at most); what cannot be
        done yet is retried after the next cycle. A session of the past whose parts are
        all mended gets the status it was stopped with (``complete``: the cut lost no
        record beyond the samples already taken off its count; or ``failed``)."""
        for info, path in self._unmended[:1]:
            try:
                size = path.stat().st_size
                free = self.free_mb()
                if free is not None and free < size / 1e6 + 1:
                    return                    # no room for the copy yet
                recover_file(path, out=path)
            except (SessionError, FileNotFoundError) as exc:  # gone: nothing to mend
                log.error("completing %s: %s", path, exc)
            except Exception as exc:  # noqa: BLE001 - still no room: retried later
                log.warning("completing %s: %s; retried when space returns", path, exc)
                return
            else:
                log.info("%s completed after the full disk", path)
            self._unmended.remove((info, path))
            if (info.status == "incomplete"
                    and not any(i is info for i, _ in self._unmended)):
                info.status = self._stopped_as.pop(info.id, "complete")
                self._index_owed(info)
        for info in list(self._owed):
            self._owed.remove(info)
            self._index_owed(info)
