"""``sessions list`` and ``sessions info`` say what ``mcap info`` / ``ros2 bag info`` say:
size, duration, compression, per-topic counts and rates, parts, status, calibration.
Every figure is checked against the files as the mcap library reads them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.conftest import run_daqctl
from test_daemon import Daqd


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
    n = counts["/lvdt/raw"]
    assert tot["topics"]["/lvdt/raw"]["rate_hz"] == round((n - 1) / ((end - start) / 1e9), 3)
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
