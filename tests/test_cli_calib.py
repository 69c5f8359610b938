"""daqctl recalibrate / calib / simulate: argument handling and bad input (no fit needed).

Every refusal is one line on stderr, exit code 1, no traceback and no version written.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.simulate import simulate
from conftest import run_daqctl
from daq.cli.main import main
from daq.rawfile import write_csv, write_mcap


@pytest.fixture(scope="module")
def sim(model):
    return simulate(model, 60.0, seed=21, truth={"d03": 100.7})


@pytest.fixture
def state(tmp_path):
    return tmp_path / "state"


pytestmark = pytest.mark.usefixtures("no_system_config")


def run(capsys, *argv):
    """daqctl in-process: (exit code, stdout, stderr)."""
    return run_daqctl(capsys, *argv)


def refused(capsys, state, *argv) -> str:
    """Run a command that must refuse: exit 1, one stderr line, no version written."""
    code, out, err = run(capsys, *argv)
    assert code == 1, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("daqctl: "), err
    assert "Traceback" not in err
    assert not (state / "calibrations").exists() or not list(
        (state / "calibrations").glob("v*.json"))
    return lines[0]


def test_malformed_csv_names_file_and_line(tmp_path, capsys, state, sim):
    p = tmp_path / "s.csv"
    write_csv(p, sim.t_s, sim.counts)
    lines = p.read_text().splitlines()
    lines[40] = lines[40] + ",17"
    p.write_text("\n".join(lines) + "\n")
    line = refused(capsys, state, "recalibrate", "--from", p, "--state-dir", state)
    assert line == f"daqctl: {p}: line 41: expected 5 columns (t_s,c1,c2,c3,c4), got 6"


def test_truncated_header_and_garbage_mcap(tmp_path, capsys, state, sim):
    good = tmp_path / "good.mcap"
    write_mcap(good, sim.t_s, sim.counts, start_ns=0)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[:50])
    line = refused(capsys, state, "recalibrate", "--from", cut, "--state-dir", state)
    assert f"{cut}: truncated MCAP with no complete /lvdt/raw message" in line
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 1000)
    line = refused(capsys, state, "recalibrate", "--from", junk, "--state-dir", state)
    assert line == f"daqctl: {junk}: not an MCAP file (bad magic bytes)"
    line = refused(capsys, state, "recalibrate", "--from", tmp_path / "none.csv",
                   "--state-dir", state)
    assert "none.csv: cannot read: No such file or directory" in line


def test_dead_channel_is_refused_naming_the_lvdt(tmp_path, capsys, state, sim):
    c = sim.counts.copy()
    c[:, 1] = 2100
    p = tmp_path / "dead.csv"
    write_csv(p, sim.t_s, c)
    line = refused(capsys, state, "recalibrate", "--from", p, "--state-dir", state)
    assert f"{p}: refused: LVDT 2 is dead: all 1200 samples within 0 counts" in line


def test_saturated_and_stuck_channels(tmp_path, capsys, state, sim):
    c = sim.counts.copy()
    c[::5, 0] = 4095
    p = tmp_path / "sat.mcap"
    write_mcap(p, sim.t_s, c, start_ns=0)
    line = refused(capsys, state, "recalibrate", "--from", p, "--state-dir", state)
    assert "LVDT 1 is saturated: 20.0 % of samples at 0 or 4095" in line
    c = sim.counts.copy()
    c[:600, 3] = 3000
    write_mcap(p, sim.t_s, c, start_ns=0)
    line = refused(capsys, state, "recalibrate", "--from", p, "--state-dir", state)
    assert "LVDT 4 is stuck: 50.0 % of samples read exactly 3000 counts" in line


def test_fault_bits_from_an_mcap_session(tmp_path, capsys, state, sim):
    status = np.zeros(len(sim.t_s), dtype=np.int64)
    status[::10] = 0b1000
    p = tmp_path / "fault.mcap"
    write_mcap(p, sim.t_s, sim.counts, start_ns=0, status=status)
    line = refused(capsys, state, "recalibrate", "--from", p, "--state-dir", state)
    assert "LVDT 4 reports a fault (status bit 3) in 10.0 % of samples" in line


def test_too_few_poses(tmp_path, capsys, state, sim):
    p = tmp_path / "short.csv"
    write_csv(p, sim.t_s[:12], sim.counts[:12])
    line = refused(capsys, state, "recalibrate", "--from", p, "--params", "offsets,geometry",
                   "--state-dir", state)
    assert "too few samples: 12 usable, need at least 17 for 7 parameters" in line
    p = tmp_path / "ok.csv"
    write_csv(p, sim.t_s, sim.counts)
    line = refused(capsys, state, "recalibrate", "--from", p, "--poses", "5",
                   "--state-dir", state)
    assert "cannot fit: poses=5: too few poses for 4 parameters (need at least 14)" in line
    line = refused(capsys, state, "recalibrate", "--from", p, "--poses", "5000",
                   "--state-dir", state)
    assert "cannot fit: poses=5000: only 1200 usable samples" in line


@pytest.mark.parametrize("args, words", [
    (["--params", "offsets,d07"], "--params: unknown parameter 'd07'"),
    (["--gains", "3.75,3.75"], "--gains: expected four gains S1,S2,S3,S4"),
    (["--gains", "3.75,x,3.75,3.75"], "--gains: S2 = 'x' is not a number"),
    (["--gains", "S3=-1"], "--gains: S3 = -1 must be a positive number"),
    (["--gains", "S5=3.7"], "--gains: item 'S5=3.7': expected S1..S4=VALUE"),
    (["--gains", "S2=0.01", "--force", "gain"],
     "gains: S2 = 0.01 mm/V is not within a factor of 10 of the model's 3.75 mm/V"),
    (["--model", "/nonexistent/model.toml"], "/nonexistent/model.toml: cannot read model file"),
    (["--method", "paper", "--loss", "huber"], "cannot fit: loss='huber' needs method='ml'"),
])
def test_bad_options_are_one_line(tmp_path, capsys, state, sim, args, words):
    p = tmp_path / "ok.csv"
    write_csv(p, sim.t_s, sim.counts)
    line = refused(capsys, state, "recalibrate", "--from", p, "--state-dir", state, *args)
    assert words in line


def test_bad_model_key_is_named(tmp_path, capsys, state, sim):
    m = tmp_path / "m.toml"
    m.write_text("[sensors]\ngain_mm_per_V = [3.75, 3.75, 3.75]\n")
    p = tmp_path / "ok.csv"
    write_csv(p, sim.t_s, sim.counts)
    line = refused(capsys, state, "recalibrate", "--from", p, "--model", m,
                   "--state-dir", state)
    assert f"{m}: " in line and "key" in line


@pytest.mark.parametrize("args", [["--poses", "0"], ["--poses", "some"],
                                  ["--method", "magic"], ["--loss", "cauchy"]])
def test_usage_errors_exit_2(tmp_path, capsys, args):
    with pytest.raises(SystemExit) as exc:
        main(["recalibrate", "--from", str(tmp_path / "x.csv"), *args])
    assert exc.value.code == 2
    assert "Traceback" not in capsys.readouterr().err


def test_show_and_list_without_calibrations(capsys, state):
    state.mkdir()                  # a state directory without one (a missing one: refused)
    line = refused(capsys, state, "calib", "show", "--state-dir", state)
    assert line == f"daqctl: {state}/calibrations: no active calibration (run daqctl recalibrate)"
    line = refused(capsys, state, "calib", "show", "3", "--state-dir", state)
    assert "v0003.json: no calibration version 3 (no versions yet)" in line
    code, out, _ = run(capsys, "calib", "list", "--state-dir", state, "--json")
    assert code == 0 and json.loads(out) == {"active": None, "versions": []}
    line = refused(capsys, state, "calib", "activate", "2", "--state-dir", state)
    assert "no calibration version 2" in line


def test_state_dir_from_the_config(tmp_path, capsys, model):
    cfg = tmp_path / "daqd.toml"
    cfg.write_text('[paths]\nstate_dir = "st"\nruntime_dir = "run"\n')
    from calib.store import CalibrationStore
    CalibrationStore(tmp_path / "st").write(parameters=model.as_dict(), std={},
                                            identified=["d01"])
    code, out, _ = run(capsys, "--config", cfg, "calib", "show", "--json")
    assert code == 0 and json.loads(out)["version"] == 1


def test_simulate_writes_csv_and_mcap_with_the_same_samples(tmp_path, capsys):
    from daq.rawfile import read_raw
    code, out, _ = run(capsys, "simulate", "--seconds", "10", "--out", tmp_path / "a.csv",
                       "--truth", "d03=100.7,S3=3.731", "--seed", "4")
    assert code == 0 and "wrote 200 samples (10 s at 20 Hz)" in out
    assert "truth: d03=100.7,S3=3.731; seed 4" in out
    code, _, _ = run(capsys, "simulate", "--seconds", "10", "--out", tmp_path / "a.mcap",
                     "--truth", "d03=100.7,S3=3.731", "--seed", "4")
    a, b = read_raw(tmp_path / "a.csv"), read_raw(tmp_path / "a.mcap")
    np.testing.assert_array_equal(a.counts, b.counts)
    np.testing.assert_array_equal(a.t_s, b.t_s)
    assert b.start_ns > 1_700_000_000 * 10**9                  # a wall-clock log time


def test_simulate_bad_arguments(tmp_path, capsys, state):
    line = refused(capsys, state, "simulate", "--seconds", "5", "--out", tmp_path / "a.txt")
    assert "expected a file name ending in .csv or .mcap" in line
    line = refused(capsys, state, "simulate", "--seconds", "5", "--out", tmp_path / "a.csv",
                   "--truth", "d03=abc")
    assert "--truth: truth item 'd03=abc': 'abc' is not a number" in line
    line = refused(capsys, state, "simulate", "--seconds", "5", "--out", tmp_path / "a.csv",
                   "--truth", "q9=1")
    assert "unknown parameter 'q9'" in line
    line = refused(capsys, state, "simulate", "--seconds", "0.01", "--out", tmp_path / "a.csv")
    assert "shorter than one sample" in line
    line = refused(capsys, state, "simulate", "--seconds", "1", "--out",
                   tmp_path / "no" / "such" / "dir" / "a.mcap")
    assert line.endswith("a.mcap: cannot write: No such file or directory")


def test_list_shows_an_unreadable_version_and_fails(tmp_path, capsys, model):
    from calib.store import CalibrationStore
    store = CalibrationStore(tmp_path)
    for _ in range(2):
        store.write(parameters=model.as_dict(), std={}, identified=["d01"])
    store.path(1).write_text("{oops")
    code, out, _ = run(capsys, "calib", "list", "--state-dir", tmp_path)
    lines = out.splitlines()
    assert code == 1 and lines[0].split() == ["VERSION", "STATUS", "CREATED", "(UTC)", "METHOD",
                                              "PARENT", "SOURCE", "OFFSETS", "CHANGED"]
    assert lines[1].split()[:3] == ["v1", "refused:", "v0001.json:"]    # in the store named
    message = " ".join(" ".join(lines[1:-1]).split())           # folded, under itself
    assert f"{store.path(1).name}: not valid JSON (truncated or damaged;" in message
    assert all(ln.startswith(" " * 20) for ln in lines[2:-1]) and len(lines) >= 3
    assert lines[-1].startswith("* v2 ") and lines[-1].split()[-3:] == ["v1", "-", "?"]
    code, out, _ = run(capsys, "calib", "list", "--state-dir", tmp_path, "--json")
    doc = json.loads(out)
    assert code == 1 and "error" in doc["versions"][0] and doc["active"] == 2
    assert [r["status"] for r in doc["versions"]] == ["refused", "active"]


def test_a_damaged_active_pointer_is_named_and_repaired_by_activate(tmp_path, capsys, model):
    from calib.store import CalibrationStore
    store = CalibrationStore(tmp_path)
    store.write(parameters=model.as_dict(), std={}, identified=["d01"])
    (store.dir / "active").write_text("v00x1.json")
    code, _, err = run(capsys, "calib", "show", "--state-dir", tmp_path)
    assert code == 1 and "active: does not name a version file" in err
    assert "daqctl calib activate VERSION" in err
    code, out, _ = run(capsys, "calib", "activate", "1", "--state-dir", tmp_path)
    assert code == 0 and out.strip() == "active calibration: v1 (was unreadable)"
    store.path(1).unlink()
    code, _, err = run(capsys, "calib", "show", "--state-dir", tmp_path)
    assert code == 1 and err.startswith("daqctl: active calibration: ")
    assert "no calibration version 1" in err
