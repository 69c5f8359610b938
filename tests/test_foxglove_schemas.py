"""The foxglove.* schemas the sessions use are Foxglove's own: compared with the JSON
schemas Foxglove publishes (npm @foxglove/schemas, pinned in tests/js), field by field,
and a real session's messages on those topics validate against the published schemas."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from daq import scene
from daq.schemas import CHANNELS, ON_DEMAND_CHANNELS
from daq.harness import Daqd
from support import JS_DIR, js_node, messages

#: The channels whose schema is one of Foxglove's well-known ones.
FOXGLOVE = [c for c in CHANNELS + ON_DEMAND_CHANNELS if c.schema_name.startswith("foxglove.")]


@pytest.fixture(scope="module")
def published() -> dict[str, dict[str, Any]]:
    r = subprocess.run([js_node(), str(JS_DIR / "foxglove-schemas.mjs"),
                        *(c.schema_name for c in FOXGLOVE)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def shape(s: dict[str, Any]) -> dict[str, Any]:
    """What a schema says about the data: types, fields, allowed values and bounds (not
    titles, descriptions or which fields are required: see :func:`required`)."""
    out: dict[str, Any] = {}
    values = None
    if "enum" in s:
        values = sorted(s["enum"])
    elif "oneOf" in s and all("const" in o for o in s["oneOf"]):
        values = sorted(o["const"] for o in s["oneOf"])       # an enumeration, spelt out
    if values is not None:
        out["values"] = values
    elif "type" in s:
        out["type"] = s["type"]
    if "properties" in s:
        out["properties"] = {k: shape(v) for k, v in s["properties"].items()}
    if "items" in s:
        out["items"] = shape(s["items"])
    for bound in ("minimum", "maximum", "minItems", "maxItems"):
        if bound in s:
            out[bound] = s[bound]
    return out


def required(s: dict[str, Any], path: str = "") -> dict[str, set[str]]:
    """The required fields of every object in a schema, by path."""
    out = {path: set(s.get("required", []))} if "properties" in s else {}
    for k, v in s.get("properties", {}).items():
        out.update(required(v, f"{path}/{k}"))
    return out


def test_the_sessions_use_foxglove_schemas():
    assert {c.schema_name for c in FOXGLOVE} == {"foxglove.FrameTransform", "foxglove.Log",
                                                 "foxglove.SceneUpdate"}


@pytest.mark.parametrize("channel", FOXGLOVE, ids=lambda c: c.topic)
def test_schema_matches_the_published_one_field_by_field(channel, published):
    theirs = published[channel.schema_name]
    assert theirs["title"] == channel.schema["title"] == channel.schema_name
    assert shape(channel.schema) == shape(theirs)
    # ours may require more (the time's sec and nsec, which Foxglove's leave optional),
    # never less: a message valid under ours is valid under Foxglove's
    ours = required(channel.schema)
    assert ours.keys() == required(theirs).keys()
    for path, fields in required(theirs).items():
        assert fields <= ours[path], (path, fields - ours[path])


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> dict[str, list]:
    d = Daqd(tmp_path_factory.mktemp("schemas"))
    try:
        d.start()
        info = d.call("record_start", name="schemas", duration_s=3.5)
        d.wait_idle(timeout=20)
        assert d.stop() == 0
    finally:
        d.close()
    return messages(Path(info["path"]))


#: Written in every session (``/calibration/guide`` only during a live job: its session
#: is checked in tests/test_caljob.py, its messages in tests/test_scene.py).
RECORDED = [c for c in FOXGLOVE if c.topic != scene.GUIDE_TOPIC]


@pytest.mark.parametrize("channel", RECORDED, ids=lambda c: c.topic)
def test_recorded_messages_validate_against_the_published_schema(channel, published,
                                                                  session):
    msgs = [m for _, m in session[channel.topic]]
    assert msgs, f"no {channel.topic} messages recorded"
    validator = jsonschema.Draft202012Validator(published[channel.schema_name])
    for m in msgs:
        errors = [e.message for e in validator.iter_errors(m)]
        assert not errors, (channel.topic, m, errors)


def test_a_session_draws_the_shoulder_once_and_the_legs_at_the_recorded_rate(session):
    """The static shoulder first (``base`` and ``end_plate``, kept: lifetime zero), then
    the legs once per second of the clock, in the frames ``/shoulder/tf`` names."""
    msgs = session[scene.SCENE_TOPIC]
    ids = [[e["id"] for e in m["entities"]] for _, m in msgs]
    assert ids[0] == ["base", "end_plate"] and ids.count(["base", "end_plate"]) == 1
    assert all(e["lifetime"] == {"sec": 0, "nsec": 0} for e in msgs[0][1]["entities"])
    frames = {tf["child_frame_id"] for _, tf in session["/shoulder/tf"]} | {
        tf["parent_frame_id"] for _, tf in session["/shoulder/tf"]}
    assert {e["frame_id"] for _, m in msgs for e in m["entities"]} <= frames
    legs = [t for (t, _), i in zip(msgs, ids) if i == ["legs"]]
    samples = [t for t, _ in session["/lvdt/raw"]]
    seconds = {t // 1_000_000_000 for t in samples}
    assert sorted(t // 1_000_000_000 for t in legs) == sorted(seconds)    # one a second
    assert set(legs) <= set(samples)                 # each at a sample's own log time
