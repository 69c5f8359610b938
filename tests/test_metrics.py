"""[metrics] textfile: daqd's status counters in the Prometheus text format, parsed back
with Prometheus' own parser as node_exporter's textfile collector would."""

from __future__ import annotations

import time

from prometheus_client.parser import text_string_to_metric_families

from daq.harness import Daqd


def parse(text: str) -> dict[str, float]:
    return {s.name: s.value for fam in text_string_to_metric_families(text)
            for s in fam.samples}


def test_render_names_every_counter_with_its_value():
    from daq.daemon.metrics import render
    st = {"samples": 1234, "rate_hz": 19.98, "uptime_s": 61.5, "crc_errors": 3, "faults": 0,
          "loop_errors": 0, "drops": {"missing": 7, "gaps": 2, "queue_overflows": 1},
          "driver_stats": {"frames": 1240, "invalid": 1, "bytes_skipped": 6618,
                           "reconnects": 0, "bus_errors": 0},
          "recording": {"recording": True}, "disk": {"free_bytes": 5_000_000_000},
          "calibration": {"version": 4}, "problems": ["bytes arriving but no valid frames"]}
    m = parse(render(st).decode())
    assert m == {"daqd_up": 1, "daqd_samples_total": 1234, "daqd_missing_samples_total": 7,
                 "daqd_gaps_total": 2, "daqd_queue_overflows_total": 1,
                 "daqd_crc_errors_total": 3, "daqd_faults_total": 0,
                 "daqd_loop_errors_total": 0, "daqd_driver_frames_total": 1240,
                 "daqd_driver_invalid_total": 1, "daqd_driver_bytes_skipped_total": 6618,
                 "daqd_driver_reconnects_total": 0, "daqd_driver_bus_errors_total": 0,
                 "daqd_rate_hz": 19.98, "daqd_uptime_seconds": 61.5, "daqd_recording": 1,
                 "daqd_disk_free_bytes": 5e9, "daqd_calibration_version": 4,
                 "daqd_problems": 1}
    assert parse(render(None, up=False).decode()) == {"daqd_up": 0}
    stopped = parse(render(st, up=False).decode())
    assert stopped["daqd_up"] == 0 and stopped["daqd_samples_total"] == 1234
    blueprint = parse(render({**st, "calibration": {"version": None}}).decode())
    assert "daqd_calibration_version" not in blueprint


def test_daqd_writes_the_textfile_and_says_it_stopped(tmp_path):
    prom = tmp_path / "textfile" / "daqd.prom"
    prom.parent.mkdir()
    d = Daqd(tmp_path, extra='\n[metrics]\ntextfile = "textfile/daqd.prom"\n')
    try:
        d.start()
        deadline = time.monotonic() + 10
        while not prom.exists():
            assert time.monotonic() < deadline, "no metrics file"
            time.sleep(0.05)
        m = parse(prom.read_text())
        st = d.call("status")
        assert m["daqd_up"] == 1 and 0 <= m["daqd_samples_total"] <= st["samples"]
        assert m["daqd_recording"] == 0 and m["daqd_disk_free_bytes"] > 0
        assert [p.name for p in prom.parent.iterdir()] == ["daqd.prom"]   # no temporaries
        time.sleep(1.0)
        before = d.call("status")["samples"]
        assert d.stop() == 0
    finally:
        d.close()
    final = parse(prom.read_text())                 # the counters at stop, and up 0
    assert final["daqd_up"] == 0 and final["daqd_samples_total"] >= before >= 20


def test_a_textfile_that_is_not_prom_is_a_configuration_error(tmp_path):
    d = Daqd(tmp_path, extra='\n[metrics]\ntextfile = "daqd.txt"\n')
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "daq.daemon", "--config", str(d.config)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 78
    assert "key metrics.textfile: expected a path ending in .prom" in r.stderr
    assert not d.state.exists()
