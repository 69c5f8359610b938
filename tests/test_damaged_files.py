"""Damaged session files: every read checks CRCs; nothing wrong is ever presented as data.

One flipped bit anywhere in a finished session must give either exactly the recorded
samples or a one-line refusal naming the file and the damage; ``--skip-damaged`` keeps
the intact samples and says what it left out; ``sessions recover`` keeps every intact
chunk around the damage and exits 3 when data was lost, 0 when none was.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daq.cli.main import main as daqctl
from daq.mcapfile import read_mcap_file
from daq.rawfile import RawFileError, read_raw
from daq.session import SessionWriter, is_complete, list_sessions
from support import CTX, DERIVED, samples

N = 120


def _record(sessions, n=N, flush_every=10, finish=True):
    """A session as the daemon writes it: small chunks, one closed every 10 samples."""
    w = SessionWriter(sessions, "flip", CTX, chunk_size_kb=4, fsync="close")
    w.open()
    for i, s in enumerate(samples(n)):
        w.write_sample(s, DERIVED)
        if (i + 1) % flush_every == 0:
            w.flush()
    if finish:
        w.close()
    else:
        w._file.flush()
    return w


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    d = tmp_path_factory.mktemp("finished")
    w = _record(d / "sessions")
    path = w.current_file
    return path.read_bytes(), read_raw(path)


def _flip(tmp_path, data: bytes, bit: int, name="flipped.mcap"):
    b = bytearray(data)
    b[bit // 8] ^= 1 << (bit % 8)
    p = tmp_path / name
    p.write_bytes(bytes(b))
    return p


def _same(a, b) -> bool:
    return (np.array_equal(a.counts, b.counts) and np.array_equal(a.seq, b.seq)
            and np.array_equal(a.t_s, b.t_s) and a.start_ns == b.start_ns)


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.floats(0.0, 1.0, exclude_max=True))
def test_one_flipped_bit_anywhere_is_exact_or_refused_by_name(tmp_path, finished, where):
    data, good = finished
    p = _flip(tmp_path, data, int(where * len(data) * 8))
    try:
        raw = read_raw(p)
    except RawFileError as exc:
        line = str(exc)
        assert "\n" not in line and line.startswith(f"{p}: ")
        assert re.search(r"damaged \w+ at byte \d+|not an MCAP file", line), line
        return
    assert _same(raw, good), "a flipped bit changed the samples without a word"


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.floats(0.0, 1.0, exclude_max=True))
def test_skip_damaged_keeps_only_true_samples_and_says_what_it_left_out(tmp_path, finished,
                                                                         where):
    data, good = finished
    p = _flip(tmp_path, data, int(where * len(data) * 8))
    try:
        raw = read_raw(p, skip_damaged=True)
    except RawFileError as exc:
        assert "not an MCAP file" in str(exc) or "no messages" in str(exc)
        return
    by_seq = {int(s): (int(t), tuple(c)) for s, t, c in zip(good.seq, good.log_ns, good.counts)}
    kept = {int(s): (int(t), tuple(c)) for s, t, c in zip(raw.seq, raw.log_ns, raw.counts)}
    assert all(by_seq[s] == v for s, v in kept.items())         # a subset, unaltered
    if len(kept) < len(by_seq):
        assert any("skipped" in w and "damaged" in w for w in raw.warnings), raw.warnings


@pytest.fixture(scope="module")
def unfinished(tmp_path_factory):
    """A killed writer's file that ends at a record boundary: nothing lost as it is."""
    d = tmp_path_factory.mktemp("unfinished")
    w = _record(d / "sessions", finish=False)
    path = w.current_file
    data = path.read_bytes()
    w._file.close()
    return data, read_raw(path)


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.floats(0.0, 1.0, exclude_max=True))
def test_one_flipped_bit_in_an_unfinished_file_never_passes_for_a_cut(tmp_path, unfinished,
                                                                     where):
    """A damaged length field once read as the file's end: every later chunk was
    dropped as 'truncated', and recover said no data was lost."""
    data, good = unfinished
    p = _flip(tmp_path, data, int(where * len(data) * 8))
    try:
        raw = read_raw(p, skip_damaged=True)
    except RawFileError as exc:
        assert "not an MCAP file" in str(exc) or "no messages" in str(exc), str(exc)
        return
    by_seq = {int(s): (int(t), tuple(c)) for s, t, c in zip(good.seq, good.log_ns, good.counts)}
    kept = {int(s): (int(t), tuple(c)) for s, t, c in zip(raw.seq, raw.log_ns, raw.counts)}
    assert all(by_seq[s] == v for s, v in kept.items())         # a subset, unaltered
    if len(kept) < len(by_seq):
        assert read_mcap_file(p).data_lost                      # recover exits 3


