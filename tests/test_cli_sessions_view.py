"""``sessions list`` and ``sessions info`` say what ``mcap info`` / ``ros2 bag info`` say:
size, duration, compression, per-topic counts and rates, parts, status, calibration.
Every figure is checked against the files as the mcap library reads them."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.conftest import run_daqctl
from daq.harness import Daqd


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A daemon's two sessions: one file, and one split into parts every 0.6 s."""
    d = Daqd(tmp_path_factory.mktemp("view"))
    try:
        d.start()
        d.call("record_start", name="plain", duration_s=2.0)
        d.wait_idle(timeout=20)
        d.call("record_start", name="split", duration_s=2.0, split_duration_s=0.6)
        d.wait_idle(timeout=20)
        assert d.stop() == 0
    finally:
        d.close()
    return d


def summary(path: str):
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None and s.statistics is not None
    return s


def info_json(capsys, d: Daqd, session: str) -> dict:
    code, out, err = run_daqctl(capsys, "--config", d.config, "sessions", "info", session,
                                "--json")
    assert code == 0, err
    return json.loads(out)


@pytest.mark.parametrize("name", ["plain", "split"])
def test_info_json_totals_agree_with_the_mcap_library(capsys, recorded, name):
    doc = info_json(capsys, recorded, name)
    files = doc["files"]
    assert len(files) == (1 if name == "plain" else len(doc["parts"])) and len(files) >= 1
    if name == "split":
        assert len(files) >= 3
    tot = doc["totals"]
    assert tot["size_bytes"] == sum(Path(f).stat().st_size for f in files)
    sums = [summary(f) for f in files]
    counts: dict[str, int] = {}
    for s in sums:
        for cid, n in s.statistics.channel_message_counts.items():
            counts[s.channels[cid].topic] = counts.get(s.channels[cid].topic, 0) + n
    assert {t: v["messages"] for t, v in tot["topics"].items()} == counts
    assert tot["topics"]["/lvdt/raw"]["messages"] == doc["samples"]
    assert tot["topics"]["/shoulder/tf"]["schema"] == "foxglove.FrameTransform"
    raw = sum(ci.uncompressed_size for s in sums for ci in s.chunk_indexes)
    packed = sum(ci.compressed_size for s in sums for ci in s.chunk_indexes)
    assert tot["compression_ratio"] == round(raw / packed, 2) and tot["compression"] == ["zstd"]
    start = min(s.statistics.message_start_time for s in sums)
    end = max(s.statistics.message_end_time for s in sums)
    log = counts["/daq/log"]            # a topic's rate over the time the messages span
    assert tot["topics"]["/daq/log"]["rate_hz"] == round((log - 1) / ((end - start) / 1e9), 3)
    # the raw samples' over the time they span: the session's own rate (one number)
    n = counts["/lvdt/raw"]
    raw_span = (max(p["raw_end_ns"] for p in doc["parts"])
                - min(p["raw_start_ns"] for p in doc["parts"])) / 1e9
    assert tot["topics"]["/lvdt/raw"]["rate_hz"] == round((n - 1) / raw_span, 3)
    assert 19.0 < tot["topics"]["/lvdt/raw"]["rate_hz"] < 21.0
    assert tot["calibrations"] and tot["calibrations"][0]["name"] == "calibration-blueprint.json"


def test_info_human_names_size_compression_topics_and_parts(capsys, recorded):
    doc = info_json(capsys, recorded, "split")
    code, out, _ = run_daqctl(capsys, "--config", recorded.config, "sessions", "info", "split")
    assert code == 0
    lines = out.splitlines()
    field = {ln[:13].strip(): ln[13:] for ln in lines if not ln.startswith(" ")}
    assert field["status"] == "complete"
    tot = doc["totals"]
    assert field["files"].startswith(f"{len(doc['files'])} part(s), ")
    assert f"ratio {tot['compression_ratio']:.1f}x" in field["files"]
    assert field["calibration"].startswith("blueprint at the start")
    raw_line = next(ln for ln in lines if ln.strip().startswith("/lvdt/raw "))
    assert f"{doc['samples']} msgs" in raw_line and "Hz" in raw_line and "daq.LvdtRaw" in raw_line
    # one rate for the samples on one screen: the header's and the topic's
    header_rate = re.search(r" at ([0-9.]+ Hz);", field["samples"])
    assert header_rate and f" {header_rate.group(1)} " in raw_line, (field["samples"], raw_line)
    # a duration said once: seconds to the millisecond, minutes too only when over one
    assert re.fullmatch(r"\d+\.\d{3} s", field["duration"]) or re.fullmatch(
        r"\d+m \d\d\.\ds \(\d+\.\d{3} s\)", field["duration"]), field["duration"]
    assert sum(ln.startswith("part ") for ln in lines) == len(doc["files"])


