"""Files every MCAP tool accepts: a third-party checker (pymcap-cli's ``doctor``, an
independent reading of the container spec) finds no error in any kind of file we write:
a daemon session, a split session, a recovered file and a ``daqctl simulate`` file."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from daq.cli.main import main as daqctl
from daq.session import SessionWriter, SplitPolicy, recover_file
from daq.harness import Daqd
from support import doctor
from support import CTX, DERIVED, samples


def test_a_daemon_session_passes(tmp_path):
    d = Daqd(tmp_path)
    try:
        d.start()
        info = d.call("record_start", name="doctor")
        time.sleep(2.0)
        d.call("record_stop")
        assert d.stop() == 0
    finally:
        d.close()
    summary = doctor(Path(info["path"]))[-1]
    assert summary["complete"] and summary["messages"] > 0


def test_a_split_session_passes(tmp_path):
    w = SessionWriter(tmp_path, "split", CTX, split=SplitPolicy(duration_s=1.0))
    w.open()
    for s in samples(70):
        w.write_sample(s, DERIVED)
    info = w.close()
    assert len(info.files) == 4
    for f in info.files:
        doctor(tmp_path / f)


def test_a_recovered_file_passes(tmp_path):
    w = SessionWriter(tmp_path / "s", "cut", CTX)
    w.open()
    for i, s in enumerate(samples(105)):
        w.write_sample(s, DERIVED)
        if i % 10 == 9:
            w.flush()
    w._file.flush()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(w.current_file.read_bytes()[:-300])
    w._file.close()
    r = recover_file(cut, tmp_path / "fixed.mcap")
    assert r.raw_samples > 0
    doctor(tmp_path / "fixed.mcap")


@pytest.mark.parametrize("recovered", [False, True])
def test_a_simulate_file_passes_and_so_does_its_recovery(tmp_path, recovered, capsys):
    out = tmp_path / "sim.mcap"
    assert daqctl(["simulate", "--seconds", "60", "--seed", "3", "--out", str(out)]) == 0
    if recovered:                          # no attachments: no empty attachment index
        data = out.read_bytes()
        (tmp_path / "cut.mcap").write_bytes(data[: len(data) * 3 // 4])
        assert recover_file(tmp_path / "cut.mcap", tmp_path / "fixed.mcap").raw_samples > 0
        out = tmp_path / "fixed.mcap"
    doctor(out)
