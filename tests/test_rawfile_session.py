"""Sessions written by the daemon's own writer (daq.session) read back as raw samples.

The daemon records ``/lvdt/raw`` among other channels, with status and gap fields,
in small zstd chunks. A complete session and the CSV of the same samples must give
the same calibration; a session whose daemon was killed is read up to its last chunk.
"""

from __future__ import annotations

import io
import json
from contextlib import redirect_stdout

import numpy as np
import pytest

from calib.simulate import simulate
from daq.cli.main import main
from daq.daemon.derive import Derived
from daq.rawfile import read_raw, write_csv
from daq.session import SessionContext, SessionWriter, SplitPolicy
from drivers.base import Sample

START_NS = 1_765_432_100_000_000_000
PERIOD_NS = 50_000_000


pytestmark = pytest.mark.usefixtures("no_system_config")


def _writer(tmp_path, split: SplitPolicy = SplitPolicy()) -> SessionWriter:
    ctx = SessionContext(robot_id="shoulder-1", operator="test", driver="sim",
                         config_text="", calibration_version=None, calibration_json="{}")
    w = SessionWriter(tmp_path / "sessions", "recal", ctx,
                      chunk_size_kb=16, fsync="close", start_ns=START_NS, split=split)
    w.open()
    return w


def _feed(w: SessionWriter, counts: np.ndarray, first: int = 0, status: int = 0) -> None:
    derived = Derived(lengths_mm=[97.0] * 4, quaternion=[0.0, 0.0, 0.0, 1.0],
                      zyz_deg=[0.0, 0.0, 0.0], consistency_mm=0.0, residual_mm=[0.0] * 4,
                      converged=True, calibration_version=None)
    for i, row in enumerate(counts.tolist(), start=first):
        w.write_sample(Sample(counts=tuple(row), seq=i % 65536, status=status,
                              t_mono_ns=i * PERIOD_NS, t_wall_ns=START_NS + i * PERIOD_NS),
                       derived)


@pytest.fixture(scope="module")
def sim(model):
    return simulate(model, 60.0, seed=41, truth={"d04": 95.2})


def test_a_daemon_session_equals_its_csv(tmp_path, sim):
    w = _writer(tmp_path)
    _feed(w, sim.counts)
    info = w.close()
    (name,) = info.files
    raw = read_raw(tmp_path / "sessions" / name)
    assert raw.format == "mcap" and raw.warnings == () and raw.start_ns == START_NS
    np.testing.assert_array_equal(raw.counts, sim.counts)
    np.testing.assert_array_equal(raw.seq, np.arange(len(sim.counts)))
    np.testing.assert_array_equal(raw.status, np.zeros(len(sim.counts)))
    np.testing.assert_array_equal(raw.t_s, sim.t_s)

    csv = tmp_path / "same.csv"
    write_csv(csv, sim.t_s, sim.counts)
    docs = []
    for src, state in ((tmp_path / "sessions" / name, "a"), (csv, "b")):
        buf = io.StringIO()
        with redirect_stdout(buf):
            assert main(["recalibrate", "--from", str(src), "--state-dir",
                         str(tmp_path / state), "--json"]) == 0
        docs.append(json.loads(buf.getvalue()))
    assert docs[0]["parameters"] == docs[1]["parameters"]
    assert docs[0]["std"] == docs[1]["std"]
    assert abs(docs[0]["parameters"]["d04"] - 95.2) < 4 * docs[0]["std"]["d04"]


def test_a_killed_daemon_leaves_a_readable_prefix(tmp_path, sim):
    w = _writer(tmp_path)
    half = len(sim.counts) // 2
    _feed(w, sim.counts[:half])
    w.flush()                                      # the last chunk the daemon closed
    _feed(w, sim.counts[half:half + 10], first=half)   # still in memory when killed
    path = tmp_path / "sessions" / w.info.files[0]
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(path.read_bytes())             # the file as the kill left it
    raw = read_raw(cut)
    assert len(raw) == half
    np.testing.assert_array_equal(raw.counts, sim.counts[:half])
    assert len(raw.warnings) == 1 and "truncated" in raw.warnings[0]
    w.close()


def test_fault_bits_recorded_by_the_daemon_reach_the_gates(tmp_path, sim, capsys):
    w = _writer(tmp_path)
    _feed(w, sim.counts[:600])
    _feed(w, sim.counts[600:], first=600, status=0b0010)        # LVDT 2 faults, 50 %
    (name,) = w.close().files
    code = main(["recalibrate", "--from", str(tmp_path / "sessions" / name),
                 "--state-dir", str(tmp_path / "state")])
    err = capsys.readouterr().err
    assert code == 1
    assert "LVDT 2 reports a fault (status bit 1) in 50.0 % of samples" in err


def test_a_split_session_by_name_reads_all_its_parts(tmp_path, sim, capsys):
    w = _writer(tmp_path, SplitPolicy(duration_s=25.0))
    _feed(w, sim.counts)
    info = w.close()
    assert len(info.files) == 3                              # 60 s in 25 s parts
    state = tmp_path                                         # sessions/ is under it
    csv = tmp_path / "same.csv"
    write_csv(csv, sim.t_s, sim.counts)
    docs = []
    for src, where in (("recal", state), (str(csv), tmp_path / "other")):
        code = main(["recalibrate", "--from", src, "--state-dir", str(where), "--json"])
        assert code == 0
        docs.append(json.loads(capsys.readouterr().out))
    assert docs[0]["parameters"] == docs[1]["parameters"]
    assert docs[0]["fit"]["data"]["samples_in_file"] == len(sim.counts)
    assert docs[0]["data_source"].count(",") == 2
    assert docs[0]["previous"] is None and docs[1]["previous"] is None   # both from the blueprint
    code = main(["recalibrate", "--from", "nosuch", "--state-dir", str(state)])
    err = capsys.readouterr().err
    assert code == 1 and "nosuch: no such file, nor a session of that id or name" in err
