"""The per-sample payloads are byte for byte what the json module writes for them,
and each validates against its channel's schema."""

from __future__ import annotations

import json
import math

import jsonschema
import numpy as np
from hypothesis import given, settings, strategies as st

from daq.daemon.calibration_in_force import load_active_calibration
from daq.daemon.derive import Derived, derive
from daq.payloads import SAMPLE_TOPICS, sample_messages
from daq.schemas import CHANNELS, time_obj

SCHEMAS = {ch.topic: ch.schema for ch in CHANNELS}
finite = st.floats(allow_nan=False, allow_infinity=False)


def reference(seq, counts, status, gap, t_ns, d, delay_ns=0) -> list[bytes]:
    """The same five payloads as dicts through json.dumps (how they were written before)."""
    quat = dict(zip("xyzw", d.quaternion))
    payloads = [
        {"seq": seq, "counts": [int(c) for c in counts], "status": status, "gap": gap,
         "arrival": time_obj(t_ns + delay_ns)},
        {"seq": seq, "lengths_mm": d.lengths_mm},
        {"timestamp": time_obj(t_ns), "parent_frame_id": "base", "child_frame_id": "end_plate",
         "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": quat},
        {"seq": seq, "quaternion": quat, "zyz_deg": dict(zip(("alpha", "beta", "gamma"), d.zyz_deg)),
         "converged": d.converged},
        {"seq": seq, "consistency_mm": d.consistency_mm, "residual_mm": d.residual_mm,
         "calibration_version": d.calibration_version},
    ]
    return [json.dumps(p, separators=(",", ":")).encode() for p in payloads]


@settings(max_examples=300, deadline=None)
@given(seq=st.integers(0, 65535), counts=st.lists(st.integers(0, 4095), min_size=4, max_size=4),
       status=st.integers(0, 255), gap=st.integers(0, 10**6),
       t_ns=st.integers(1, 2**62), delay_ns=st.integers(0, 2**62),
       floats=st.lists(finite, min_size=16, max_size=16), converged=st.booleans(),
       version=st.one_of(st.none(), st.integers(1, 9999)))
def test_bytes_equal_the_json_module_for_any_finite_values(seq, counts, status, gap, t_ns,
                                                           delay_ns, floats, converged, version):
    d = Derived(floats[0:4], floats[4:8], floats[8:11], floats[11], floats[12:16], converged,
                version)
    assert list(sample_messages(seq, counts, status, gap, t_ns, d, delay_ns)) == \
        reference(seq, counts, status, gap, t_ns, d, delay_ns)


def test_derived_values_give_schema_valid_json(model, tmp_path):
    counts = np.array([[2048, 2100, 1990, 2010], [0, 4095, 100, 3000], [1, 2, 3, 4]])
    cal = load_active_calibration(tmp_path / "none", model)
    values, _ = derive(cal, counts)
    for k, (c, d) in enumerate(zip(counts, values)):
        messages = sample_messages(k, c, 0, 0, 1_765_700_000_123_456_789, d, 1_234_567 * k)
        assert list(messages) == reference(k, c, 0, 0, 1_765_700_000_123_456_789, d,
                                           1_234_567 * k)
        for topic, data in zip(SAMPLE_TOPICS, messages):
            doc = json.loads(data)
            jsonschema.validate(doc, SCHEMAS[topic])
            assert all(math.isfinite(x) for x in _numbers(doc))


def _numbers(doc):
    if isinstance(doc, dict):
        for v in doc.values():
            yield from _numbers(v)
    elif isinstance(doc, list):
        for v in doc:
            yield from _numbers(v)
    elif isinstance(doc, (int, float)) and not isinstance(doc, bool):
        yield doc
