"""bench/bench_daemon.py's recorder section in a short setting: it drives the daemon's
:class:`~daq.daemon.recorder.Recorder` through its own API, so a change there that the
bench does not follow fails here rather than at the next benchmark run, and the CPU it
times is the real work: every sample it fed is in a complete session."""

from __future__ import annotations

import json

from bench import bench_daemon
from daq.rawfile import read_raw


def test_recorder_bench_records_every_sample_it_times(tmp_path):
    r = bench_daemon.bench_recorder(3.0, tmp_path, chunks_s=(0.5, 0.75), cold_seconds=1.5)
    assert sorted(r["cpu"]) == [0.5, 0.75]
    assert all(v > 0 for v in r["cpu"].values()) and r["cold_cpu"] > 0
    # one session per run: back to back for each chunk_seconds (3 s of 20 Hz data),
    # and asleep between batches at the default (1.5 s)
    runs = sorted(tmp_path.glob("rec*/*.mcap"))
    assert len(runs) == 3
    fed = sorted(len(read_raw(p).seq) for p in runs)
    assert fed == [30, 60, 60]
    for p in runs:
        raw = read_raw(p)
        assert list(raw.seq) == list(range(len(raw.seq)))       # none lost, none repeated
        info = json.loads(p.with_suffix(".json").read_text())
        assert info["status"] == "complete" and info["samples"] == len(raw.seq)