def _chunk_flip(tmp_path, data, k=3):
    """The bytes with one bit flipped in the middle of chunk ``k``, and that chunk."""
    p = tmp_path / "good.mcap"
    p.write_bytes(data)
    c = read_mcap_file(p)
    assert c.finished and not c.damage
    from mcap.reader import make_reader
    with open(p, "rb") as f:
        ci = make_reader(f).get_summary().chunk_indexes[k]
    bit = (ci.chunk_start_offset + ci.chunk_length - 20) * 8 + 3   # inside the zstd data
    return _flip(tmp_path, data, bit), ci, len(c.messages)


def test_a_damaged_chunk_is_named_with_offset_time_range_and_messages_lost(tmp_path, finished):
    data, good = finished
    p, ci, total = _chunk_flip(tmp_path, data)
    c = read_mcap_file(p)
    assert len(c.damage) == 1
    d = c.damage[0]
    assert (d.offset, d.length, d.start_ns, d.end_ns) == (
        ci.chunk_start_offset, ci.chunk_length, ci.message_start_time, ci.message_end_time)
    assert d.messages == total - len(c.messages) > 0              # counted, not guessed
    assert not c.warnings            # the chunk explains the data CRC: no "no message lost"
    with pytest.raises(RawFileError) as exc:
        read_raw(p)
    assert str(exc.value).startswith(f"{p}: damaged chunk at byte {ci.chunk_start_offset} ")
    assert f"{d.messages} message(s) lost" in str(exc.value)
    raw = read_raw(p, skip_damaged=True)
    lost = len(good) - len(raw)
    assert 0 < lost <= d.messages


def test_export_refuses_a_damaged_session_or_skips_with_the_option(tmp_path, finished,
                                                                   capsys):
    data, good = finished
    sessions = tmp_path / "state" / "sessions"
    w = _record(sessions)
    path = w.current_file
    p, ci, _ = _chunk_flip(tmp_path, path.read_bytes())
    path.write_bytes(p.read_bytes())
    out = tmp_path / "x.csv"
    args = ["sessions", "export", "latest", "--csv", "--out", str(out),
            "--state-dir", str(tmp_path / "state")]
    assert daqctl(args) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{path}: damaged chunk at byte {ci.chunk_start_offset}" in err
    assert not out.exists()
    assert daqctl(args + ["--skip-damaged"]) == 0
    cap = capsys.readouterr()
    assert "skipped" in cap.err and str(ci.chunk_start_offset) in cap.err
    rows = [ln for ln in out.read_text().splitlines() if ln and ln[0].isdigit()]
    assert 0 < len(rows) < N


def test_export_takes_a_file_path_and_never_names_its_temporary_file(tmp_path, finished,
                                                                     capsys):
    data, good = finished
    f = tmp_path / "session.mcap"
    f.write_bytes(data)
    out = tmp_path / "by-path.csv"
    assert daqctl(["sessions", "export", str(f), "--csv", "--out", str(out)]) == 0
    assert read_raw(out).counts.tolist() == good.counts.tolist()
    bad = tmp_path / "no-such-dir" / "x.csv"
    assert daqctl(["sessions", "export", str(f), "--csv", "--out", str(bad)]) == 1
    err = capsys.readouterr().err
    assert str(bad) in err and ".tmp" not in err and "no-such-dir/." not in err


def _recover(tmp_path, p, capsys):
    out = tmp_path / f"{p.stem}-fixed.mcap"
    code = daqctl(["sessions", "recover", str(p), "--out", str(out), "--json"])
    return code, json.loads(capsys.readouterr().out), out


def test_recover_keeps_every_intact_chunk_around_the_damage_and_exits_3(tmp_path, finished,
                                                                        capsys):
    data, good = finished
    p, ci, _ = _chunk_flip(tmp_path, data)
    code, doc, out = _recover(tmp_path, p, capsys)
    assert code == 3 and doc["data_lost"] and doc["damage"]
    assert is_complete(out)
    assert _same(read_raw(out), read_raw(p, skip_damaged=True))   # every intact chunk

    intact = tmp_path / "intact.mcap"
    intact.write_bytes(data)
    code = daqctl(["sessions", "recover", str(intact)])
    assert code == 0 and "nothing to recover" in capsys.readouterr().out


def test_recover_exit_codes_for_a_cut_file(tmp_path, capsys):
    w = SessionWriter(tmp_path / "s", "cut", CTX, fsync="close")   # a writer then killed
    w.open()
    for i, s in enumerate(samples(200)):
        w.write_sample(s, DERIVED)
        if (i + 1) % 10 == 0:
            w.flush()
            if i + 1 == 190:
                last_chunk = w._file.tell()          # where the 20th chunk begins
    w._file.flush()
    data = w.current_file.read_bytes()
    whole = tmp_path / "whole.mcap"
    whole.write_bytes(data)
    code, doc, out = _recover(tmp_path, whole, capsys)       # cut at a record boundary
    assert code == 0 and not doc["data_lost"] and doc["raw_samples"] == 200
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:last_chunk + 60])                   # the last chunk cut short
    code, doc, out = _recover(tmp_path, cut, capsys)
    assert code == 3 and doc["data_lost"] and doc["raw_samples"] == 190
    assert "truncated" in doc["stopped"] and is_complete(out)
    index_cut = tmp_path / "index-cut.mcap"
    index_cut.write_bytes(data[:-5])                          # only a message index cut
    code, doc, out = _recover(tmp_path, index_cut, capsys)
    assert code == 0 and doc["raw_samples"] == 200


