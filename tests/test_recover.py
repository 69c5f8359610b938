"""Recovering truncated sessions: every record before the cut, a complete indexed file."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
from mcap.reader import make_reader

from daq.rawfile import read_raw
from daq.schemas import TOPICS
from daq.session import SessionError, SessionWriter, is_complete, recover_file
from support import CTX, DERIVED, samples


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


def _chunk_offsets(data: bytes) -> list[tuple[int, int]]:
    """(offset, length) of every chunk record of an MCAP file, in file order."""
    import struct
    out, pos = [], 8
    while pos + 9 <= len(data):
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if data[pos] == 0x06:
            out.append((pos, 9 + length))
        pos += 9 + length
    return out


def _damage_first_chunk(path, data):
    offset, length = _chunk_offsets(data)[0]
    b = bytearray(data)
    b[offset + length - 20] ^= 0x08                  # inside its zstd data: CRC fails
    path.write_bytes(bytes(b))
    return offset


PROGRESS = {"timestamp": {"sec": 1, "nsec": 0}, "job": "j1", "state": "running",
            "elapsed_s": 1.0, "usable_poses": 3, "kept_poses": 3, "target_sigma": 0.05,
            "parameters": [], "coverage": 0.1, "next_move": "tilt"}


def test_a_damaged_first_chunk_loses_only_its_own_samples(tmp_path, capsys):
    """The schema and channel records are in the first chunk only: with it damaged, the
    later chunks' channels come from daqd's layout (each message checked against its
    schema, and said so), so recover keeps all of them, exits 3, and the result passes
    an independent reader and MCAP checker."""
    from daq.cli.main import main as daqctl
    from support import doctor
    w = SessionWriter(tmp_path / "s", "first", CTX)
    w.open()
    ss = samples(100)
    for i, s in enumerate(ss):
        w.write_sample(s, DERIVED)
        if i in (3, 60):                      # an on-demand channel, registered in chunk 1
            w.write_message("/calibration/progress", s.t_wall_ns, PROGRESS)
        if (i + 1) % 10 == 0:
            w.flush()
    w._file.flush()
    path = w.current_file
    offset = _damage_first_chunk(path, path.read_bytes())
    w._file.close()

    out = tmp_path / "fixed.mcap"
    code = daqctl(["sessions", "recover", str(path), "--out", str(out), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 3 and doc["data_lost"] and doc["raw_samples"] == 90
    assert f"damaged chunk at byte {offset}" in doc["stopped"]
    assert "daqd's channel layout" in doc["stopped"] and "/calibration/progress" in doc["stopped"]
    doctor(out)
    with open(out, "rb") as f:                # the mcap library's reader, not ours
        reader = make_reader(f, validate_crcs=True)
        got = {}
        for schema, channel, message in reader.iter_messages():
            got.setdefault(channel.topic, []).append(json.loads(message.data))
            assert json.loads(schema.data) == TOPICS[channel.topic].schema
    assert [m["seq"] for m in got["/lvdt/raw"]] == [s.seq for s in ss[10:]]
    assert [m["counts"] for m in got["/lvdt/raw"]] == [list(s.counts) for s in ss[10:]]
    assert len(got["/lvdt/length"]) == 90 and got["/calibration/progress"] == [PROGRESS]
    raw = read_raw(path, skip_damaged=True)   # export and recalibrate read them too
    assert raw.seq.tolist() == [s.seq for s in ss[10:]]
    assert any("daqd's channel layout" in x for x in raw.warnings)


@pytest.mark.parametrize("profile, topic, payload", [
    ("someone-else", "/lvdt/raw", {"seq": 1, "counts": [1, 2, 3, 4], "status": 0, "gap": 0}),
    ("shoulder-daq", "/other", {"x": 1}),
])
def test_a_lost_channel_definition_is_never_guessed_for_a_foreign_or_misfitting_file(
        tmp_path, profile, topic, payload):
    """Only a file of daqd's whose messages fit the layout's schema gets a channel
    inferred; otherwise the messages are left out, counted and reported as lost."""
    from mcap.writer import Writer
    p = tmp_path / "f.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile=profile, library="elsewhere")
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel(topic, "json", sid)
        for i in range(30):
            w.add_message(cid, log_time=i, publish_time=i, data=json.dumps(payload).encode())
            if i % 10 == 9:
                w.flush()
    data = p.read_bytes()
    last, length = _chunk_offsets(data)[-1]
    cut = data[:last + length]                        # a killed writer's file: no summary
    p.write_bytes(cut)
    _damage_first_chunk(p, cut)
    r = recover_file(p, tmp_path / "out.mcap")
    assert r.data_lost and r.raw_samples == 0 and r.messages == 0
    assert "20 message(s) of channel(s) 1 left out" in r.stopped
