"""calib.files: the one atomic-write helper (umask, exclusive publish, no debris)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from calib.files import atomic_file, atomic_write


@pytest.fixture
def umask():
    """Set the process umask for one test, and put the old one back."""
    old = os.umask(0o022)
    os.umask(old)
    yield lambda value: os.umask(value)
    os.umask(old)


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


@pytest.mark.parametrize("mask, mode", [(0o027, 0o640), (0o022, 0o644), (0o077, 0o600)])
def test_mode_follows_the_umask(tmp_path, umask, mask, mode):
    umask(mask)
    atomic_write(tmp_path / "new", b"x")
    assert _mode(tmp_path / "new") == mode
    (tmp_path / "old").write_bytes(b"old")
    os.chmod(tmp_path / "old", 0o600)
    atomic_write(tmp_path / "old", "new")          # a replaced file gets the umask's mode too
    assert _mode(tmp_path / "old") == mode
    assert (tmp_path / "old").read_text() == "new"


def test_replace_leaves_only_the_target(tmp_path):
    atomic_write(tmp_path / "f.json", "one")
    atomic_write(tmp_path / "f.json", "two")
    assert os.listdir(tmp_path) == ["f.json"]
    assert (tmp_path / "f.json").read_text() == "two"


def test_exclusive_never_takes_an_existing_name(tmp_path):
    atomic_write(tmp_path / "v1", b"first", exclusive=True)
    with pytest.raises(FileExistsError):
        atomic_write(tmp_path / "v1", b"second", exclusive=True)
    assert (tmp_path / "v1").read_bytes() == b"first"
    assert os.listdir(tmp_path) == ["v1"]


def test_an_error_while_writing_keeps_the_old_file_and_no_debris(tmp_path):
    (tmp_path / "f").write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_file(tmp_path / "f") as f:
            f.write(b"half")
            raise RuntimeError("writer died")
    assert (tmp_path / "f").read_text() == "old"
    assert os.listdir(tmp_path) == ["f"]


def test_unwritable_directory_raises_oserror(tmp_path):
    with pytest.raises(OSError):
        atomic_write(tmp_path / "missing" / "f", b"x")


@pytest.mark.skipif(os.geteuid() != 0, reason="chown needs root (as under sudo)")
def test_root_writing_into_a_users_directory_gives_the_file_to_that_user(tmp_path, umask):
    umask(0o077)                                   # root's umask must not lock the owner out
    d = tmp_path / "store"
    d.mkdir()
    os.chown(d, 4321, 4322)
    atomic_write(d / "f", b"x", owner_from_dir=True)
    st = (d / "f").stat()
    assert (st.st_uid, st.st_gid) == (4321, 4322)
    assert st.st_mode & stat.S_IRUSR
    atomic_write(d / "g", b"x")                    # without the option, root keeps it
    assert (d / "g").stat().st_uid == 0
