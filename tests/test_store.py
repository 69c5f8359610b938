"""The calibration store: immutable versions, an atomic active pointer, named read errors."""

from __future__ import annotations

import json
import multiprocessing as mp
import os

import pytest

from calib.model import PARAMETER_NAMES
from calib.store import (CalibrationRecord, CalibrationStore, StoreError, content_sha256,
                         parse_version, row_ranges, rows_from_ranges)


def _write(store: CalibrationStore, model, d03: float = 100.7, **kw):
    params = model.with_values({"d03": d03}).as_dict()
    return store.write(parameters=params, std={"d01": 0.01, "d03": 0.02},
                       identified=["d01", "d02", "d03", "d04"],
                       fit={"method": "ml", "poses_used": 100, "status": "converged"},
                       model_source=model.source, data_source="/data/s.mcap", **kw)


def test_versions_count_up_and_the_active_pointer_follows(tmp_path, model):
    store = CalibrationStore(tmp_path)
    assert store.versions() == [] and store.active() is None and store.active_version() is None
    r1 = _write(store, model, 100.7, notes=["bench gains given with --gains: S3 = 3.731 mm/V"])
    r2 = _write(store, model, 100.9)
    assert (r1.version, r2.version) == (1, 2)
    assert (r1.previous, r2.previous) == (None, 1)
    assert store.versions() == [1, 2] and store.active_version() == 2
    assert store.active() == r2 == store.get(2)
    assert (tmp_path / "calibrations" / "active").read_text() == "v0002.json\n"
    assert r1.notes == ("bench gains given with --gains: S3 = 3.731 mm/V",)
    assert r1.created.endswith("Z") and "T" in r1.created
    # nothing but versions, the pointer and the store's id on disk: no temporary files
    assert sorted(os.listdir(store.dir)) == ["active", "store-id", "v0001.json", "v0002.json"]