def test_sessions_info_reads_an_unfinished_files_messages(tmp_path, capsys):
    sessions = tmp_path / "state" / "sessions"
    w = _record(sessions, n=75, flush_every=5, finish=False)   # index written at open only
    [s] = list_sessions(sessions)
    assert s.status == "recording" and s.samples == 0 and s.start_ns is None
    assert daqctl(["sessions", "info", "latest", "--json", "--state-dir",
                   str(tmp_path / "state")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["from_files"] and doc["samples"] == 75 and doc["start_time"] is not None
    assert doc["parts"][0]["channels"]["/lvdt/raw"] == 75
    assert any("not finished" in p for p in doc["parts"][0]["problems"])
    w._file.close()


def test_recalibrate_refuses_a_damaged_session_or_skips_with_the_option(tmp_path, capsys):
    from calib.model import default_model
    from calib.simulate import simulate
    from daq.rawfile import write_mcap
    s = simulate(default_model(), 60.0, seed=5)
    good = tmp_path / "good.mcap"
    write_mcap(good, s.t_s, s.counts, start_ns=1_765_000_000_000_000_000, chunk_size=8192)
    p, ci, _ = _chunk_flip(tmp_path, good.read_bytes(), k=5)
    args = ["recalibrate", "--from", str(p), "--state-dir", str(tmp_path / "state"),
            "--dry-run"]
    assert daqctl(args) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{p}: damaged chunk at byte {ci.chunk_start_offset}" in err
    assert daqctl(args + ["--skip-damaged"]) == 0
    err = capsys.readouterr().err
    assert f"damaged chunk at byte {ci.chunk_start_offset}" in err and "skipped" in err


def test_exports_and_simulate_output_follow_the_umask(tmp_path, finished):
    import os
    import stat
    data, _ = finished
    f = tmp_path / "session.mcap"
    f.write_bytes(data)
    old = os.umask(0o022)
    try:
        assert daqctl(["sessions", "export", str(f), "--csv", "--out",
                       str(tmp_path / "e.csv")]) == 0
        assert daqctl(["simulate", "--seconds", "1", "--out", str(tmp_path / "s.mcap")]) == 0
        assert daqctl(["simulate", "--seconds", "1", "--out", str(tmp_path / "s.csv")]) == 0
    finally:
        os.umask(old)
    for name in ("e.csv", "s.mcap", "s.csv"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name


def test_damage_outside_the_chunks_is_caught_by_the_data_section_crc(tmp_path, finished,
                                                                     capsys):
    """A message index has no CRC of its own; the data section's CRC covers it: the
    samples read exactly, a warning names the damage, recover rebuilds the file (exit 0,
    no message was lost)."""
    data, good = finished
    from mcap.reader import make_reader
    p = tmp_path / "good.mcap"
    p.write_bytes(data)
    with open(p, "rb") as f:
        ci = make_reader(f).get_summary().chunk_indexes[2]
    offset = min(ci.message_index_offsets.values())
    flipped = _flip(tmp_path, data, (offset + 12) * 8)          # inside its entries
    raw = read_raw(flipped)
    assert _same(raw, good)
    assert any("data section fails its CRC" in w for w in raw.warnings), raw.warnings
    code, doc, out = _recover(tmp_path, flipped, capsys)
    assert code == 0 and not doc["data_lost"] and is_complete(out)
    assert _same(read_raw(out), good)


def test_recover_in_place_updates_the_sessions_index_and_keeps_small_chunks(tmp_path, capsys):
    """After ``sessions recover FILE`` of a finished session's damaged file, ``sessions
    list`` counts the samples the file still holds (status recovered), and the result
    keeps chunks like the original's, so later damage again loses one chunk only."""
    sessions = tmp_path / "state" / "sessions"
    path = _record(sessions).current_file
    chunks_before = read_mcap_file(path).chunks
    p, ci, _ = _chunk_flip(tmp_path, path.read_bytes())
    path.write_bytes(p.read_bytes())
    assert daqctl(["sessions", "recover", str(path), "--json"]) == 3
    doc = json.loads(capsys.readouterr().out)
    assert doc["session"] == list_sessions(sessions)[0].id
    kept = len(read_raw(path))
    assert 0 < kept < N
    assert daqctl(["sessions", "list", "--json", "--state-dir", str(tmp_path / "state")]) == 0
    [s] = json.loads(capsys.readouterr().out)
    assert (s["samples"], s["status"]) == (kept, "recovered")
    assert read_mcap_file(path).chunks >= (chunks_before - 1) // 2
