"""daqd never stops acquiring because of a calibration (issue 11): with a missing,
refused or foreign active calibration it starts, records raw counts, and says in
``status`` and the journal which calibration is in force and why; a refused reload
keeps the previous good one."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
from daq.harness import Daqd
from support import messages

from calib.model import default_model
from calib.store import CalibrationStore

SECRET = "root:x:0:0:a-foreign-first-line:/root:/bin/bash"


def _version(store: CalibrationStore, d03: float = 100.7):
    model = default_model()
    return store.write(parameters=model.with_values({"d03": d03}).as_dict(), std={"d03": 0.02},
                       identified=["d03"], fit={"method": "ml", "status": "converged"})


def _edit(store: CalibrationStore, version: int) -> None:
    p = store.path(version)
    doc = json.loads(p.read_text())
    doc["parameters"]["d03"] = 1e6                    # by hand, hash left as it was
    p.write_text(json.dumps(doc))


def _symlink_foreign(store: CalibrationStore, version: int) -> None:
    foreign = store.state_dir.parent / "passwd"
    foreign.write_text(SECRET + "\n")
    p = store.dir / "active"
    p.unlink()
    os.symlink(foreign, p)


def _missing(store: CalibrationStore, version: int) -> None:
    (store.dir / "active").write_text("v0009.json\n")


def _not_a_file(store: CalibrationStore, version: int) -> None:
    p = store.path(version)
    p.unlink()
    p.mkdir()                                          # unreadable as a file


def _other_robots(store: CalibrationStore, version: int) -> None:
    """Another robot's version with a number that fits, copied over this one."""
    other = CalibrationStore(store.state_dir.parent / "other-robot")
    for _ in range(version):
        _version(other, d03=119.3)
    store.path(version).write_bytes(other.path(version).read_bytes())


@pytest.mark.parametrize("damage, needle", [
    (_edit, "does not match its sha256"), (_symlink_foreign, "symbolic link"),
    (_missing, "no calibration version 9"), (_not_a_file, "not a regular file"),
    (_other_robots, "a version of another calibration store")])
def test_a_refused_active_calibration_does_not_stop_acquisition(tmp_path, damage, needle):
    store = CalibrationStore(tmp_path / "state")
    _version(store)
    damage(store, 1)
    daqd = Daqd(tmp_path)
    try:
        daqd.start()                                   # it starts and samples flow
        st = daqd.call("status")
        cal = st["calibration"]
        assert cal["version"] is None and cal["label"].startswith("none")
        assert needle in cal["problem"] and SECRET not in json.dumps(st)
        human = daqd.ctl("status").stdout
        assert "calibration  none" in human and needle in human
        rec = json.loads(daqd.ctl("record", "start", "--duration", "1", "--json").stdout)
        daqd.wait_idle(20)
        raw = messages(Path(rec["path"]))["/lvdt/raw"]
        assert len(raw) >= 15 and all(len(m["counts"]) == 4 for _, m in raw)
        assert daqd.stop() == 0
    finally:
        daqd.close()
    log = daqd.log.read_text()
    assert needle in log and "no calibration in force" in log and SECRET not in log
    assert "Traceback" not in log


def test_a_refused_reload_keeps_the_previous_good_one(tmp_path):
    store = CalibrationStore(tmp_path / "state")
    _version(store)
    daqd = Daqd(tmp_path)
    try:
        daqd.start()
        assert daqd.call("status")["calibration"] == {
            "version": 1, "label": "v1", "source": str(store.path(1)), "problem": None}
        rec = json.loads(daqd.ctl("record", "start", "--json").stdout)
        _version(store, 101.0)
        _edit(store, 2)
        r = daqd.ctl("reload", check=False)
        assert r.returncode == 1 and "does not match its sha256" in r.stderr
        assert "v1 stays in force" in r.stderr
        cal = daqd.call("status")["calibration"]
        assert cal["version"] == 1 and "v1 stays in force" in cal["problem"]
        # the technician rolls back: the problem is gone
        r = daqd.ctl("calib", "activate", "v1")
        assert "the running daemon was told to reload: v1 in force" in r.stdout
        assert daqd.call("status")["calibration"]["problem"] is None
        time.sleep(0.3)
        daqd.ctl("record", "stop")
        logged = [m["message"] for _, m in messages(Path(rec["path"]))
                  ["/daq/log"]]
        assert any("cannot load the active calibration" in m and "v0002.json" in m
                   for m in logged), logged
    finally:
        daqd.close()


def _nested(store: CalibrationStore, version: int) -> None:
    store.path(version).write_bytes(b"[" * 200_000 + b"]" * 200_000)


def _long_int(store: CalibrationStore, version: int) -> None:
    store.path(version).write_text('{"version": ' + "7" * 100_000 + "}")


@pytest.mark.parametrize("damage, needle", [
    (_nested, "JSON nested deeper than a version can be (32 levels): refused"),
    (_long_int, "a number of 100000 characters (at most 64 in a version)")])
def test_an_unparsable_active_version_with_retention_on_stops_nothing(tmp_path, damage, needle):
    """The active version replaced by 200,000 nested brackets (or a 100,000-digit
    number) and a FIFO named calibrations/zz.json, retention on: daqd starts and
    records, ``status`` says why no calibration is in force, retention says what it
    could not read and blocks on nothing, ``calib list/show/diff`` print one line, no
    traceback."""
    store = CalibrationStore(tmp_path / "state")
    _version(store)
    _version(store, 100.9)                              # v2, active
    damage(store, 2)
    os.mkfifo(store.dir / "zz.json")
    daqd = Daqd(tmp_path, extra="\n[session]\nkeep_days = 30\n")
    try:
        daqd.start()
        cal = daqd.call("status")["calibration"]
        assert cal["version"] is None and needle in cal["problem"]
        assert str(store.path(2)) in cal["problem"]
        assert needle in daqd.ctl("status").stdout
        rec = json.loads(daqd.ctl("record", "start", "--duration", "1", "--json").stdout)
        daqd.wait_idle(20)
        raw = messages(Path(rec["path"]))["/lvdt/raw"]
        assert len(raw) >= 15
        t0 = time.monotonic()
        daqd.call("status")                              # retention is off its path
        assert time.monotonic() - t0 < 2
        ls = daqd.ctl("calib", "list", check=False)
        assert ls.returncode == 1 and "Traceback" not in ls.stdout + ls.stderr
        rows = ls.stdout.splitlines()                    # v2's message folded, the last
        at = next(i for i, r in enumerate(rows) if r.startswith("* v2 "))
        assert "refused: " in rows[at] and needle in " ".join(" ".join(rows[at:]).split())
        assert any(r.startswith("  v1 ") and "refused" not in r for r in rows), ls.stdout
        for args in (("calib", "show", "2"), ("calib", "diff", "1", "2"), ("calib", "show")):
            r = daqd.ctl(*args, check=False)
            assert r.returncode != 0 and "Traceback" not in r.stderr, args
            assert len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, args
        assert daqd.stop() == 0
    finally:
        daqd.close()
    log = daqd.log.read_text()
    assert "Traceback" not in log and "no calibration in force" in log
    assert f"retention: {store.dir / 'zz.json'} is not a regular file" in log
    assert f"retention: {store.path(2)}: " in log and "keeping every session" in log