def test_list_shows_size_rate_parts_and_calibration(capsys, recorded):
    code, out, _ = run_daqctl(capsys, "--config", recorded.config, "sessions", "list")
    assert code == 0
    header, *rows = out.splitlines()
    assert header.split() == ["id", "name", "start", "(UTC)", "duration", "samples", "rate",
                              "size", "parts", "status", "calib."]
    code, js, _ = run_daqctl(capsys, "--config", recorded.config, "sessions", "list", "--json")
    sessions = json.loads(js)
    assert len(rows) == len(sessions) == 2
    for row, s in zip(rows, sessions):
        cols = row.split()
        assert cols[0] == s["id"] and cols[1] == s["name"]
        assert s["size_bytes"] == sum(Path(f).stat().st_size for f in s["files"])
        assert cols[-3] == str(len(s["files"])) and cols[-2] == "complete"
        assert cols[-1] == "blueprint"
        rate = float(cols[cols.index("Hz") - 1])
        assert rate == pytest.approx((s["samples"] - 1) / s["duration_s"], abs=0.006)


def test_export_writes_csv_by_default_that_csv_dictreader_reads(capsys, recorded, tmp_path):
    import csv
    out = tmp_path / "plain.csv"
    code, said, err = run_daqctl(capsys, "--config", recorded.config, "sessions", "export",
                                 "plain", "--out", str(out))          # no --csv needed
    assert code == 0, err
    with open(out, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    doc = info_json(capsys, recorded, "plain")
    assert len(rows) == doc["samples"] and list(rows[0]) == ["t_s", "c1", "c2", "c3", "c4"]
    assert float(rows[0]["t_s"]) == 0.0 and all(0 <= int(rows[-1][c]) <= 4095
                                                 for c in ("c1", "c2", "c3", "c4"))
    # --csv still accepted; --metadata adds the spec's '#' comment line before the header
    meta = tmp_path / "meta.csv"
    code, _, err = run_daqctl(capsys, "--config", recorded.config, "sessions", "export",
                              "plain", "--csv", "--metadata", "--out", str(meta))
    assert code == 0, err
    first, header = meta.read_text(encoding="utf-8").splitlines()[:2]
    assert first.startswith(f"# session {doc['id']} (plain), driver ") and \
        header == "t_s,c1,c2,c3,c4"
    from daq.rawfile import read_csv
    assert (read_csv(meta).counts == read_csv(out).counts).all()


def test_list_cuts_a_long_name_with_an_ellipsis(capsys, recorded, tmp_path):
    import shutil
    state = tmp_path / "state"
    shutil.copytree(recorded.state / "sessions", state / "sessions")
    index = next(p for p in (state / "sessions").glob("*.json")
                 if json.loads(p.read_text())["name"] == "plain")
    doc = json.loads(index.read_text())
    doc["name"] = "after the LVDT 3 replacement, second try"
    index.write_text(json.dumps(doc))
    code, out, err = run_daqctl(capsys, "sessions", "list", "--state-dir", str(state))
    assert code == 0, err
    row = next(ln for ln in out.splitlines() if ln.startswith(doc["id"]))
    assert f"{doc['id']}  after the LVDT 3 replac\u2026  " in row, row   # 24 columns


def test_a_session_without_a_name_of_its_own_is_named_once():
    from daq.cli.commands import session_label
    assert session_label("20261221T120000Z", "20261221T120000Z") == "20261221T120000Z"
    assert session_label("20261221T120000Z", "plain") == "20261221T120000Z (plain)"
