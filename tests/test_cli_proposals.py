"""daqctl calib list / proposals / accept / reject / show / activate on the daemon's
proposals (issue 20), through daqctl's entry point in a temporary state directory, and
``calib accept`` telling a running daqd to reload."""

from __future__ import annotations

import json

import pytest
from conftest import run_daqctl as run
from support import write_proposal

from calib.store import CalibrationStore
from daq.harness import Daqd


@pytest.fixture
def store(tmp_path, model, no_system_config) -> CalibrationStore:
    """v1 active (a technician's), v2 a proposal for d02 superseded by v3, v4 one for S3."""
    s = CalibrationStore(tmp_path / "state")
    s.write(parameters=model.as_dict(), std={n: 0.01 for n in ("d01", "d02", "d03", "d04")},
            identified=["d01", "d02", "d03", "d04"], fit={"method": "ml"},
            session_id="20261222T010101Z")
    write_proposal(s, "d02", 97.55, session_id="auto-20261222-020000-d02")
    write_proposal(s, "d02", 97.60, session_id="auto-20261222-023323-d02")
    write_proposal(s, "S3", session_id="auto-20261222-030000-S3")
    return s


def _calib(capsys, store, *args):
    return run(capsys, "calib", *args, "--state-dir", store.state_dir)


def _refused(capsys, store, *args) -> str:
    code, out, err = _calib(capsys, store, *args)
    assert code == 1 and out == "" and err.count("\n") == 1, (code, out, err)
    assert err.startswith("daqctl: ")
    return err.strip()


def test_list_shows_each_status_and_json_has_it_for_every_version(store, capsys):
    code, out, _ = _calib(capsys, store, "list")
    lines = out.splitlines()             # in 80 columns: the source and offsets below
    assert code == 0 and lines[0].split()[:3] == ["VERSION", "STATUS", "CREATED"]
    assert lines[1].split() == ["SOURCE", "OFFSETS", "CHANGED"] and len(lines) == 10
    firsts, seconds = lines[2::2], lines[3::2]
    assert firsts[0].startswith("* v1 ") and [ln[1:].split()[:2] for ln in firsts] == [
        ["v1", "active"], ["v2", "superseded"], ["v3", "proposed"], ["v4", "proposed"]]
    assert seconds[2].split() == ["auto-20261222-023323-d02", "d02", "+0.600"]
    assert seconds[0].split() == ["20261222T010101Z", "(first)"]
    code, out, _ = _calib(capsys, store, "list", "--json")
    doc = json.loads(out)
    assert [(r["version"], r["status"], r["active"]) for r in doc["versions"]] == [
        (1, "active", True), (2, "superseded", False), (3, "proposed", False),
        (4, "proposed", False)]


def test_proposals_lists_the_open_ones_with_their_evidence(store, capsys):
    code, out, _ = _calib(capsys, store, "proposals", "--json")
    doc = json.loads(out)
    assert code == 0 and doc["active"] == 1
    assert [p["version"] for p in doc["proposals"]] == [3, 4]
    p = doc["proposals"][0]
    assert p["parameters"] == {"d02": 97.60} and p["std"] == {"d02": 0.02}
    assert p["session_id"] == "auto-20261222-023323-d02" and p["samples_used"] == 412
    assert p["evidence"]["change"] == pytest.approx(0.6) and p["evidence"]["z"] > 3
    assert p["verdict"]["suspect_lvdt"] == 2 and p["mode"] == "propose"
    assert p["message"] == ("v3 proposed: d02 +0.60 +- 0.02 mm since v1 (LVDT 2 slipped?); "
                            "accept with daqctl calib accept 3")
    code, out, _ = _calib(capsys, store, "proposals")
    blocks = out.split("\n\n")
    assert code == 0 and len(blocks) == 2
    first = blocks[0].splitlines()
    assert first[0].startswith("v3, created ") and first[0].endswith(", parent v1 (active)")
    assert first[1] == "  from session auto-20261222-023323-d02, 412 rows fitted"
    assert max(map(len, out.splitlines())) < 80                # folded, not cut
    assert " ".join(ln.strip() for ln in first[5:7]) == f"message: {p['message']}"
    assert "  moved: d02 97.0000 -> 97.6000 mm: +0.6000 +- 0.0200 mm, z +26.8, 412 poses" \
        in first
    assert "  drift watch: suspect LVDT 2 (offset), z 8.10, estimate +0.600 mm, under v1" \
        in first
    assert ("  reproduce: daqctl recalibrate --from auto-20261222-023323-d02 --params d02"
            in first)
    assert first[-1] == "  reject: daqctl calib reject 3 --reason TEXT"
    assert "S3 3.7500 -> 3.7725 mm/V" in blocks[1]