def test_versions_are_never_rewritten_and_rollback_is_a_pointer(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _write(store, model, 100.7)
    before = store.path(1).read_bytes()
    _write(store, model, 101.0)
    assert store.path(1).read_bytes() == before
    assert store.activate(1).version == 1
    assert store.active_version() == 1
    r3 = _write(store, model, 99.0)
    assert r3.version == 3 and r3.previous == 1          # previous = what was active


def test_json_has_the_spec_shape(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _write(store, model)
    doc = json.loads(store.path(1).read_text())
    assert doc["version"] == 1
    assert list(doc["parameters"]) == list(PARAMETER_NAMES)      # all, gains included
    assert doc["parameters"]["d03"] == 100.7 and doc["parameters"]["S1"] == 3.75
    assert set(doc["std"]) <= set(doc["identified"])
    assert doc["identified"] == ["d01", "d02", "d03", "d04"]
    assert doc["fit"]["method"] == "ml"
    assert CalibrationRecord.from_dict(doc).to_dict() == doc


def test_to_model_applies_every_parameter(tmp_path, model):
    store = CalibrationStore(tmp_path)
    rec = store.write(parameters=model.with_values({"d03": 100.7, "A2x": -29.5}).as_dict(),
                      std={}, identified=["d03", "A2x"])
    m = rec.to_model(model)
    assert m.values["d03"] == 100.7 and m.values["A2x"] == -29.5
    assert m.values["A3x"] == model.with_values({"A2x": -29.5}).values["A3x"] == 29.5


def _reseal(path, doc) -> None:
    """Write ``doc`` as a version file with a matching content hash (a crafted file)."""
    doc = dict(doc)
    doc["sha256"] = content_sha256(doc)
    path.write_text(json.dumps(doc))


def test_read_errors_name_the_file(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _write(store, model)
    with pytest.raises(StoreError, match=r"v0007\.json: no calibration version 7 \(versions: 1\)"):
        store.get(7)

    p = store.path(1)
    p.write_text("{broken")
    with pytest.raises(StoreError, match=rf"^{p}: not valid JSON"):
        store.get(1)
    _write(store, model)
    doc = json.loads(store.path(2).read_text())
    _reseal(store.path(2), dict(doc, version=5))
    with pytest.raises(StoreError, match="key version: file says 5, its name says 2"):
        store.get(2)
    _reseal(store.path(2), dict(doc, parameters=dict(doc["parameters"], d99=1.0)))
    with pytest.raises(StoreError, match="key parameters: unknown parameter 'd99'"):
        store.get(2)
    _reseal(store.path(2), dict(doc, parameters=dict(doc["parameters"], d01="97")))
    with pytest.raises(StoreError, match=r"key parameters: d01 = '97' is not a finite number"):
        store.get(2)
    _reseal(store.path(2), dict(doc, identified=["d01", "k9"]))
    with pytest.raises(StoreError, match="key identified: 'k9' is not in parameters"):
        store.get(2)

    (store.dir / "active").write_text("garbage")
    with pytest.raises(StoreError, match=r"active: does not name a version file"):
        store.active()


def test_a_pointer_to_a_missing_version(tmp_path, model):
    store = CalibrationStore(tmp_path)
    _write(store, model)
    with pytest.raises(StoreError, match="no calibration version 3"):
        store.activate(3)
    assert store.active_version() == 1


def test_write_into_an_unwritable_place(tmp_path, model):
    blocker = tmp_path / "state"
    blocker.write_text("a file where the state directory should be")
    with pytest.raises(StoreError, match="cannot create"):
        _write(CalibrationStore(blocker), model)


def test_a_stale_temporary_file_is_not_a_version(tmp_path, model):
    store = CalibrationStore(tmp_path)
    store.dir.mkdir(parents=True)
    (store.dir / ".tmp-abc.json").write_text("{}")
    (store.dir / "v12.json").write_text("{}")            # not the vNNNN pattern
    assert store.versions() == []
    assert _write(store, model).version == 1


def _worker(args):
    state_dir, n = args
    from calib.model import default_model
    store = CalibrationStore(state_dir)
    return [_write(store, default_model(), 100.0 + i / 100).version for i in range(n)]


def test_concurrent_writers_never_share_a_version(tmp_path):
    ctx = mp.get_context("fork")
    with ctx.Pool(4) as pool:
        got = pool.map(_worker, [(str(tmp_path), 6)] * 4)
    versions = sorted(v for vs in got for v in vs)
    assert versions == list(range(1, 25))
    store = CalibrationStore(tmp_path)
    assert store.versions() == versions
    for v in versions:
        assert store.get(v).version == v                  # each file whole and its own
    assert store.active_version() in versions
    assert not [n for n in os.listdir(store.dir) if n.startswith(".tmp-")]


def test_draft_is_the_next_write_without_writing(tmp_path, model):
    store = CalibrationStore(tmp_path)
    kw = dict(parameters=model.as_dict(), std={"d01": 0.01}, identified=iter(["d01"]),
              notes=iter(["a note"]))
    d = store.draft(**kw)
    assert d.version == 1 and d.previous is None and not store.dir.exists()
    _write(store, model)
    d = store.draft(parameters=model.as_dict(), std={}, identified=["d01"])
    assert (d.version, d.previous) == (2, 1) and store.versions() == [1]
    # iterables are read once (a taken number makes write() build the record again)
    rec = store.write(parameters=model.as_dict(), std={"d01": 0.01},
                      identified=iter(["d01"]), notes=iter(["n"]))
    assert rec.identified == ("d01",) and rec.notes == ("n",)


def test_a_value_json_cannot_hold_is_a_store_error(tmp_path, model):
    store = CalibrationStore(tmp_path)
    with pytest.raises(StoreError, match="cannot write: Out of range float values"):
        store.write(parameters=model.as_dict(), std={}, identified=["d01"],
                    fit={"condition": float("inf")})
    assert store.versions() == []


def test_any_json_in_a_version_file_is_a_record_or_a_store_error(tmp_path, model):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    store = CalibrationStore(tmp_path)
    good = json.loads(store.path(_write(store, model).version).read_text())
    scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5))
    values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3)
                          | st.dictionaries(st.text(max_size=4), inner, max_size=3), max_leaves=6)

    @settings(max_examples=200, deadline=None,
              suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(key=st.sampled_from(sorted(k for k in good if k != "sha256")), value=values)
    def check(key, value):
        doc = dict(good, **{key: value})
        try:
            _reseal(store.path(1), doc)           # a crafted file that passes the hash
        except ValueError:                        # NaN: the hash cannot be computed
            store.path(1).write_text(json.dumps(doc))
        try:
            rec = store.get(1)
        except StoreError as exc:
            assert str(store.path(1)) in str(exc)
            return
        assert rec.to_dict()["version"] == 1
        assert all(isinstance(getattr(rec, k), str) for k in ("created", "model_source"))
        rec.to_model(model)

    check()
