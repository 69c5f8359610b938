"""Proposals in the calibration store (issue 20): versions the daemon wrote with an
``auto`` key, not active, and what becomes of them: open, superseded by a newer one on
the same set or by another active version, accepted, rejected, rolled back; the
decisions file checked like every other file of the store."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import stat

import pytest
from support import write_proposal

from calib.store import STATUSES, CalibrationStore, StoreError, content_sha256


def _v1(store: CalibrationStore, model):
    """An ordinary first version, active (what the technician's minute made)."""
    return store.write(parameters=model.as_dict(), std={n: 0.01 for n in
                                                         ("d01", "d02", "d03", "d04")},
                       identified=["d01", "d02", "d03", "d04"], fit={"method": "ml"},
                       model_source=model.source, session_id="20261222T010101Z")


def test_a_proposal_is_a_version_with_its_provenance_not_active_and_open(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _v1(store, model)
    rec = write_proposal(store, session_id="auto-20261222-023323-d02")
    assert store.active_version() == 1 and rec.previous == 1
    assert store.statuses() == {1: "active", 2: "proposed"} and store.status(2) == "proposed"
    assert [r.version for r in store.proposals()] == [2]
    doc = json.loads(store.path(2).read_text())
    assert doc["auto"]["source"] == "auto" and doc["auto"]["mode"] == "propose"
    assert doc["sha256"] == content_sha256(doc)               # the key is hashed
    # the message names the number it was written under, which only write() knows
    assert doc["auto"]["message"].startswith("v2 proposed: d02 +0.60 +- 0.02 mm since v1")
    assert doc["auto"]["message"].endswith("accept with daqctl calib accept 2")
    ev = doc["auto"]["evidence"]
    assert (ev["param"], ev["lvdt"], ev["effect"]) == ("d02", 2, "offset")
    assert ev["value"] - ev["active"] == pytest.approx(0.6)
    assert doc["auto"]["verdict"]["suspect_lvdt"] == 2
    assert store.get(2) == rec and rec.session_id == "auto-20261222-023323-d02"
    assert not (store.dir / "proposals").exists()           # nothing decided yet


def test_an_auto_version_is_never_written_active(tmp_path, model):
    store = CalibrationStore(tmp_path)
    with pytest.raises(ValueError, match="accept"):
        store.write(parameters=model.as_dict(), std={}, identified=[],
                    auto={"source": "auto"})
    assert store.versions() == []


def test_versions_without_auto_keep_their_bytes_and_hash(tmp_path, model):
    """Every version written before the key (and every ordinary one) has no ``auto``: it
    reads back to the same JSON, so its hash holds, and nothing done to proposals
    rewrites it."""
    store = CalibrationStore(tmp_path)
    v1 = _v1(store, model)
    before = store.path(1).read_bytes()
    doc = json.loads(before)
    assert "auto" not in doc and v1.auto is None
    assert store.get(1).to_dict() == doc and content_sha256(doc) == doc["sha256"]
    write_proposal(store)
    store.accept(2)
    store.rollback()
    write_proposal(store)
    store.reject(3, "no")
    assert store.path(1).read_bytes() == before and store.get(1) == v1


def test_auto_is_checked_when_read(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _v1(store, model)
    write_proposal(store)
    doc = json.loads(store.path(2).read_text())
    for bad in ({"source": "manual"}, ["auto"], {"source": "auto", "message": 7},
                {"source": "auto", "evidence": "big"}):
        d = dict(doc, auto=bad)
        d["sha256"] = content_sha256(d)
        store.path(2).write_text(json.dumps(d))
        with pytest.raises(StoreError, match=rf"^{store.path(2)}: key auto: expected"):
            store.get(2)


def test_a_newer_proposal_on_the_same_set_supersedes_the_older_for_good(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _v1(store, model)
    write_proposal(store, "d02", 97.55)
    write_proposal(store, "d02", 97.60)
    write_proposal(store, "S3")                                  # another set: its own
    assert store.statuses() == {1: "active", 2: "superseded", 3: "proposed", 4: "proposed"}
    assert [r.version for r in store.proposals()] == [3, 4]
    with pytest.raises(StoreError, match=r"v2 is not an open proposal \(superseded by v3, a "
                       r"newer proposal for d02\): daqctl calib activate 2 if you mean it"):
        store.accept(2)
    # rejecting the newer one does not bring the older back: it measured the same, sooner
    store.reject(3, "mount checked, nothing moved")
    assert store.statuses() == {1: "active", 2: "superseded", 3: "rejected", 4: "proposed"}
    assert set(store.statuses().values()) <= set(STATUSES)


def test_a_proposal_whose_parent_is_no_longer_active_is_superseded(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _v1(store, model)
    write_proposal(store)
    store.write(parameters=model.with_values({"d02": 97.58}).as_dict(), std={"d02": 0.01},
                identified=["d02"])                    # a technician's recalibration, v3
    assert store.statuses() == {1: "inactive", 2: "superseded", 3: "active"}
    assert store.proposals() == []
    with pytest.raises(StoreError, match=r"v2 is not an open proposal \(superseded: proposed "
                       r"against v1, and v3 is active now\): daqctl calib activate 2 if you "
                       "mean it"):
        store.accept(2)
    with pytest.raises(StoreError, match="v2 is not an open proposal .*nothing to reject"):
        store.reject(2)
    store.activate(1)                                  # back under its parent: open again
    assert store.status(2) == "proposed"


def test_reject_records_who_when_why_and_refuses_what_is_not_open(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _v1(store, model)
    write_proposal(store)
    assert store.reject(2, "  the mount was\nre-shimmed  ", by="alice").version == 2
    d = store.decisions()[2]
    assert (d["decision"], d["by"], d["reason"]) == ("rejected", "alice",
                                                     "the mount was re-shimmed")
    assert d["at"].endswith("Z") and store.active_version() == 1
    assert store.status(2) == "rejected" and store.proposals() == []
    with pytest.raises(StoreError, match=r"v2 is not an open proposal \(rejected by alice at "
                       r".*Z: the mount was re-shimmed\): daqctl calib activate 2 if you mean"):
        store.accept(2)
    with pytest.raises(StoreError, match="v2 is not an open proposal .*: nothing to reject"):
        store.reject(2)
    with pytest.raises(StoreError, match="v1 is the active calibration: it cannot be rejected"):
        store.reject(1)
    with pytest.raises(StoreError, match=r"v1 is the active calibration already"):
        store.accept(1)
    with pytest.raises(StoreError, match=r"no calibration version 9 \(versions: 1, 2\)"):
        store.accept(9)
    with pytest.raises(StoreError, match=r"no calibration version 9"):
        store.reject(9)
    write_proposal(store, "d03")
    with pytest.raises(StoreError, match="more than a decision keeps"):
        store.reject(3, "x" * 1001)
    assert store.status(3) == "proposed"
    # a rejected proposal can still be activated on purpose: it is then active
    store.activate(2)
    assert store.status(2) == "active" and store.decisions()[2]["decision"] == "rejected"


def test_an_ordinary_version_is_not_accepted(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _v1(store, model)
    store.write(parameters=model.as_dict(), std={}, identified=[], activate=False)
    with pytest.raises(StoreError, match=r"v2 is not an open proposal \(inactive: an ordinary "
                       r"version, not a proposal\): daqctl calib activate 2 if you mean it"):
        store.accept(2)


def test_accepted_then_rolled_back_is_inactive(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _v1(store, model)
    write_proposal(store)
    rec = store.accept(2, by="daqd (auto)")
    assert rec.version == 2 and store.active_version() == 2
    d = store.decisions()[2]
    assert (d["decision"], d["by"]) == ("accepted", "daqd (auto)") and "reason" not in d
    assert store.statuses() == {1: "inactive", 2: "active"}
    store.rollback()
    assert store.statuses() == {1: "active", 2: "inactive"} and store.proposals() == []
    with pytest.raises(StoreError, match=r"v2 is not an open proposal \(inactive: accepted by "
                       r"daqd \(auto\) at .*, no longer active \(rolled back\)\)"):
        store.accept(2)


def test_activating_an_open_proposal_is_accepting_it(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _v1(store, model)
    write_proposal(store)
    store.activate(2)
    assert store.decisions()[2]["decision"] == "accepted" and store.status(2) == "active"
    store.rollback()
    assert store.status(2) == "inactive"


def test_the_decision_is_taken_back_when_the_pointer_cannot_be_written(tmp_path, model,
                                                                      monkeypatch):
    store = CalibrationStore(tmp_path)
    _v1(store, model)
    write_proposal(store)

    def full(version):
        raise StoreError(f"{store.dir / 'active'}: cannot write: No space left on device")
    monkeypatch.setattr(store, "_point", full)
    with pytest.raises(StoreError, match="No space left"):
        store.accept(2)
    assert store.decisions() == {} and store.status(2) == "proposed"


def test_a_damaged_or_foreign_decisions_file_is_refused_naming_it(tmp_path, model):
    store = CalibrationStore(tmp_path / "a")
    _v1(store, model)
    write_proposal(store)
    write_proposal(store, "d03")
    store.reject(2, "first reason")
    p = store.dir / "proposals"
    good = p.read_bytes()
    assert json.loads(good)["sha256"] == content_sha256(json.loads(good))

    def refused(match: str) -> None:
        for call in (store.statuses, store.proposals, lambda: store.accept(3),
                     lambda: store.reject(3), lambda: store.status(3)):
            with pytest.raises(StoreError, match=rf"^{p}: {match}") as e:
                call()
            assert "\n" not in str(e.value) and "first reason" not in str(e.value)
        assert store.active_version() == 1
        # an ordinary version's standing needs no decision
        assert store.status(1) == "active"

    p.write_bytes(good.replace(b"first reason", b"other reason"))
    refused("content does not match its sha256")
    p.write_bytes(good[:40])
    refused("not valid JSON")
    p.write_bytes(b"[" * 100 + b"]" * 100)
    refused("JSON nested deeper")
    doc = json.loads(good)
    doc["decisions"]["2"]["decision"] = "maybe"
    doc["sha256"] = content_sha256(doc)
    p.write_text(json.dumps(doc))
    refused("not a decisions file")
    other = CalibrationStore(tmp_path / "b")              # another robot's, copied in
    _v1(other, model)
    write_proposal(other)
    other.reject(2)
    p.write_bytes((other.dir / "proposals").read_bytes())
    refused(r"the decisions of another calibration store")
    p.unlink()
    os.symlink(other.dir / "proposals", p)
    refused("is a symbolic link")
    p.unlink()
    p.write_bytes(good)
    assert store.statuses() == {1: "active", 2: "rejected", 3: "proposed"}


@pytest.mark.parametrize("mask, mode", [(0o027, 0o640), (0o077, 0o600)])
def test_the_decisions_file_follows_the_umask_as_the_versions(tmp_path, model, mask, mode):
    old = os.umask(mask)
    try:
        store = CalibrationStore(tmp_path)
        _v1(store, model)
        write_proposal(store)
        store.reject(2)
    finally:
        os.umask(old)
    for name in ("v0002.json", "proposals"):
        assert stat.S_IMODE((store.dir / name).stat().st_mode) == mode, name
    assert not [n for n in os.listdir(store.dir) if n.endswith(".tmp")]


def test_the_list_cache_carries_what_the_statuses_need(tmp_path, model, monkeypatch):
    store = CalibrationStore(tmp_path)
    _v1(store, model)
    write_proposal(store)
    write_proposal(store)
    want = store.statuses()                            # verifies and caches
    assert want == {1: "active", 2: "superseded", 3: "proposed"}
    again = CalibrationStore(tmp_path)

    def unread(version):
        raise AssertionError(f"v{version} read again: the cache should have it")
    monkeypatch.setattr(again, "get", unread)
    assert again.statuses() == want


def test_an_imported_proposal_is_no_proposal_here(tmp_path, model):
    theirs, ours = CalibrationStore(tmp_path / "theirs"), CalibrationStore(tmp_path / "ours")
    _v1(theirs, model)
    write_proposal(theirs)
    _v1(ours, model)
    rec = ours.import_version(theirs.path(2))
    assert rec.auto is None and rec.imported["auto"]["source"] == "auto"
    assert ours.statuses() == {1: "active", 2: "inactive"}


def _reject_one(args):
    state_dir, version = args
    CalibrationStore(state_dir).reject(version, f"reason {version}")
    return version


def test_concurrent_decisions_are_all_kept(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _v1(store, model)
    for param in ("d01", "d02", "d03", "d04", "S1", "S2", "S3", "S4"):
        write_proposal(store, param)
    with mp.get_context("fork").Pool(4) as pool:
        done = pool.map(_reject_one, [(str(tmp_path), v) for v in range(2, 10)])
    assert sorted(done) == list(range(2, 10))
    assert {v: d["reason"] for v, d in store.decisions().items()} == {
        v: f"reason {v}" for v in range(2, 10)}


def test_any_auto_or_decisions_json_is_read_or_refused_naming_the_file(tmp_path, model):
    """A crafted ``auto`` (its version's hash recomputed) or decisions file: a record the
    commands can print, or a one-line StoreError naming the file; never a TypeError."""
    from hypothesis import HealthCheck, example, given, settings
    from hypothesis import strategies as st

    from daq.cli.commands.proposals import auto_lines

    store = CalibrationStore(tmp_path)
    _v1(store, model)
    write_proposal(store)
    store.reject(2, "r")
    good = json.loads(store.path(2).read_text())
    decisions = json.loads((store.dir / "proposals").read_text())
    scalars = st.one_of(st.none(), st.booleans(), st.integers(),
                        st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=5))
    values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3)
                          | st.dictionaries(st.text(max_size=6), inner, max_size=3),
                          max_leaves=8)
    inner_keys = st.sampled_from(["param", "value", "z", "change", "std", "unit", "poses",
                                  "recalibrate_args", "suspect_lvdt", "status", "effect",
                                  "estimate_mm", "calibration"])
    inner = st.one_of(st.dictionaries(inner_keys, values), st.lists(values, min_size=1),
                      values)
    autos = st.fixed_dictionaries({"source": st.just("auto")}, optional={
        "mode": st.one_of(st.text(max_size=8), values), "message": st.one_of(
            st.text(max_size=20), values), "verdict": inner, "evidence": inner, "x": values})

    def reseal(path, doc):
        doc = dict(doc)
        doc["sha256"] = content_sha256(doc)
        path.write_text(json.dumps(doc))

    @settings(max_examples=150, deadline=None,
              suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(auto=st.one_of(autos, values), entry=st.one_of(
        values, st.dictionaries(st.sampled_from(["decision", "at", "by", "reason"]),
                                st.one_of(scalars, st.sampled_from(["rejected", "accepted"])))))
    @example(auto={"source": "auto", "evidence": [1]}, entry={"decision": "rejected", "at": "",
                                                             "by": "", "reason": 5})
    @example(auto={"source": "other"}, entry={"decision": "accepted", "at": 1, "by": ""})
    def check(auto, entry):
        reseal(store.dir / "proposals", decisions)
        reseal(store.path(2), dict(good, auto=auto))
        try:
            auto_lines(store.get(2), store.status(2), store.decisions().get(2))
        except StoreError as exc:
            assert str(exc).startswith(f"{store.path(2)}: ") and "\n" not in str(exc)
        reseal(store.path(2), good)
        reseal(store.dir / "proposals", dict(decisions, decisions={"2": entry}))
        try:
            auto_lines(store.get(2), store.status(2), store.decisions().get(2))
        except StoreError as exc:
            assert str(exc).startswith(f"{store.dir / 'proposals'}: ") and "\n" not in str(exc)

    check()
