"""Driver plugins: discovery (incl. a third-party one), config validation, the sim driver."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from calib.simulate import SimulatedShoulder
from conftest import assert_close_ends_blocked_read
from drivers.base import (Driver, DriverConfigError, DriverNotAvailable, Frame,
                          available_drivers, load_driver, open_driver)
from drivers.sim import SimDriver

DAQCTL = Path(sys.executable).with_name("daqctl")
PLUGIN = """\
from drivers.base import Driver, Frame, check_keys


class CountingDriver(Driver):
    '''A third-party test driver: counts up.'''

    name = "counting"

    def __init__(self, step=1):
        self.step = step
        self.k = 0
        super().__init__(rate_hz=1000.0)

    @classmethod
    def from_config(cls, config):
        check_keys(cls.name, config, {"step": int})
        return cls(**config)

    def _read_internal(self, timeout):
        self.k += self.step
        return Frame((self.k % 4096, 0, 0, 0), self.k % 65536, 0)
"""


@pytest.fixture
def plugin_dir(tmp_path: Path) -> Path:
    """A package ``thirdparty`` with a dist-info declaring two ``daq.drivers`` entry points."""
    (tmp_path / "thirdparty").mkdir()
    (tmp_path / "thirdparty" / "__init__.py").write_text(PLUGIN)
    info = tmp_path / "thirdparty_daq-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: thirdparty-daq\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(textwrap.dedent("""\
        [daq.drivers]
        counting = thirdparty:CountingDriver
        broken = thirdparty_missing:Nothing
        """))
    return tmp_path


# -- discovery ------------------------------------------------------------------------------

def test_our_drivers_are_registered():
    found = available_drivers()
    assert found["sim"] == "drivers.sim:SimDriver"
    assert found["serial"] == "drivers.serial:SerialDriver"
    assert found["can"] == "drivers.can:CanDriver"
    assert load_driver("sim") is SimDriver


def test_unknown_driver_lists_installed():
    with pytest.raises(DriverNotAvailable, match=r"no driver named 'nope' \(installed: .*sim"):
        load_driver("nope")


def test_third_party_plugin_found_through_entry_points(plugin_dir, monkeypatch):
    monkeypatch.syspath_prepend(str(plugin_dir))
    assert available_drivers()["counting"] == "thirdparty:CountingDriver"
    with open_driver({"name": "counting", "step": 2}) as drv:
        assert [drv.read(0).seq for _ in range(3)] == [2, 4, 6]
        assert drv.stats.gaps == 2           # seq steps of 2: one missing each time
    with pytest.raises(DriverConfigError, match="driver.stride: unknown key"):
        open_driver({"name": "counting", "stride": 2})
    with pytest.raises(DriverNotAvailable, match="thirdparty_missing:Nothing"):
        load_driver("broken")


def test_daqctl_drivers_lists_plugins(plugin_dir):
    env = dict(os.environ, PYTHONPATH=str(plugin_dir))
    out = subprocess.run([str(DAQCTL), "drivers"], capture_output=True, text=True, env=env,
                         check=True).stdout
    rows = {line.split()[0]: line.split()[1] for line in out.splitlines()}
    assert rows == {"sim": "ok", "serial": "ok", "can": "ok", "counting": "ok",
                    "broken": "unavailable"}
    assert "A third-party test driver" in out


def test_daqctl_drivers_json():
    import json
    out = subprocess.run([str(DAQCTL), "drivers", "--json"], capture_output=True, text=True,
                         check=True).stdout
    rows = {d["name"]: d for d in map(json.loads, out.splitlines())}
    assert rows["can"] == {"name": "can", "target": "drivers.can:CanDriver", "status": "ok",
                           "summary": "The board on a CAN bus, through any python-can interface."}
    assert {"sim", "serial"} <= rows.keys()


def test_open_driver_needs_a_name():
    with pytest.raises(DriverConfigError, match="driver.name: missing"):
        open_driver({"seed": 1})


# -- config validation names the key ----------------------------------------------------------

@pytest.mark.parametrize("table,match", [
    ({"name": "sim", "sed": 1}, r"driver\.sed: unknown key for driver 'sim'"),
    ({"name": "sim", "seed": "1"}, r"driver\.seed: expected an integer"),
    ({"name": "sim", "seed": True}, r"driver\.seed: expected an integer"),
    ({"name": "sim", "rate_hz": 0}, r"driver\.rate_hz: 0 is not a rate"),
    ({"name": "sim", "truth": {"d09": 1.0}}, r"driver\.truth: unknown parameter 'd09'"),
    ({"name": "sim", "truth": {"d03": "x"}}, r"driver\.truth\.d03: expected a number"),
    ({"name": "sim", "model": "/nonexistent.toml"}, r"driver\.model: .*nonexistent"),
    ({"name": "sim", "faults": {"drop_rate": 1.5}}, r"driver\.faults\.drop_rate: 1\.5"),
    ({"name": "sim", "faults": {"dead_channel": 5}}, r"driver\.faults\.dead_channel: 5"),
    ({"name": "sim", "faults": {"hang": 1}}, r"driver\.faults\.hang: unknown key"),
    ({"name": "serial"}, r"driver\.port: missing"),
    ({"name": "serial", "port": "/dev/x", "framing": "nmea"}, r"driver\.framing: 'nmea'"),
    ({"name": "serial", "port": "/dev/x", "baudrate": 0}, r"driver\.baudrate: 0"),
    ({"name": "serial", "port": "/dev/x", "parity": "N"}, r"driver\.parity: unknown key"),
    ({"name": "serial", "port": "/dev/x", "reconnect_min_s": 9}, r"driver\.reconnect_min_s"),
    ({"name": "can", "channel": "x"}, r"driver\.interface: missing"),
    ({"name": "can", "interface": "nosuchbus", "channel": "x"}, r"driver\.interface: 'nosuchbus'"),
    ({"name": "can", "interface": "virtual", "channel": "x", "frame_id": 0x800},
     r"driver\.frame_id: 0x800 does not fit a 11-bit"),
    ({"name": "can", "interface": "virtual", "channel": "x", "message": "M"},
     r"driver\.message: only meaningful with driver\.dbc"),
    ({"name": "can", "interface": "virtual", "channel": "x", "dbc": "/nonexistent.dbc"},
     r"driver\.dbc: .*cannot read DBC"),
    ({"name": "can", "interface": "virtual", "channel": "x", "bitrate": "fast"},
     r"driver\.bitrate: expected an integer"),
    ({"name": "can", "interface": "virtual", "channel": "x", "reconnect_min_s": 3},
     r"driver\.reconnect_min_s: 3 exceeds driver\.reconnect_max_s = 2\.0"),
])
def test_bad_config_names_the_key(table, match):
    with pytest.raises(DriverConfigError, match=match):
        open_driver(table)


def test_serial_missing_port_is_an_io_error_naming_it(tmp_path):
    from drivers.base import DriverIOError
    with pytest.raises(DriverIOError, match=f"cannot open {tmp_path}/ttyNONE"):
        open_driver({"name": "serial", "port": str(tmp_path / "ttyNONE")})


# -- sim ------------------------------------------------------------------------------------

def take(drv, n):
    return [drv.read(None) for _ in range(n)]


def test_sim_streams_the_simulated_shoulder(model):
    truth = {"d03": 100.7, "S3": 3.731}
    with open_driver({"name": "sim", "seed": 7, "truth": truth, "realtime": False}) as drv:
        got = take(drv, 60)
    expect = SimulatedShoulder(model.with_values(truth), seed=7).take(60).counts
    assert np.array_equal(np.array([s.counts for s in got]), expect)
    assert [s.seq for s in got] == list(range(60))
    assert all(s.gap == 0 and s.status == 0 for s in got)
    blueprint = SimulatedShoulder(model, seed=7).take(60).counts
    assert not np.array_equal(expect[:, 2], blueprint[:, 2])     # the replaced sensor shows


def test_sim_speed_streams_the_same_samples_faster(model):
    with open_driver({"name": "sim", "seed": 7, "speed": 20.0}) as drv:
        t0 = time.monotonic()
        got = take(drv, 41)                  # 2 s of stream at 20 Hz
        took = time.monotonic() - t0
    assert 0.09 <= took < 1.0                # 2 s / 20 = 0.1 s, not 2 s
    expect = SimulatedShoulder(model, seed=7).take(41).counts
    assert np.array_equal(np.array([s.counts for s in got]), expect)
    with pytest.raises(DriverConfigError, match=r"driver\.speed: 0 "):
        open_driver({"name": "sim", "speed": 0})


def test_sim_is_deterministic_with_faults():
    table = {"name": "sim", "seed": 11, "realtime": False,
             "faults": {"drop_rate": 0.2, "spike_rate": 0.1}}
    with open_driver(table) as a, open_driver(table) as b:
        sa = [(s.counts, s.seq) for s in take(a, 100)]
        sb = [(s.counts, s.seq) for s in take(b, 100)]
    assert sa == sb
    with open_driver(dict(table, seed=12)) as c:
        assert [(s.counts, s.seq) for s in take(c, 100)] != sa


def test_sim_drops_are_gaps_never_filled():
    with open_driver({"name": "sim", "seed": 3, "realtime": False,
                      "faults": {"drop_rate": 0.3}}) as drv:
        got = take(drv, 200)
        seqs = [s.seq for s in got]
        assert len(set(seqs)) == 200 and seqs == sorted(seqs)
        for prev, s in zip(got, got[1:]):
            assert s.gap == s.seq - prev.seq - 1
        assert drv.stats.missing == seqs[-1] - seqs[0] + 1 - 200 > 0
        assert drv.stats.gaps == sum(1 for s in got if s.gap)


def test_sim_dead_saturated_channels_and_spikes():
    clean_cfg = {"name": "sim", "seed": 5, "realtime": False}
    with open_driver(clean_cfg) as drv:
        clean = np.array([s.counts for s in take(drv, 300)])
    with open_driver(dict(clean_cfg, faults={"dead_channel": 2, "saturated_channel": 4,
                                             "spike_rate": 0.2, "spike_counts": 300})) as drv:
        got = take(drv, 300)
        assert drv.stats.faults == 300
    counts = np.array([s.counts for s in got])
    assert (counts[:, 1] == 0).all() and (counts[:, 3] == 4095).all()
    assert all(s.status == 0b1010 for s in got)
    diff = counts[:, [0, 2]] - clean[:, [0, 2]]
    spiked = np.abs(diff).max(axis=1) > 0
    assert 20 < spiked.sum() < 110           # about a fifth of 300, on 2 of 4 channels
    for row, was, now in zip(diff[spiked], clean[spiked][:, [0, 2]], counts[spiked][:, [0, 2]]):
        (ch,) = np.flatnonzero(row)           # one channel per spike
        assert abs(row[ch]) == 300 or now[ch] in (0, 4095)   # or clipped at the range
        assert abs(row[ch]) <= 300 and was[ch] != now[ch]


def test_sim_silent_faults():
    with open_driver({"name": "sim", "realtime": False,
                      "faults": {"dead_channel": 1, "flag_status": False}}) as drv:
        s = drv.read(0)
    assert s.counts[0] == 0 and s.status == 0


def test_sim_seq_wraps():
    with open_driver({"name": "sim", "realtime": False, "start_seq": 65533}) as drv:
        got = take(drv, 6)
    assert [s.seq for s in got] == [65533, 65534, 65535, 0, 1, 2]
    assert all(s.gap == 0 for s in got)


def test_sim_paces_by_deadlines():
    """Sample k never arrives before t0 + k/rate (deadline pacing); a lower bound only."""
    with open_driver({"name": "sim", "rate_hz": 500.0}) as drv:
        t_before = time.monotonic_ns()        # the stream's t0 is at or after this
        got = take(drv, 50)
    for k, s in enumerate(got):
        assert s.t_mono_ns - t_before >= k / 500.0 * 1e9


def test_sim_timeout_returns_none():
    with open_driver({"name": "sim", "rate_hz": 0.5}) as drv:
        assert drv.read(0) is not None       # sample 0 is due at once
        assert drv.read(0.01) is None


def test_sim_hang_after_blocks_until_close():
    drv = open_driver({"name": "sim", "rate_hz": 1000.0, "faults": {"hang_after_s": 0.005}})
    got = []

    def reader():
        while (s := drv.read(None)) is not None:
            got.append(s)

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    t.join(0.5)
    assert t.is_alive()                       # blocked in read(), as the watchdog test needs
    assert len(got) == 5                      # samples due before 5 ms at 1 kHz
    drv.close()
    t.join(5)
    assert not t.is_alive()
    assert any("hang_after_s" in e.message for e in drv.pop_events())


def test_sim_faults_do_not_depend_on_the_block_size(monkeypatch):
    """Drops and spikes strike the same samples whatever block size the driver generates in."""
    table = {"name": "sim", "seed": 8, "realtime": False,
             "faults": {"drop_rate": 0.2, "spike_rate": 0.2}}

    def stream(block_max):
        monkeypatch.setattr("drivers.sim._BLOCK_MAX", block_max)
        with open_driver(table) as drv:
            return [(s.seq, s.counts, s.status) for s in take(drv, 300)], drv.stats.missing

    one_block, missing = stream(1000)         # 100 samples (5 s at 20 Hz) a block
    with open_driver(dict(table, faults={})) as drv:
        clean = {s.seq: s.counts for s in take(drv, 400)}
    assert missing > 30                       # the faults did strike
    assert sum(clean[seq] != counts for seq, counts, _ in one_block) > 20
    for block_max in (1, 7, 20):
        assert stream(block_max) == (one_block, missing)


def test_sim_close_ends_a_read_waiting_for_the_next_sample():
    drv = open_driver({"name": "sim", "rate_hz": 0.01})     # sample 1 is due in 100 s
    assert drv.read(None).seq == 0
    assert_close_ends_blocked_read(drv)


def test_sim_close_during_the_pacing_sleep_ends_the_stream_with_none():
    """At 20 Hz the wait for the next sample is a plain sleep: close() ends it at its end
    (within one period), and the read then returns None, not one more sample."""
    import threading
    drv = open_driver({"name": "sim", "rate_hz": 20})
    results = []

    def reader():
        while (s := drv.read(None)) is not None:
            results.append(s)
        results.append(None)

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    t.join(0.3)
    assert t.is_alive() and len(results) >= 3
    drv.close()
    t.join(2)
    assert not t.is_alive() and results[-1] is None
    assert all(s is not None for s in results[:-1])


def test_sim_describe():
    with open_driver({"name": "sim", "seed": 2, "truth": {"d03": 100.7}}) as drv:
        assert drv.describe() == "sim seed=2 rate=20 Hz truth d03=100.7"


# -- gaps, worked out by the base class -------------------------------------------------------

class Scripted(Driver):
    """Frames from a list, as fast as read() is called (tests the base class's gap logic)."""

    name = "scripted"

    def __init__(self, seqs, modulus=65536):
        self._seqs = list(seqs)
        self.seq_modulus = modulus
        super().__init__(rate_hz=20.0)

    @classmethod
    def from_config(cls, config):
        return cls(**config)

    def _read_internal(self, timeout):
        return Frame((0, 0, 0, 0), self._seqs.pop(0), 0) if self._seqs else None


def test_gaps_wraps_and_counter_restarts():
    with Scripted([65534, 65535, 1, 4]) as drv:
        assert [drv.read(0).gap for _ in range(4)] == [0, 0, 1, 2]
        assert drv.stats.missing == 3 and drv.stats.gaps == 2
    with Scripted([200, 254, 3], modulus=256) as drv:    # CAN: wraps fast, steps are gaps
        assert [drv.read(0).gap for _ in range(3)] == [0, 53, 4]
    with Scripted([5000, 5001, 0, 1]) as drv:             # the board restarted its counter
        assert [drv.read(0).gap for _ in range(4)] == [0, 0, 0, 0]
        (event,) = drv.pop_events()
        assert "seq jumped from 5001 to 0" in event.message


def test_the_plugin_example_in_the_docs_works(tmp_path, monkeypatch):
    """docs/drivers.md's UDP driver, installed as its own distribution, reads frames."""
    import re
    import socket

    from drivers.framing import encode_ascii

    doc = (Path(__file__).resolve().parents[1] / "docs" / "drivers.md").read_text()
    code = re.search(r"```python\n# udp_adc/__init__.py[^\n]*\n(.*?)```", doc, re.S).group(1)
    name, target = re.search(r'\[project\.entry-points\."daq\.drivers"\]\n(\w+) = "([^"]+)"',
                             doc).groups()
    (tmp_path / "udp_adc").mkdir()
    (tmp_path / "udp_adc" / "__init__.py").write_text(code)
    info = tmp_path / "udp_adc-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: udp-adc\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[daq.drivers]\n{name} = {target}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]           # a free port, released for the driver
    frames = [Frame((1, 2, 3, k), k, 0) for k in range(3)]
    with open_driver({"name": "udp", "port": port}) as drv, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for f in frames:
            tx.sendto(encode_ascii(f), ("127.0.0.1", port))
        got = [drv.read(2.0) for _ in frames]
        assert drv.read(0.05) is None
    assert [(s.counts, s.seq) for s in got] == [(f.counts, f.seq) for f in frames]
