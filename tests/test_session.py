"""The session writer: channels, messages, split parts, the index, names that stay labels."""

from __future__ import annotations

import json
import time

import jsonschema
import pytest
from mcap.reader import make_reader

from daq.rawfile import read_parts
from calib.names import PARAMETER_NAMES
from daq.schemas import CHANNELS, ON_DEMAND_CHANNELS
from daq.session import (SessionWriter, SplitPolicy, check_name, find_session,
                         is_complete, list_sessions, SessionError)
from support import CTX, DERIVED, samples

def write(tmp_path, n, **kw):
    w = SessionWriter(tmp_path, kw.pop("name", "bench run"), CTX, **kw)
    w.open()
    for s in samples(n):
        w.write_sample(s, DERIVED)
    w.write_log("warning", "a gap", time.time_ns())
    return w, w.close()


def test_one_message_per_channel_per_sample_and_valid_schemas(tmp_path):
    w, info = write(tmp_path, 30)
    assert info.status == "complete" and info.samples == 30 and len(info.files) == 1
    path = tmp_path / info.files[0]
    assert is_complete(path)
    validators = {c.topic: jsonschema.Draft202012Validator(c.schema) for c in CHANNELS}
    seen: dict[str, int] = {}
    with open(path, "rb") as f:
        r = make_reader(f)
        for schema, channel, msg in r.iter_messages():
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            validators[channel.topic].validate(json.loads(msg.data))
            assert msg.log_time > 0
    assert seen == {"/lvdt/raw": 30, "/lvdt/length": 30, "/shoulder/tf": 30,
                    "/shoulder/orientation": 30, "/shoulder/consistency": 30, "/daq/log": 1}
    raw = read_parts([path])
    assert raw.seq.tolist()[:8] == [65530, 65531, 65532, 65533, 65534, 65535, 0, 1]
    assert raw.counts[0].tolist() == [2048, 2000, 1999, 4095]


def test_schemas_name_foxglove_fields_exactly():
    by_topic = {c.topic: c.schema for c in CHANNELS}
    tf, log = by_topic["/shoulder/tf"], by_topic["/daq/log"]
    assert tf["title"] == "foxglove.FrameTransform"
    assert set(tf["properties"]) == {"timestamp", "parent_frame_id", "child_frame_id",
                                     "translation", "rotation"}
    assert set(tf["properties"]["rotation"]["properties"]) == set("xyzw")
    assert log["title"] == "foxglove.Log"
    assert set(log["properties"]) == {"timestamp", "level", "message", "name", "file", "line"}
    assert "$ref" not in json.dumps(list(by_topic.values()))
    jsonschema.Draft202012Validator.check_schema(tf)


def test_split_by_duration_makes_parts_that_each_explain_themselves(tmp_path):
    # 100 samples = 5 s, split every 2 s -> 3 parts
    w, info = write(tmp_path, 100, split=SplitPolicy(duration_s=2.0))
    assert len(info.files) == 3 and info.samples == 100
    total = 0
    for name in info.files:
        with open(tmp_path / name, "rb") as f:
            r = make_reader(f)
            assert [a.name for a in r.iter_attachments()] == ["calibration-blueprint.json"]
            meta = {m.name: m.metadata for m in r.iter_metadata()}["session"]
            assert meta["robot_id"] == "r1" and meta["id"] == info.id
        total += len(read_parts([tmp_path / name]))
    assert total == 100
    seqs = read_parts([tmp_path / f for f in info.files]).seq.tolist()
    assert len(seqs) == 100 and all((b - a) % 65536 == 1 for a, b in zip(seqs, seqs[1:]))


def test_split_by_size(tmp_path):
    w, info = write(tmp_path, 400, split=SplitPolicy(size_mb=0.02), chunk_size_kb=4)
    assert len(info.files) >= 2
    assert len(read_parts([tmp_path / f for f in info.files])) == 400


def test_index_lists_and_finds_sessions(tmp_path):
    _, a = write(tmp_path, 3, name="first")
    _, b = write(tmp_path, 3, name="second")
    assert a.id != b.id                       # same second: the id gets a suffix
    listed = list_sessions(tmp_path)
    assert [s.name for s in listed] == ["first", "second"]
    assert find_session(tmp_path, "latest").id == b.id
    assert find_session(tmp_path, "first").id == a.id
    assert find_session(tmp_path, a.id).name == "first"
    with pytest.raises(SessionError, match="no session 'third'"):
        find_session(tmp_path, "third")
    j = listed[0].as_json(tmp_path)
    assert j["path"] == str(tmp_path / a.files[0]) and j["samples"] == 3
    assert j["start_time"].endswith("Z") and j["duration_s"] == pytest.approx(0.1)


