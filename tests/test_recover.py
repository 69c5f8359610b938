"""Recovering truncated sessions: every record before the cut, a complete indexed file."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
from mcap.reader import make_reader

from daq.rawfile import read_raw
from daq.session import SessionError, SessionWriter, is_complete, recover_file
from test_session import CTX, DERIVED, samples


def crashed_file(tmp_path, n=200, flush_every=10):
    """A session written as the daemon does (a chunk closed every 10 samples, 0.5 s),
    then left unfinished: the file a kill -9 leaves behind."""
    w = SessionWriter(tmp_path / "s", "crash", CTX)
    w.open()
    for i, s in enumerate(samples(n)):
        w.write_sample(s, DERIVED)
        if (i + 1) % flush_every == 0:
            w.flush()
    w._file.flush()                           # what the OS has when the process dies
    path = w.current_file
    data = path.read_bytes()
    w._file.close()
    return path, data


def test_recover_in_place_keeps_the_damaged_original(tmp_path):
    path, data = crashed_file(tmp_path, n=205)
    assert not is_complete(path)
    r = recover_file(path)
    assert r.raw_samples == 200                # the 5 in the open chunk are lost
    assert is_complete(path) and r.path == path
    assert r.backup.read_bytes() == data
    with open(path, "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        assert summ.statistics.message_count == 5 * 200
        assert [a.name for a in reader.iter_attachments()] == ["calibration-blueprint.json"]
        assert "session" in {m.name for m in reader.iter_metadata()}
    seqs = read_raw(path).seq.tolist()
    assert len(seqs) == 200 and all((b - a) % 65536 == 1 for a, b in zip(seqs, seqs[1:]))
    assert recover_file(path).already_complete


@pytest.mark.parametrize("cut", [0.3, 0.5, 0.77, 0.95, 0.999])
def test_a_cut_anywhere_keeps_every_whole_chunk_before_it(tmp_path, cut):
    path, data = crashed_file(tmp_path, n=200)
    full = recover_file(path, tmp_path / "full.mcap").raw_samples
    assert full == 200
    cut_file = tmp_path / "cut.mcap"
    cut_file.write_bytes(data[:int(len(data) * cut)])
    r = recover_file(cut_file, tmp_path / "out.mcap")
    assert is_complete(tmp_path / "out.mcap") and cut_file.read_bytes() == data[:int(len(data) * cut)]
    # chunks hold 10 samples: at most one chunk (and what follows the cut) is lost
    assert 200 * cut - 10 - 1 <= r.raw_samples <= 200 * cut + 1
    assert r.raw_samples % 10 == 0 and r.stopped


def test_refuses_what_is_not_mcap(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"not an mcap file at all")
    with pytest.raises(SessionError, match="not an MCAP file"):
        recover_file(p)
    with pytest.raises(SessionError, match="no such file"):
        recover_file(tmp_path / "missing.mcap")


def test_daqctl_sessions_recover(tmp_path):
    path, _ = crashed_file(tmp_path, n=40)
    copy = tmp_path / "copy.mcap"
    shutil.copy(path, copy)
    out = tmp_path / "fixed.mcap"
    cmd = [sys.executable, "-m", "daq.cli", "sessions", "recover"]
    r = subprocess.run(cmd + [str(copy), "--out", str(out), "--json"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["raw_samples"] == 40 and is_complete(out)
    assert not is_complete(copy)
    r = subprocess.run(cmd + [str(copy)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "damaged original kept" in r.stdout and is_complete(copy)
    r = subprocess.run(cmd + [str(tmp_path / "nope.mcap")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1 and r.stderr.startswith("daqctl: ") and "no such file" in r.stderr
