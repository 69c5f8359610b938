"""Store attacks (issue 11): edited, truncated, symlinked or foreign files are refused by
name and never echoed; files follow the umask; root writes for the daemon; provenance."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import skip_unless_usable_by
from calib.store import (CalibrationStore, StoreError, content_sha256, parse_version,
                         row_ranges, rows_from_ranges)

SECRET = "root:x:0:0:the-first-line-of-a-foreign-file:/root:/bin/bash"


def _write(store, model, d03=100.7, **kw):
    return store.write(parameters=model.with_values({"d03": d03}).as_dict(),
                       std={"d01": 0.01, "d03": 0.02}, identified=["d01", "d02", "d03", "d04"],
                       fit={"method": "ml", "loss": "linear", "status": "converged"},
                       model_source=model.source, **kw)


@pytest.fixture
def foreign(tmp_path):
    """A file outside the store whose content must never appear in a message."""
    p = tmp_path / "elsewhere" / "passwd"
    p.parent.mkdir()
    p.write_text(SECRET + "\nsecond line\n")
    return p


def _refused(fn, name, *forbidden):
    with pytest.raises(StoreError) as info:
        fn()
    msg = str(info.value)
    assert str(name) in msg, msg
    for text in (SECRET, "the-first-line", *forbidden):
        assert text not in msg, msg
    return msg


def test_a_version_edited_by_hand_is_refused(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _write(store, model)
    p = store.path(1)
    doc = json.loads(p.read_text())
    doc["parameters"]["d03"] = 1e6                      # the hand edit
    p.write_text(json.dumps(doc, indent=2))
    msg = _refused(lambda: store.get(1), p)
    assert "does not match its sha256" in msg and "refused" in msg
    msg = _refused(store.active, p)                    # as the daemon reads it
    assert "active calibration" in msg
    with pytest.raises(StoreError):
        store.activate(1)                              # nor can it be made active
    del doc["sha256"]
    p.write_text(json.dumps(doc))
    assert "has no content hash" in _refused(lambda: store.get(1), p)


def test_a_truncated_version_is_refused(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _write(store, model)
    p = store.path(1)
    data = p.read_bytes()
    for cut in (len(data) // 2, len(data) - 3, 0):
        p.write_bytes(data[:cut])
        assert "not valid JSON (truncated" in _refused(lambda: store.get(1), p)


def test_a_symlinked_version_is_refused_and_never_read(tmp_path, model, foreign):
    store = CalibrationStore(tmp_path)
    _write(store, model)
    good = tmp_path / "copy.json"
    shutil.copy(store.path(1), good)                   # even a valid, sealed file elsewhere
    for target in (good, foreign):
        store.path(2).unlink(missing_ok=True)
        os.symlink(target, store.path(2))
        msg = _refused(lambda: store.get(2), store.path(2))
        assert "symbolic link" in msg
    with pytest.raises(StoreError):
        store.activate(2)
    assert store.active_version() == 1


def test_a_pointer_to_a_foreign_file_never_echoes_it(tmp_path, model, foreign):
    store = CalibrationStore(tmp_path)
    _write(store, model)
    pointer = store.dir / "active"
    pointer.unlink()
    os.symlink(foreign, pointer)                       # active -> /etc/passwd
    assert "symbolic link" in _refused(store.active_version, pointer)
    pointer.unlink()
    for text in (SECRET + "\n", f"{foreign}\n", "../../elsewhere/passwd\n", "v0001.json/..\n",
                 "/etc/passwd\n", "\x00\xff\xfe"):
        pointer.write_bytes(text.encode("latin-1"))
        msg = _refused(store.active_version, pointer, text.strip(), "passwd")
        assert "does not name a version file" in msg or "more than a pointer can be" in msg
    pointer.write_text("x" * 5000)
    _refused(store.active_version, pointer)
    os.unlink(pointer)
    os.mkfifo(pointer)                                 # never blocks, never read
    assert "not a regular file" in _refused(store.active_version, pointer)


def test_a_foreign_json_file_copied_in_is_refused_without_quoting_it(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _write(store, model)
    store.path(2).write_text(json.dumps({"version": SECRET, "parameters": SECRET}))
    _refused(lambda: store.get(2), store.path(2))


@pytest.mark.parametrize("mask, mode", [(0o027, 0o640), (0o022, 0o644), (0o077, 0o600)])
def test_versions_and_pointer_follow_the_umask(tmp_path, model, mask, mode):
    old = os.umask(mask)
    try:
        store = CalibrationStore(tmp_path)
        _write(store, model)
        _write(store, model)
        store.activate(1)
    finally:
        os.umask(old)
    for name in ("v0001.json", "v0002.json", "active"):
        assert stat.S_IMODE((store.dir / name).stat().st_mode) == mode, name


def test_rollback_makes_the_parent_active_and_deletes_nothing(tmp_path, model):
    store = CalibrationStore(tmp_path)
    with pytest.raises(StoreError, match="no active calibration"):
        store.rollback()
    _write(store, model, 100.7)
    with pytest.raises(StoreError, match="has no parent"):
        store.rollback()
    _write(store, model, 100.9)
    _write(store, model, 101.1)
    was, now = store.rollback()
    assert (was.version, now.version, store.active_version()) == (3, 2, 2)
    was, now = store.rollback()
    assert (was.version, now.version) == (2, 1)
    assert store.versions() == [1, 2, 3]


def test_every_provenance_field_is_recorded(tmp_path, model):
    data = tmp_path / "s.csv"
    data.write_text("t_s,c1,c2,c3,c4\n0,1,2,3,4\n")
    store = CalibrationStore(tmp_path / "state")
    cov = np.diag([1e-4, 2e-4, 3e-4, 4e-4])
    rec = _write(store, model, covariance=cov, bench_gains=["S3"],
                 samples_used=[0, 1, 2, 5, 6, 9], t0_ns=123, data_files=[data],
                 session_id="20261217T101010Z", replaced_lvdt=3, forced_gates=["sigma"],
                 notes=["a note"])
    doc = json.loads(store.path(1).read_text())
    import hashlib
    assert doc["data_files"] == [{"file": str(data.resolve()), "bytes": data.stat().st_size,
                                  "sha256": hashlib.sha256(data.read_bytes()).hexdigest()}]
    model_bytes = (__import__("calib").__path__[0] + "/data/reference-shoulder.toml")
    assert doc["model_sha256"] == hashlib.sha256(open(model_bytes, "rb").read()).hexdigest()
    assert doc["covariance"] == cov.tolist()
    assert doc["gains"] == {"S1": "model", "S2": "model", "S3": "bench", "S4": "model"}
    assert doc["samples_used"] == {"count": 6, "rows": [[0, 2], [5, 6], [9, 9]], "t0_ns": 123}
    assert (doc["session_id"], doc["replaced_lvdt"], doc["forced_gates"]) == (
        "20261217T101010Z", 3, ["sigma"])
    assert doc["host"] and doc["user"] and doc["software_version"].startswith("shoulder-daq ")
    assert doc["fit"]["method"] == "ml" and doc["fit"]["loss"] == "linear"
    assert doc["previous"] is None and doc["created"].endswith("Z")
    assert store.get(1) == rec and rec.to_dict() == doc


def test_a_bench_gain_keeps_its_source_and_version_through_later_versions(tmp_path, model):
    """Issue 18: v1 given S3 on the bench, v2 and v3 fitted without --gains keep
    "bench, v1" while S3 keeps its value; a fit of S3 in v3 makes it "fit, v3"."""
    store = CalibrationStore(tmp_path)
    bench = model.with_values({"S3": 3.731}).as_dict()

    def write(identified=("d01", "d02", "d03", "d04"), **kw):
        return store.write(parameters=bench, std={n: 0.01 for n in identified},
                           identified=list(identified), fit={"method": "ml"},
                           model_source=model.source, **kw)

    v1 = write(bench_gains=["S3"])
    v2 = write(gains_from=v1)
    assert v2.gains["S3"] == "bench" and v2.gain_versions == {"S3": 1}
    assert [v2.gain_label(g) for g in ("S1", "S3")] == ["model", "bench, v1"]
    v3 = write(identified=("d03", "S3"), gains_from=v2)
    assert v3.gain_label("S3") == "fit, v3"
    assert write(gains_from=v3).gain_label("S3") == "fit, v3"
    other = dict(bench, S3=3.74)                 # a value not the parent's: not its origin
    v5 = store.write(parameters=other, std={}, identified=[], gains_from=v2)
    assert v5.gain_label("S3") == "model"
    assert json.loads(store.path(2).read_text())["gain_versions"] == {"S3": 1}


def test_a_version_from_before_gain_versions_keeps_its_bytes_and_reads(tmp_path, model):
    """A version written without ``gain_versions`` (as before issue 18) is read as it was
    meant, its bench gain set by itself, its hash intact; a later version carries it."""
    store = CalibrationStore(tmp_path)
    _write(store, model.with_values({"S3": 3.731}), bench_gains=["S3"])
    p = store.path(1)
    doc = json.loads(p.read_text())
    del doc["gain_versions"]
    doc["sha256"] = content_sha256(doc)
    p.write_text(json.dumps(doc, indent=2) + "\n")       # the older writer's bytes
    before = p.read_bytes()
    old = store.get(1)
    assert old.gain_versions is None and old.gain_label("S3") == "bench, v1"
    assert old.to_dict() == doc                           # no key added on the way
    new = _write(store, model.with_values({"S3": 3.731}), gains_from=old)
    assert new.gain_label("S3") == "bench, v1" and p.read_bytes() == before
    assert store.get(1) == old


def test_gain_versions_that_name_a_model_gain_or_a_later_version_are_refused(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _write(store, model, bench_gains=["S3"])
    p = store.path(1)
    for bad in ({"S1": 1}, {"S3": 2}, {"S3": True}, {"S9": 1}, ["S3"]):
        doc = json.loads(p.read_text())
        doc["gain_versions"] = bad
        doc["sha256"] = content_sha256(doc)
        p.write_text(json.dumps(doc))
        _refused(lambda: store.get(1), p)


def test_versions_are_given_as_2_or_v2():
    assert [parse_version(t) for t in ("2", "v2", "V2", "v0002")] == [2, 2, 2, 2]
    for bad in ("", "v", "0", "v0", "-1", "2.0", "vv2", "two"):
        with pytest.raises(ValueError, match="expected a version such as 2 or v2"):
            parse_version(bad)


def test_row_ranges_round_trip():
    rows = [9, 0, 1, 2, 5, 6, 2]
    assert row_ranges(rows) == [[0, 2], [5, 6], [9, 9]]
    assert rows_from_ranges(row_ranges(rows)) == [0, 1, 2, 5, 6, 9]
    assert row_ranges(range(6000)) == [[0, 5999]]


# -- root writing for the daemon (sudo daqctl ...) ------------------------------------

SETPRIV = shutil.which("setpriv")
DAEMON_UID = 45681                                    # the daemon's uid in this test


@pytest.mark.skipif(os.geteuid() != 0 or SETPRIV is None,
                    reason="needs root and setpriv to act as the daemon's user")
def test_root_writes_a_version_the_daemon_user_can_read(model):
    import tempfile
    skip_unless_usable_by(DAEMON_UID)
    base = tempfile.mkdtemp(prefix="dqstore", dir="/tmp")   # pytest's tmp is root's 0700
    os.chmod(base, 0o755)
    state = Path(base) / "state"
    state.mkdir(mode=0o750)
    os.chown(state, DAEMON_UID, DAEMON_UID)           # as StateDirectory= makes it
    old = os.umask(0o077)                             # root's umask: would lock the daemon out
    try:
        store = CalibrationStore(state)
        _write(store, model)
    finally:
        os.umask(old)
    for p in (store.dir, store.path(1), store.dir / "active"):
        st = p.lstat()
        assert (st.st_uid, st.st_gid) == (DAEMON_UID, DAEMON_UID), p
    code = ("import sys; from calib.store import CalibrationStore;"
            "print(CalibrationStore(sys.argv[1]).active().version)")
    out = subprocess.run([SETPRIV, f"--reuid={DAEMON_UID}", f"--regid={DAEMON_UID}",
                          "--clear-groups", "--", sys.executable, "-c", code, str(state)],
                         capture_output=True, text=True, timeout=60, cwd="/")
    shutil.rmtree(base)
    assert out.returncode == 0 and out.stdout.strip() == "1", out.stderr


def _legacy(store, version, doc):
    """A version as written before content hashes: no ``sha256`` key."""
    doc = {k: v for k, v in doc.items() if k != "sha256"}
    store.path(version).write_text(json.dumps(doc, indent=1))


def test_calib_migrate_records_legacy_hashes_and_still_detects_edits(tmp_path, model, capsys):
    """Versions from before content hashes are refused until ``calib migrate`` has checked
    each (naming every file) and recorded its hash beside it; an edit after that is
    refused, and a foreign or invalid file is never recorded nor quoted."""
    from daq.cli.main import main as daqctl
    store = CalibrationStore(tmp_path)
    good = _write(store, model).to_dict()
    _legacy(store, 1, good)                                    # active, as v1 was
    no_gain = {n: v for n, v in good["parameters"].items() if n != "S1"}
    _legacy(store, 2, {**good, "version": 2, "parameters": no_gain})        # S1 missing
    _legacy(store, 3, {"version": SECRET, "parameters": SECRET})            # foreign
    _write(store, model, d03=100.9, activate=False)                          # v4: hashed
    v1 = store.path(1).read_bytes()
    msg = _refused(lambda: store.get(1), store.path(1))
    assert "has no content hash" in msg and "daqctl calib migrate" in msg
    cmd = ["calib", "migrate", "--state-dir", str(tmp_path)]

    assert daqctl(cmd + ["--dry-run"]) == 1
    out = capsys.readouterr().out
    assert f"{store.path(1)}: checked" in out and "would be recorded" in out
    assert not (store.dir / "legacy.sha256").exists()

    assert daqctl(cmd) == 1                                    # two refused: exit 1
    cap = capsys.readouterr()
    lines = dict(ln.split(": ", 1) for ln in cap.out.splitlines())
    assert lines[str(store.path(1))].startswith("checked; sha256 ")
    assert "key parameters: lacks S1" in lines[str(store.path(2))]
    assert lines[str(store.path(3))].startswith("refused: not a valid calibration record")
    assert str(store.path(4)) not in lines and SECRET not in cap.out + cap.err
    assert "2 version(s) refused" in cap.err
    assert store.path(1).read_bytes() == v1                    # the evidence untouched
    r = subprocess.run(["sha256sum", "-c", "legacy.sha256"], cwd=store.dir,
                       capture_output=True, text=True)         # an independent check
    assert r.returncode == 0 and r.stdout == "v0001.json: OK\n", r.stdout + r.stderr
    assert store.active().parameters == good["parameters"]     # the daemon can load it
    assert daqctl(["calib", "show", "1", "--state-dir", str(tmp_path)]) == 0
    capsys.readouterr()
    with pytest.raises(StoreError):
        store.get(2)

    doc = json.loads(v1)
    doc["parameters"]["d03"] = 1e6                             # edited after the migration
    store.path(1).write_text(json.dumps(doc, indent=1))
    assert "does not match the sha256 recorded" in _refused(lambda: store.get(1), store.path(1))
    sums = (store.dir / "legacy.sha256").read_bytes()
    assert daqctl(cmd) == 1
    assert "not recorded again" in capsys.readouterr().out
    assert (store.dir / "legacy.sha256").read_bytes() == sums


# -- versions belong to their store (issue 21) ----------------------------------------

def test_a_version_copied_from_another_store_is_refused_naming_it_and_import_brings_it_in(
        tmp_path, model, capsys, no_system_config):
    from conftest import run_daqctl as run
    ours, theirs = CalibrationStore(tmp_path / "ours"), CalibrationStore(tmp_path / "theirs")
    _write(ours, model, d03=100.7)
    _write(theirs, model, d03=80.0)
    _write(theirs, model, d03=119.3)                      # their v2: d03 +19.3 mm
    our_id, their_id = ours.identity()["store_id"], theirs.identity()["store_id"]
    assert our_id != their_id and ours.get(1).store_id == our_id
    assert json.loads(ours.path(1).read_text())["store_id"] == our_id   # in the hash
    shutil.copy(theirs.path(2), ours.path(2))             # a matching number: v2
    msg = _refused(lambda: ours.get(2), ours.path(2))
    assert (f"a version of another calibration store (store {their_id}, v2; this store is "
            f"{our_id}): refused (daqctl calib import FILE" in msg)
    with pytest.raises(StoreError, match="another calibration store"):
        ours.activate(2)
    code, out, err = run(capsys, "calib", "list", "--state-dir", ours.state_dir)
    assert code == 1 and "v2       refused: v0002.json: a version of another" in out.splitlines()[2]
    ours.path(2).unlink()
    code, out, err = run(capsys, "calib", "import", str(theirs.path(2)), "--state-dir",
                         ours.state_dir)
    assert code == 0, err
    assert out.startswith(f"imported {theirs.path(2)} as v2 (v2 of store {their_id}; "
                          "parent v1); not active")
    rec = ours.get(2)
    assert rec.store_id == our_id and rec.previous == 1 and ours.active_version() == 1
    assert rec.imported == {"store_id": their_id, "version": 2,
                            "sha256": theirs.get(2).sha256, "created": theirs.get(2).created,
                            "host": theirs.get(2).host, "user": theirs.get(2).user,
                            "file": str(theirs.path(2).resolve())}
    assert rec.parameters == theirs.get(2).parameters and rec.std == theirs.get(2).std
    assert ours.activate(2).version == 2
    code, out, _ = run(capsys, "calib", "show", "--state-dir", ours.state_dir)
    assert f"  imported: v2 of store {their_id} (sha256 {theirs.get(2).sha256[:12]}" in out
    with pytest.raises(StoreError, match="is a version of this store already"):
        ours.import_version(ours.path(1))
    doc = json.loads(theirs.path(1).read_text())
    doc["parameters"]["d03"] = 1e6                        # edited: never imported
    (tmp_path / "edited.json").write_text(json.dumps(doc))
    code, _, err = run(capsys, "calib", "import", str(tmp_path / "edited.json"),
                       "--state-dir", ours.state_dir)
    assert code == 1 and "does not match its sha256" in err and ours.versions() == [1, 2]


def _old_format(store: CalibrationStore, version: int) -> None:
    """``version`` as a shoulder-daq from before store identities wrote it."""
    from calib.store import content_sha256
    p = store.path(version)
    doc = json.loads(p.read_text())
    del doc["store_id"]
    doc["sha256"] = content_sha256(doc)
    p.write_text(json.dumps(doc, indent=2) + "\n")


def test_an_existing_store_gets_its_id_without_a_version_rewritten(tmp_path, model):
    store = CalibrationStore(tmp_path / "old")
    _write(store, model)
    _write(store, model, d03=101.0)
    for v in (1, 2):
        _old_format(store, v)
    (store.dir / "store-id").unlink()                     # an old store: no identity
    before = {v: store.path(v).read_bytes() for v in (1, 2)}
    fresh = CalibrationStore(store.state_dir)
    assert fresh.identity() is None and fresh.get(1).store_id == ""   # still valid
    third = _write(fresh, model, d03=102.0)               # the first write: the id is made
    ident = fresh.identity()
    assert third.store_id == ident["store_id"]
    assert ident["earlier_versions"] == {"v0001.json": fresh.get(1).sha256,
                                         "v0002.json": fresh.get(2).sha256}
    assert {v: store.path(v).read_bytes() for v in (1, 2)} == before   # bytes kept
    assert CalibrationStore(store.state_dir).get(1).to_dict() == json.loads(before[1])
    other = CalibrationStore(tmp_path / "other")          # an old version from elsewhere
    _write(other, model, d03=90.0)
    _old_format(other, 1)
    shutil.copy(other.path(1), store.path(4))
    doc = json.loads(store.path(4).read_text())
    doc["version"] = 4
    from calib.store import content_sha256
    doc["sha256"] = content_sha256(doc)
    store.path(4).write_text(json.dumps(doc))
    msg = _refused(lambda: CalibrationStore(store.state_dir).get(4), store.path(4))
    assert "a version without a store id that this store did not hold when it got its id" in msg


def test_the_list_cache_never_hides_an_edit_or_a_foreign_copy(tmp_path, model):
    """``calib list`` keeps verified summaries (10,000 versions in under a second, see
    docs/benchmarks.md): an edit made afterwards, even of the same size and with the
    mtime put back, is refused; a damaged cache is ignored, never believed."""
    store = CalibrationStore(tmp_path / "state")
    for d03 in (100.7, 100.8, 100.9):
        _write(store, model, d03=d03)
    first = store.summaries()
    assert [r.version for r in first.values()] == [1, 2, 3]
    assert first[2].parameters["d03"] == 100.8 and first[2].fit["method"] == "ml"
    cache = store.dir / "list.cache"
    assert cache.is_file()
    again = CalibrationStore(store.state_dir).summaries()
    assert {v: (r.parameters, r.std, r.created) for v, r in again.items()} == {
        v: ({n: r.parameters[n] for n in ("d01", "d02", "d03", "d04")},
            {n: r.std[n] for n in ("d01", "d02", "d03", "d04") if n in r.std}, r.created)
        for v, r in first.items()}
    p = store.path(2)
    st = p.stat()
    text = p.read_text()
    assert '"d03": 100.8,' in text
    p.write_text(text.replace('"d03": 100.8,', '"d03": 999.9,'))   # same size
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))               # mtime put back
    edited = CalibrationStore(store.state_dir).summaries()
    assert isinstance(edited[2], StoreError) and "does not match its sha256" in str(edited[2])
    p.write_text(text)
    body = cache.read_bytes()
    assert b"100.9" in body
    cache.write_bytes(body.replace(b"100.9", b"200.9"))                 # a damaged cache
    listed = CalibrationStore(store.state_dir).summaries()
    assert listed[3].parameters["d03"] == 100.9


def test_an_imported_version_brings_its_bench_gain_as_set_by_itself(tmp_path, model):
    """A bench gain another store's v2 carried from its v1 ("bench, v1" there) is, once
    imported, set by the imported version: this store's numbers never name theirs."""
    theirs, ours = CalibrationStore(tmp_path / "theirs"), CalibrationStore(tmp_path / "ours")
    bench = model.with_values({"S3": 3.731})
    v1 = _write(theirs, bench, bench_gains=["S3"])
    _write(theirs, bench, gains_from=v1)
    assert theirs.get(2).gain_label("S3") == "bench, v1"
    for d03 in (100.0, 100.1, 100.2):
        _write(ours, model, d03=d03)
    rec = ours.import_version(theirs.path(2))
    assert rec.version == 4 and rec.gain_label("S3") == "bench, v4"
    assert ours.get(4).gain_label("S3") == "bench, v4"