@pytest.mark.parametrize("bad", ["", "a/b", "../etc", "..", "x\\y", "tab\there", "x" * 81,
                                 "lone \ud800 surrogate", "bidi \u202e override",
                                 "zero\u200bwidth", " padded", "latest", "20261217T120000Z",
                                 "20261217T120000Z-2"])
def test_a_session_name_is_a_label_never_a_path(bad, tmp_path):
    with pytest.raises(ValueError, match="session name"):
        check_name(bad)
    with pytest.raises(ValueError):
        SessionWriter(tmp_path, bad, CTX)
    assert list(tmp_path.iterdir()) == []


def test_a_refused_name_leaves_nothing_behind_in_the_daemon_either(tmp_path):
    from daq.daemon.recorder import RecordError, Recorder, RecordRequest
    from daq.config import SessionSettings
    r = Recorder(tmp_path / "sessions", SessionSettings(), lambda: CTX)
    for bad in ("a\ud800", "latest", "20260101T000000Z"):
        with pytest.raises(RecordError, match="session name"):
            r.start(RecordRequest(name=bad))
    assert not (tmp_path / "sessions").exists() or not list((tmp_path / "sessions").iterdir())


def test_an_id_is_never_hidden_by_a_name(tmp_path):
    """Sessions written before names were checked may be named like another's id or
    'latest': an id still finds its own session, 'latest' the newest."""
    _, a = write(tmp_path, 3, name="first")
    _, b = write(tmp_path, 3, name="second")
    doc = json.loads((tmp_path / f"{b.id}.json").read_text())
    doc["name"] = a.id                        # an old index, before names were checked
    (tmp_path / f"{b.id}.json").write_text(json.dumps(doc))
    assert find_session(tmp_path, a.id).id == a.id
    _, c = write(tmp_path, 3, name="third")
    doc = json.loads((tmp_path / f"{a.id}.json").read_text())
    doc["name"] = "latest"
    (tmp_path / f"{a.id}.json").write_text(json.dumps(doc))
    assert find_session(tmp_path, "latest").id == c.id


def test_an_old_index_with_an_unprintable_name_never_breaks_sessions_list(tmp_path, capsys):
    from daq.cli.main import main as daqctl
    _, a = write(tmp_path / "sessions", 3, name="ok")
    doc = json.loads((tmp_path / "sessions" / f"{a.id}.json").read_text())
    doc["name"] = "bad \ud800 name"
    (tmp_path / "sessions" / f"{a.id}.json").write_text(json.dumps(doc))
    assert daqctl(["sessions", "list", "--state-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    out.encode("utf-8")                      # printable: no lone surrogate reached stdout
    assert a.id in out


def test_names_are_labels_files_are_named_by_id(tmp_path):
    _, info = write(tmp_path, 2, name="Réglage LVDT 3 — after swap")
    assert info.files == [f"{info.id}.mcap"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{info.id}.json", f"{info.id}.mcap"]


def test_foxglove_layout_plots_fields_that_exist():
    """Every message path in foxglove/shoulder-layout.json names a real topic and field."""
    import re
    from pathlib import Path

    layout = json.loads((Path(__file__).resolve().parents[1] / "foxglove"
                         / "shoulder-layout.json").read_text())
    schemas = {c.topic: c.schema for c in CHANNELS + ON_DEMAND_CHANNELS}
    panels = layout["configById"]
    paths = [p["value"] for cfg in panels.values() for p in cfg.get("paths", [])]
    assert len(paths) >= 12
    for value in paths:
        topic, _, field = value.partition(".")
        node = schemas[topic]
        for part in field.split("."):
            m = re.fullmatch(r'(\w+)(\[(\d+)\])?(\[:\]\{(\w+)=="(\w+)"\})?', part)
            node = node["properties"][m.group(1)]
            if m.group(2):
                assert node["type"] == "array" and int(m.group(3)) < node["maxItems"]
                node = node["items"]
            if m.group(4):                  # an array filtered on a field: a parameter's
                assert node["type"] == "array"
                node = node["items"]
                assert node["properties"][m.group(5)]["type"] == "string"
                assert m.group(6) in PARAMETER_NAMES, value
        types = node["type"] if isinstance(node["type"], list) else [node["type"]]
        assert {"number", "integer"} & set(types) and set(types) <= {"number", "integer",
                                                                     "null"}, value
    kinds = {k.split("!")[0] for k in panels}
    assert {"Plot", "3D", "Log"} <= kinds
    assert panels["3D!shoulder"]["followTf"] == "base"
    assert panels["3D!shoulder"]["topics"] == {
        t: {"visible": True} for t in ("/shoulder/tf", "/shoulder/scene", "/calibration/guide")}
    assert panels["Log!events"]["topicToRender"] == "/daq/log"

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])
    assert sorted(leaves(layout["layout"])) == sorted(panels)
