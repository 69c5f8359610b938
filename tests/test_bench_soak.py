"""The soak bench in its short setting: every fault once at random times, and every
sample the board made is either recorded intact or lost for a reason the fault gives."""

from __future__ import annotations

import pytest

from bench import bench_soak

KNOWN = ("corrupted on the wire", "truncated on the wire", "board unplugged", "disk full",
         "kill -9 and restart", "garbage burst", "corruption burst", "on the line when the stop")


@pytest.mark.slow
def test_short_soak_loses_only_what_the_faults_destroy(tmp_path):
    r = bench_soak.run_soak(duration_s=36.0, per_kind=1, seed=5, rate_hz=20.0, work=tmp_path,
                            split_s=8.0)
    said = f"{r['lost_by_reason']}, {r['faults']}, {r['journal']}"   # for a failure
    assert sorted(f["kind"] for f in r["faults"]) == sorted(bench_soak.KINDS)
    assert r["expected"] >= 0.95 * 36 * 20
    assert r["wrong"] == 0 and r["duplicates"] == 0, said   # nothing wrong presented as data
    assert r["recorded"] + r["lost"] == r["expected"]
    assert r["files"] > 1 and r["file_problems"] == [], r["file_problems"]  # all complete, intact
    for why in r["lost_by_reason"]:
        assert why.startswith(KNOWN), r["lost_by_reason"]
    # what the kill itself destroyed: the open chunk (0.75 s) and the queue, about 1 s at
    # most (none when it struck right after a chunk was written and the board's bytes
    # waited in the pty for the next daqd)
    assert r["lost_before_each_kill"][0] <= 1.5 * 20, r["lost_before_each_kill"]
    assert len(r["daemons"]) == 2 and r["daemons"][1]["end"]["fds"] > 0
    j = r["journal"]
    assert j["start"] == 2 and j["stop"] == 1 and j["lost"] >= 1 and j["found"] >= 1, said
    assert j["recovered"] == 1, said                    # the session kill -9 left open