def test_accept_makes_it_active_and_reject_marks_it(store, capsys):
    code, out, _ = _calib(capsys, store, "reject", "v4", "--reason", "gain checked on the bench")
    assert code == 0 and out == (f"v4 rejected (gain checked on the bench), recorded in "
                                 f"{store.dir / 'proposals'}; the active calibration stays v1\n")
    code, out, _ = _calib(capsys, store, "accept", "3")
    assert code == 0 and out.startswith("active calibration: v3 (was v1); proposal accepted")
    assert store.active_version() == 3
    code, out, _ = _calib(capsys, store, "list", "--json")
    assert [r["status"] for r in json.loads(out)["versions"]] == [
        "inactive", "superseded", "active", "rejected"]
    code, out, _ = _calib(capsys, store, "proposals")
    assert code == 0 and out == f"no open proposals in {store.dir}\n"
    code, out, _ = _calib(capsys, store, "show", "4")
    lines = out.splitlines()
    assert lines[0].startswith("calibration v4 (rejected), created ")
    assert "  auto: a proposal of daqd (mode propose), status rejected" in lines
    rejected = [ln for ln in lines if ln.startswith("  rejected by ")]
    assert len(rejected) == 1 and rejected[0].endswith(": gain checked on the bench")
    code, out, _ = _calib(capsys, store, "show", "3")
    assert "  auto: a proposal of daqd (mode propose), status active" in out
    assert [ln for ln in out.splitlines() if ln.startswith("  accepted by ")]
    code, out, _ = _calib(capsys, store, "rollback")
    code, out, _ = _calib(capsys, store, "show", "3")
    assert out.startswith("calibration v3 (inactive)")


def test_what_cannot_be_accepted_or_rejected_says_so_in_one_line(store, capsys):
    err = _refused(capsys, store, "accept", "1")
    assert err.endswith("v1 is the active calibration already: nothing to accept")
    err = _refused(capsys, store, "accept", "2")
    assert err.endswith("v2 is not an open proposal (superseded by v3, a newer proposal for "
                        "d02): daqctl calib activate 2 if you mean it")
    err = _refused(capsys, store, "reject", "1")
    assert "v1 is the active calibration: it cannot be rejected" in err
    err = _refused(capsys, store, "accept", "7")
    assert err.endswith("no calibration version 7 (versions: 1, 2, 3, 4)")
    _calib(capsys, store, "reject", "3")
    err = _refused(capsys, store, "accept", "3")
    assert "v3 is not an open proposal (rejected by " in err
    assert err.endswith("daqctl calib activate 3 if you mean it")
    err = _refused(capsys, store, "reject", "3")
    assert err.endswith("nothing to reject")
    with pytest.raises(SystemExit) as e:                       # a usage error
        _calib(capsys, store, "accept", "x")
    assert e.value.code == 2 and "expected a version such as 2 or v2" in capsys.readouterr().err


def test_activate_of_a_proposal_records_the_acceptance(store, capsys):
    code, out, _ = _calib(capsys, store, "activate", "4")
    assert code == 0 and out == (f"active calibration: v4 (was v1); proposal accepted, "
                                 f"recorded in {store.dir / 'proposals'}\n")
    assert store.decisions()[4]["decision"] == "accepted"
    code, out, _ = _calib(capsys, store, "activate", "2")      # superseded: on purpose
    assert code == 0 and out == "active calibration: v2 (was v4)\n"
    assert 2 not in store.decisions()


def test_a_damaged_decisions_file_is_named(store, capsys):
    _calib(capsys, store, "reject", "4", "--reason", "no")
    p = store.dir / "proposals"
    p.write_text(p.read_text().replace('"no"', '"yes"'))
    for args in (("list",), ("proposals",), ("accept", "3"), ("show", "3")):
        err = _refused(capsys, store, *args)
        assert err.startswith(f"daqctl: {p}: content does not match its sha256"), args
    code, out, _ = _calib(capsys, store, "show", "1")          # an ordinary version
    assert code == 0 and out.startswith("calibration v1 (active)")


@pytest.mark.slow
def test_accept_tells_the_running_daemon_to_reload(tmp_path, model):
    d = Daqd(tmp_path, driver='name = "sim"\nseed = 5\nrate_hz = 200')
    store = CalibrationStore(d.state)
    store.write(parameters=model.as_dict(), std={"d02": 0.01}, identified=["d02"])
    write_proposal(store)
    with d.start():
        assert d.call("status")["calibration"]["version"] == 1
        r = d.ctl("calib", "proposals")
        assert r.stdout.startswith("v2, created ")
        r = d.ctl("calib", "accept", "2")
        assert "proposal accepted" in r.stdout
        assert "the running daemon was told to reload: v2 " in r.stdout, r.stdout + r.stderr
        assert d.call("status")["calibration"]["version"] == 2
        r = d.ctl("calib", "list", "--json")
        assert [v["status"] for v in json.loads(r.stdout)["versions"]] == ["inactive", "active"]
