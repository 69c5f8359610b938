"""Files that appear complete or not at all (the one atomic-write helper), and their digests.

Every file the project replaces or publishes (calibration versions and the ``active``
pointer, session index files, exported and recovered sessions) is written the same
way: to a temporary file in the same directory (so the rename cannot cross a file
system), fsync'ed, renamed over the target (or hard-linked to it, when the name must
not be taken yet), and the directory fsync'ed so the new name survives a power cut.
A reader sees the old file or the new one, never half of one.

The temporary file is created with mode 0666 and the process umask applies, as for
any ``open()``: 0640 under the unit's ``UMask=0027``, not 0600 whatever the umask.
"""

from __future__ import annotations

import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Iterator

__all__ = ["atomic_write", "atomic_file", "fsync_dir", "sha256_file"]


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """fsync a directory, so that the names created or renamed in it are durable."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_file(path: str | os.PathLike[str], *, exclusive: bool = False,
                owner_from_dir: bool = False) -> Iterator[BinaryIO]:
    """Write ``path`` through a binary file object; it appears only when the block ends.

    Parameters
    ----------
    path : path-like
        The file to create or replace.
    exclusive : bool
        Publish with ``os.link``, which fails if ``path`` exists: two writers can never
        take the same name. Default: replace ``path`` (``os.replace``).
    owner_from_dir : bool
        When running as root in a directory owned by another user (``sudo daqctl ...``
        in the daemon's state directory), give the file the directory's owner and
        group, so that the daemon can read it whatever root's umask. Ignored otherwise.

    Raises
    ------
    FileExistsError
        With ``exclusive``, when ``path`` exists (nothing is written).
    OSError
        When the file cannot be written (the temporary file is removed).
    """
    target = Path(path)
    tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0),
                 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            if owner_from_dir and os.geteuid() == 0:
                st = os.stat(target.parent)
                if st.st_uid != 0:
                    os.fchown(f.fileno(), st.st_uid, st.st_gid)
            yield f
            f.flush()
            os.fsync(f.fileno())
        if exclusive:
            os.link(tmp, target)
        else:
            os.replace(tmp, target)
        fsync_dir(target.parent)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write(path: str | os.PathLike[str], data: bytes | str, *,
                 exclusive: bool = False, owner_from_dir: bool = False) -> None:
    """Write ``data`` (str as UTF-8) to ``path`` atomically; see :func:`atomic_file`.

    Raises
    ------
    FileExistsError
        With ``exclusive``, when ``path`` exists.
    OSError
        When the file cannot be written.
    """
    with atomic_file(path, exclusive=exclusive, owner_from_dir=owner_from_dir) as f:
        f.write(data.encode("utf-8") if isinstance(data, str) else data)


def sha256_file(path: str | os.PathLike[str]) -> str:
    """The SHA-256 of a file's bytes, hex (read in 1 MiB blocks).

    Raises
    ------
    OSError
        When the file cannot be read.
    """
    import hashlib
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()
