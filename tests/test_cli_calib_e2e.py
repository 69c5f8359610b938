"""daqctl recalibrate end to end: simulated sessions in, calibration versions out.

In-process through ``daq.cli.main.main`` (fast), plus a run of the real ``daqctl``
executable. Each fit is on one or two minutes of simulated hand motion.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from calib.model import PARAMETER_NAMES
from calib.simulate import TABLE1_TRUTH, simulate
from conftest import run_daqctl
from daq.rawfile import write_csv, write_mcap

DAQCTL = Path(sys.executable).with_name("daqctl")
OFFSETS = ["d01", "d02", "d03", "d04"]


pytestmark = pytest.mark.usefixtures("no_system_config")


def run(capsys, *argv):
    """daqctl in-process: (exit code, stdout, stderr)."""
    return run_daqctl(capsys, *argv)


def recalibrate_json(capsys, *argv) -> dict:
    code, out, err = run(capsys, "recalibrate", *argv, "--json")
    assert code == 0, err
    return json.loads(out)


def refused(capsys, state, *argv) -> str:
    code, out, err = run(capsys, "recalibrate", *argv, "--state-dir", state)
    assert code == 1 and out == "", (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert not list((state / "calibrations").glob("v*.json")) if (state / "calibrations").exists() \
        else True
    return lines[0]


@pytest.fixture(scope="module")
def replaced(tmp_path_factory, model):
    """Two minutes of motion after LVDT 3 was replaced (its offset moved to 100.7 mm)."""
    d = tmp_path_factory.mktemp("replaced")
    s = simulate(model, 120.0, seed=31, truth={"d03": 100.7})
    write_csv(d / "s.csv", s.t_s, s.counts)
    write_mcap(d / "s.mcap", s.t_s, s.counts, start_ns=1_765_000_000_000_000_000)
    return d


#: Spec section 4, as a JSON schema: what ``calib show --json`` and ``recalibrate --json``
#: must print (at least).
SPEC4 = {
    "type": "object",
    "required": ["version", "parameters", "std", "identified", "fit"],
    "properties": {
        "version": {"type": "integer", "minimum": 1},
        "parameters": {"type": "object", "required": list(PARAMETER_NAMES),
                       "additionalProperties": {"type": "number"}},
        "std": {"type": "object", "additionalProperties": {"type": "number", "minimum": 0}},
        "identified": {"type": "array", "items": {"enum": list(PARAMETER_NAMES)},
                       "minItems": 1, "uniqueItems": True},
        "fit": {"type": "object",
                "required": ["method", "samples", "poses_used", "residual_rms_mm",
                             "sigma_min", "condition", "iterations", "status"],
                "properties": {"method": {"enum": ["ml", "paper"]},
                               "samples": {"type": "integer"},
                               "poses_used": {"type": "integer"},
                               "residual_rms_mm": {"type": "number"},
                               "sigma_min": {"type": "number"},
                               "condition": {"type": "number"},
                               "iterations": {"type": "integer"},
                               "status": {"const": "converged"}}},
    },
}


def _within(doc: dict, truth: dict[str, float], k: float = 4.0) -> None:
    for name, value in truth.items():
        err = doc["parameters"][name] - value
        assert abs(err) < k * doc["std"][name], (name, doc["parameters"][name], value,
                                                 doc["std"][name])


def test_a_moved_offset_is_taken_as_a_replaced_lvdt_and_its_gain_fitted(tmp_path, capsys,
                                                                         replaced):
    doc = recalibrate_json(capsys, "--from", replaced / "s.mcap", "--state-dir", tmp_path)
    assert doc["identified"] == OFFSETS + ["S3"]
    assert doc["notes"][0].startswith("d03 moved by +3.")
    assert "LVDT 3 taken as replaced, so its gain was fitted too" in doc["notes"][0]
    _within(doc, {"d01": 97.0, "d02": 97.0, "d03": 100.7, "d04": 97.0, "S3": 3.75})
    assert doc["std"]["S3"] < 0.005 * 3.75


def test_replaced_sensor_recovered_and_stored(tmp_path, capsys, replaced, model):
    """With its bench gain given, only the offsets are fitted."""
    state = tmp_path / "state"
    doc = recalibrate_json(capsys, "--from", replaced / "s.mcap", "--gains", "S3=3.75",
                           "--state-dir", state)
    # the replaced sensor's offset is found, the others stay where they are
    _within(doc, {"d01": 97.0, "d02": 97.0, "d03": 100.7, "d04": 97.0})
    assert all(0 < doc["std"][n] < 0.05 for n in OFFSETS)
    # spec section 4: every parameter, std for the identified ones, the fit object
    assert doc["version"] == 1 and doc["identified"] == OFFSETS
    assert list(doc["parameters"]) == list(PARAMETER_NAMES)
    assert set(doc["std"]) == set(OFFSETS)
    assert {k: doc["parameters"][k] for k in ("S1", "S3", "A1x", "k1")} == {
        k: model.values[k] for k in ("S1", "S3", "A1x", "k1")}    # not fitted: unchanged
    fit = doc["fit"]
    for key in ("method", "samples", "poses_used", "residual_rms_mm", "sigma_min",
                "condition", "iterations", "status"):
        assert key in fit
    assert fit["method"] == "ml" and fit["status"] == "converged"
    assert fit["samples"] == fit["poses_used"] == 2400
    assert 0.12 < fit["residual_rms_mm"] < 0.18                   # ~ the 0.15 mm leg noise
    assert fit["consistency"]["flagged"] == 0
    import jsonschema
    jsonschema.validate(doc, SPEC4)
    assert set(doc["std"]) == set(doc["identified"])
    # what was printed is what was stored, and what calib show prints
    assert json.loads((state / "calibrations" / "v0001.json").read_text()) == doc
    code, out, _ = run(capsys, "calib", "show", "--state-dir", state, "--json")
    assert code == 0 and json.loads(out) == doc
    code, out, _ = run(capsys, "calib", "show", "1", "--state-dir", state, "--json")
    assert json.loads(out) == doc


@pytest.mark.parametrize("method", ["ml", "paper"])
def test_csv_and_mcap_give_the_same_calibration_to_the_last_digit(tmp_path, capsys, replaced,
                                                                  method):
    a = recalibrate_json(capsys, "--from", replaced / "s.csv", "--method", method,
                         "--params", "offsets,geometry", "--gains", "S3=3.75",
                         "--state-dir", tmp_path / "a")
    b = recalibrate_json(capsys, "--from", replaced / "s.mcap", "--method", method,
                         "--params", "offsets,geometry", "--gains", "S3=3.75",
                         "--state-dir", tmp_path / "b")
    assert a["parameters"] == b["parameters"]
    assert a["std"] == b["std"]
    for key in ("residual_rms_mm", "sigma_min", "condition", "iterations", "poses",
                "consistency"):
        assert a["fit"][key] == b["fit"][key]
    assert a["fit"].get("pose_indices") == b["fit"].get("pose_indices")
    assert (a["fit"]["data"]["format"], b["fit"]["data"]["format"]) == ("csv", "mcap")


def test_summary_names_old_and_new_values(tmp_path, capsys, replaced):
    state = tmp_path / "state"
    code, out, err = run(capsys, "recalibrate", "--from", replaced / "s.csv",
                         "--state-dir", state)
    assert code == 0, err
    assert out.startswith(f"calibration v1 written to {state}/calibrations/v0001.json "
                          "(active; first calibration)")
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("d03"))
    old, new = (float(x) for x in line.split()[1:4:2])
    assert old == 97.0 and abs(new - 100.7) < 0.1 and "+-" in line
    for words in ("residual RMS", "sigma_min", "condition", "chi-square", "sensor agreement",
                  "poses: all 2400 samples (method default), 2400 used"):
        assert words in out


def test_second_version_starts_from_the_active_one_and_rolls_back(tmp_path, capsys,
                                                                    replaced):
    state = tmp_path / "state"
    v1 = recalibrate_json(capsys, "--from", replaced / "s.csv", "--state-dir", state)
    v2 = recalibrate_json(capsys, "--from", replaced / "s.csv", "--params", "geometry",
                          "--state-dir", state)
    assert v2["version"] == 2 and v2["previous"] == 1
    assert v2["fit"]["started_from_version"] == 1
    assert {n: v2["parameters"][n] for n in OFFSETS} == {n: v1["parameters"][n] for n in OFFSETS}
    assert v2["identified"] == ["A1x", "A2x", "A2y"]
    code, out, _ = run(capsys, "calib", "list", "--state-dir", state, "--json")
    listing = json.loads(out)
    assert listing["active"] == 2 and [r["version"] for r in listing["versions"]] == [1, 2]
    code, out, _ = run(capsys, "calib", "activate", "1", "--state-dir", state)
    assert code == 0 and out.strip() == "active calibration: v1 (was v2)"
    code, out, _ = run(capsys, "calib", "show", "--state-dir", state, "--json")
    assert json.loads(out) == v1
    code, out, _ = run(capsys, "calib", "list", "--state-dir", state)
    lines = out.splitlines()                             # a header row, then the versions
    assert lines[0].split()[0] == "VERSION"
    assert lines[1].startswith("* v1 ") and lines[2].startswith("  v2 ")


def test_bench_gain_of_a_replaced_lvdt(tmp_path, capsys, model):
    s = simulate(model, 90.0, seed=32, truth={"d03": 99.1, "S3": 3.6})
    p = tmp_path / "s.csv"
    write_csv(p, s.t_s, s.counts)
    state = tmp_path / "state"
    doc = recalibrate_json(capsys, "--from", p, "--gains", "S3=3.6", "--state-dir", state)
    assert doc["parameters"]["S3"] == 3.6 and doc["parameters"]["S1"] == 3.75
    assert doc["notes"] == ["bench gains given with --gains: S3 = 3.6 mm/V"]
    _within(doc, {"d03": 99.1})
    # the same data with the blueprint gain given (3.75, 4 % off): the fit converges but
    # cannot make the sensors agree (ML chi-square), so no version is written
    line = refused(capsys, tmp_path / "other", "--from", p, "--gains", "S3=3.75")
    assert "fit refused: chi-square test failed" in line
    assert "singles out LVDT 3: most likely LVDT 3's gain" in line
    gain = float(line.split("(about ")[1].split(" mm/V")[0])
    assert abs(gain - 3.6) < 0.03                  # the test sizes the gain error too
    # with no gain given, the 4 % gain error moves every offset: no single LVDT looks
    # replaced, and the per-sensor test names the gain
    line = refused(capsys, tmp_path / "auto", "--from", p)
    assert "singles out LVDT 3: most likely LVDT 3's gain" in line


def test_a_gain_far_from_the_model_is_refused_naming_it(tmp_path, capsys, replaced):
    """A typing error (37.31 for 3.731) is refused before any fit, naming the gain;
    ``--force gain`` accepts a sensor of another type, and the version records it."""
    line = refused(capsys, tmp_path / "a", "--from", replaced / "s.csv", "--gains", "S3=37.31")
    assert "gain refused: S3 = 37.31 mm/V is 895 % above the model's 3.75" in line
    line = refused(capsys, tmp_path / "a", "--from", replaced / "s.csv", "--gains", "S2=3.5")
    assert "S2 = 3.5 mm/V is 7 % below the model's 3.75" in line


def test_a_small_gain_error_is_refused_naming_the_lvdt_and_can_be_fitted(tmp_path, capsys,
                                                                          model):
    """0.8 % off on LVDT 3: the chi-square still passes, the per-sensor test does not."""
    s = simulate(model, 120.0, seed=34, truth={"d03": 98.2, "S3": 3.72})
    p = tmp_path / "s.csv"
    write_csv(p, s.t_s, s.counts)
    line = refused(capsys, tmp_path / "a", "--from", p, "--gains", "S3=3.75")
    assert ("fit refused: the per-sensor test singles out LVDT 3: most likely LVDT 3's "
            "gain: the data say -0.") in line
    fitted = recalibrate_json(capsys, "--from", p, "--params", "offsets,S3",
                              "--state-dir", tmp_path / "b")
    _within(fitted, {"S3": 3.72, "d03": 98.2, "d01": 97.0})
    assert fitted["notes"] == []
    replaced = recalibrate_json(capsys, "--from", p, "--replaced", "3",
                                "--state-dir", tmp_path / "c")
    assert replaced["identified"] == ["d01", "d02", "d03", "d04", "S3"]
    _within(replaced, {"S3": 3.72, "d03": 98.2, "d01": 97.0, "d02": 97.0, "d04": 97.0})


def test_ill_conditioned_fit_is_refused(tmp_path, capsys, replaced):
    """Offsets, gains, geometry and k together: lengths scale freely (rank deficient)."""
    lines = (replaced / "s.csv").read_text().splitlines()
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines[:401]) + "\n")                 # 20 s
    line = refused(capsys, tmp_path / "state", "--from", short,
                   "--params", "offsets,gains,geometry,k")
    assert "ill-conditioned" in line and "condition" in line
    cond = float(line.split("condition ")[-1].split(",")[0])
    assert cond > 1e4
    assert line.endswith("; no version written")


def test_condition_limit_is_an_option(tmp_path, capsys, replaced):
    line = refused(capsys, tmp_path / "state", "--from", replaced / "s.csv",
                   "--max-condition", "2")
    assert "fit refused: ill-conditioned: condition number" in line
    assert "above the limit 2 " in line


def test_a_fit_that_does_not_converge_is_refused(tmp_path, capsys, replaced):
    """Gains off by a factor of 3.75: the paper's Gauss-Newton cannot reach a fit, or
    reaches one that leaves the sensors disagreeing; either way no version."""
    line = refused(capsys, tmp_path / "state", "--from", replaced / "s.csv",
                   "--method", "paper", "--gains", "1,1,1,1", "--force", "gain")
    assert line.startswith(f"daqctl: {replaced / 's.csv'}: fit ")
    assert ("fit failed" in line or "disagreeing" in line) and "condition" in line


def test_paper_method_and_selected_poses(tmp_path, capsys, model):
    """The issue's command on Table 1 truth: 450 samples spread over five minutes."""
    s = simulate(model, 300.0, seed=33, truth=TABLE1_TRUTH)
    idx = np.linspace(0, len(s.t_s) - 1, 450).round().astype(int)
    p = tmp_path / "t1.csv"
    write_csv(p, s.t_s[idx], s.counts[idx])
    doc = recalibrate_json(capsys, "--from", p, "--params", "offsets,geometry", "--method",
                           "paper", "--poses", "all", "--state-dir", tmp_path / "a")
    assert doc["fit"]["method"] == "paper" and doc["fit"]["poses"].startswith("all 450")
    _within(doc, TABLE1_TRUTH)
    sel = recalibrate_json(capsys, "--from", p, "--params", "offsets,geometry", "--poses",
                           "60", "--state-dir", tmp_path / "b")
    assert sel["fit"]["poses_used"] == 60 and "60 of 450 samples selected" in sel["fit"]["poses"]
    _within(sel, TABLE1_TRUTH)


def test_identifiability_command(tmp_path, capsys, replaced):
    code, out, err = run(capsys, "calib", "identifiability", "--from", replaced / "s.mcap",
                         "--params", "offsets,geometry", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["parameters"] == OFFSETS + ["A1x", "A2x", "A2y"]
    assert doc["condition"] > 1 and doc["sigma_min"] > 0 and doc["method"] == "ml"
    assert set(doc["std"]) == set(doc["parameters"])
    code, out, _ = run(capsys, "calib", "identifiability", "--from", replaced / "s.csv",
                       "--params", "offsets,k", "--method", "paper")
    assert code == 0 and "sigma_min (eq. 12)" in out and "condition (eq. 14)" in out
    code, out, err = run(capsys, "calib", "identifiability", "--from", replaced / "s.csv",
                         "--json")                       # --params defaults to offsets,
    assert code == 0, err                                # as for recalibrate
    assert json.loads(out)["parameters"] == OFFSETS


class _FakeDaemon:
    """A real AF_UNIX control socket that answers a request line with ok: v1 in force."""

    def __init__(self, path: Path):
        self.requests: list[dict] = []
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.bind(str(path))
        self.sock.listen(1)
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        conn, _ = self.sock.accept()
        with conn:
            line = conn.makefile("rb").readline()
            self.requests.append(json.loads(line))
            conn.sendall(b'{"ok": true, "result": {"version": 1, "label": "v1", "in_force": true}}\n')

    def close(self) -> None:
        self.thread.join(10)
        self.sock.close()


def test_a_running_daemon_is_told_to_reload(tmp_path, capsys, replaced):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    cfg = tmp_path / "daqd.toml"
    cfg.write_text('[paths]\nstate_dir = "state"\nruntime_dir = "run"\n')
    daemon = _FakeDaemon(run_dir / "daqd.sock")
    try:
        code, out, err = run(capsys, "--config", cfg, "recalibrate", "--from",
                             replaced / "s.csv")
    finally:
        daemon.close()
    assert code == 0, err
    assert daemon.requests == [{"cmd": "reload"}]
    assert "the running daemon was told to reload" in out
    assert (tmp_path / "state" / "calibrations" / "v0001.json").exists()
    # a stale socket (no daemon) is no reason to fail
    code, out, err = run(capsys, "--config", cfg, "recalibrate", "--from", replaced / "s.csv")
    assert code == 0 and "told to reload" not in out


def test_the_real_executable(tmp_path):
    cfg = tmp_path / "daqd.toml"                       # hermetic: an empty configuration
    cfg.write_text("")
    env = {**os.environ, "DAQD_CONFIG": str(cfg)}
    sim = subprocess.run([DAQCTL, "simulate", "--seconds", "60", "--out", tmp_path / "s.mcap",
                          "--truth", "d02=95.5", "--seed", "3"], capture_output=True,
                         text=True, env=env, timeout=120)
    assert sim.returncode == 0, sim.stderr
    rc = subprocess.run([DAQCTL, "recalibrate", "--from", tmp_path / "s.mcap", "--state-dir",
                         tmp_path / "state", "--json"], capture_output=True, text=True,
                        env=env, timeout=300)
    assert rc.returncode == 0, rc.stderr
    doc = json.loads(rc.stdout)
    _within(doc, {"d02": 95.5, "d03": 97.0})
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,c1,c2,c3,c4\n0,1,2,3,4\n0.05,1,2,3\n")
    rc = subprocess.run([DAQCTL, "recalibrate", "--from", bad, "--state-dir",
                         tmp_path / "state"], capture_output=True, text=True, env=env,
                        timeout=120)
    assert rc.returncode == 1 and rc.stdout == ""
    assert rc.stderr == f"daqctl: {bad}: line 3: expected 5 columns (t_s,c1,c2,c3,c4), got 4\n"


def test_a_refused_fit_leaves_the_active_version_alone(tmp_path, capsys, replaced, sim_dead):
    state = tmp_path / "state"
    v1 = recalibrate_json(capsys, "--from", replaced / "s.csv", "--state-dir", state)
    before = (state / "calibrations" / "active").read_bytes()
    for argv in (["--from", sim_dead], ["--from", replaced / "s.csv", "--max-condition", "2"]):
        code, out, err = run(capsys, "recalibrate", *argv, "--state-dir", state)
        assert code == 1 and out == "" and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in (state / "calibrations").iterdir()) == [
        "active", "store-id", "v0001.json"]
    assert (state / "calibrations" / "active").read_bytes() == before
    code, out, _ = run(capsys, "calib", "show", "--state-dir", state, "--json")
    assert json.loads(out) == v1


@pytest.fixture
def sim_dead(tmp_path, replaced):
    lines = (replaced / "s.csv").read_text().splitlines()
    rows = [ln.split(",") for ln in lines[1:]]
    p = tmp_path / "dead.csv"
    p.write_text("\n".join([lines[0]] + [",".join(r[:4] + ["0"]) for r in rows]) + "\n")
    return p


def test_activate_tells_the_daemon_too(tmp_path, capsys, model):
    from calib.store import CalibrationStore
    (tmp_path / "run").mkdir()
    cfg = tmp_path / "daqd.toml"
    cfg.write_text('[paths]\nstate_dir = "state"\nruntime_dir = "run"\n')
    store = CalibrationStore(tmp_path / "state")
    for d03 in (100.0, 101.0):
        store.write(parameters=model.with_values({"d03": d03}).as_dict(), std={},
                    identified=["d03"])
    daemon = _FakeDaemon(tmp_path / "run" / "daqd.sock")
    try:
        code, out, _ = run(capsys, "--config", cfg, "calib", "activate", "1")
    finally:
        daemon.close()
    assert code == 0 and daemon.requests == [{"cmd": "reload"}]
    assert out.strip() == ("active calibration: v1 (was v2); the running daemon was told to "
                           "reload: v1 in force")
    assert store.active_version() == 1


def test_glitches_are_excluded_by_default_and_kept_with_a_linear_loss(tmp_path, capsys,
                                                                      model):
    """1 % of samples with a spike of 300 counts on LVDT 2."""
    s = simulate(model, 120.0, seed=5, truth={"d03": 100.7})
    c = s.counts.copy()
    idx = np.random.default_rng(0).choice(len(c), 24, replace=False)
    c[idx, 1] = np.clip(c[idx, 1] + 300, 0, 4094)
    p = tmp_path / "glitchy.csv"
    write_csv(p, s.t_s, c)
    code, out, err = run(capsys, "recalibrate", "--from", p, "--state-dir", tmp_path / "a",
                         "--loss", "linear", "--json")
    assert code == 0
    n_flagged = int(err.split(": ")[-1].split(" samples disagree")[0])
    assert 20 <= n_flagged <= 24 and "(glitches?)" in err    # a spike can hide in a pose
    linear = json.loads(out)
    robust = recalibrate_json(capsys, "--from", p, "--state-dir", tmp_path / "b")
    assert robust["fit"]["loss"] == "soft_l1"
    excluded = robust["fit"]["excluded_indices"]
    assert set(excluded) <= set(idx.tolist()) and len(excluded) >= 20
    assert any(f"{len(excluded)} samples beyond 5 sigma were excluded" in n
               for n in robust["notes"])
    truth = {"d01": 97.0, "d02": 97.0, "d03": 100.7, "d04": 97.0}
    worst = {k: max(abs(d["parameters"][n] - v) / d["std"][n] for n, v in truth.items())
             for k, d in (("linear", linear), ("robust", robust))}
    assert worst["robust"] < worst["linear"]
    _within(robust, truth)


def test_a_noisier_board_is_kept_with_honest_deviations(tmp_path, capsys, model):
    """55 mV of A/D noise where the model says 40: no sensor stands out, so the fit is
    kept, its deviations scaled as if the model had said 55 mV, and a warning says so."""
    s = simulate(model, 120.0, seed=35, truth={"d03": 100.7}, noise_V_rms=0.055)
    p = tmp_path / "noisy.csv"
    write_csv(p, s.t_s, s.counts)
    code, out, err = run(capsys, "recalibrate", "--from", p, "--state-dir", tmp_path / "a",
                         "--gains", "S3=3.75", "--json")
    assert code == 0 and "taken to be noisier than 40 mV" in err
    assert "(set [adc] noise_V_rms in the model file to the board's noise)" in err
    scaled = json.loads(out)
    assert any("standard deviations are scaled by 1.3" in n for n in scaled["notes"])
    from importlib import resources
    text = resources.files("calib").joinpath("data/reference-shoulder.toml").read_text()
    m55 = tmp_path / "noisy-board.toml"
    m55.write_text(text.replace("noise_V_rms = 0.040", "noise_V_rms = 0.055"))
    told = recalibrate_json(capsys, "--from", p, "--model", m55, "--gains", "S3=3.75",
                            "--state-dir", tmp_path / "b")
    assert told["notes"] == ["bench gains given with --gains: S3 = 3.75 mm/V"]
    for n in OFFSETS:
        assert scaled["std"][n] == pytest.approx(told["std"][n], rel=0.1)
        assert scaled["parameters"][n] == pytest.approx(told["parameters"][n], abs=0.01)
    # far noisier than modelled (twice): refused, with the same advice
    s = simulate(model, 60.0, seed=35, truth={"d03": 100.7}, noise_V_rms=0.09)
    write_csv(p, s.t_s, s.counts)
    line = refused(capsys, tmp_path / "c", "--from", p)
    assert "chi-square test failed" in line and "set [adc] noise_V_rms" in line


def test_a_truncated_session_is_fitted_up_to_the_cut(tmp_path, capsys, replaced):
    data = (replaced / "s.mcap").read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: len(data) * 3 // 4])
    code, out, err = run(capsys, "recalibrate", "--from", cut, "--state-dir", tmp_path / "s",
                         "--json")
    assert code == 0
    assert err.startswith(f"daqctl: warning: {cut}: MCAP truncated at byte ")
    doc = json.loads(out)
    assert 1200 < doc["fit"]["data"]["samples_in_file"] < 2400
    assert any("MCAP truncated" in n for n in doc["notes"])
    _within(doc, {"d03": 100.7})


def test_indices_in_the_fit_are_rows_of_the_file(tmp_path, capsys, replaced):
    """Clipped samples are left out before the fit; reported indices still name file rows."""
    lines = (replaced / "s.csv").read_text().splitlines()
    rows = [ln.split(",") for ln in lines[1:]]
    for k in range(0, 40, 4):                    # ten samples with LVDT 2 at the rail
        rows[k][2] = "4095"
    rows[101][3] = str(min(int(rows[101][3]) + 400, 4094))   # a glitch at row 101
    p = tmp_path / "s.csv"
    p.write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    doc = recalibrate_json(capsys, "--from", p, "--state-dir", tmp_path / "a")
    assert doc["fit"]["data"]["samples_usable"] == 2390
    assert doc["fit"]["flagged"]["samples"] == [101]
    sel = recalibrate_json(capsys, "--from", p, "--poses", "200", "--state-dir", tmp_path / "b")
    assert not set(sel["fit"]["pose_indices"]) & set(range(0, 40, 4))
    assert len(set(sel["fit"]["pose_indices"])) == 200


def test_dry_run_fits_and_writes_nothing(tmp_path, capsys, replaced):
    state = tmp_path / "state"
    code, out, err = run(capsys, "recalibrate", "--from", replaced / "s.csv", "--dry-run",
                         "--state-dir", state)
    assert code == 0, err
    assert out.startswith("calibration not written (--dry-run); it would be v1 "
                          "(first calibration)")
    assert not state.exists()
    draft = recalibrate_json(capsys, "--from", replaced / "s.csv", "--dry-run",
                             "--state-dir", state)
    real = recalibrate_json(capsys, "--from", replaced / "s.csv", "--state-dir", state)
    assert draft["version"] == real["version"] == 1
    assert draft["parameters"] == real["parameters"] and draft["std"] == real["std"]
    assert sorted(p.name for p in (state / "calibrations").iterdir()) == [
        "active", "store-id", "v0001.json"]


def test_a_base_off_the_blueprint_is_suggested(tmp_path, capsys, model):
    """Table 1 geometry (A off the blueprint by 0.2-0.3 mm), offsets fitted alone: the
    per-sensor tests see it as a small gain error; the advice names the geometry too."""
    s = simulate(model, 150.0, seed=9, truth=TABLE1_TRUTH)
    p = tmp_path / "t1.csv"
    write_csv(p, s.t_s, s.counts)
    code, out, err = run(capsys, "recalibrate", "--from", p, "--state-dir", tmp_path / "a")
    assert "try --params offsets,geometry" in err
    both = recalibrate_json(capsys, "--from", p, "--params", "offsets,geometry",
                            "--state-dir", tmp_path / "b")
    assert both["notes"] == []
    _within(both, TABLE1_TRUTH)


def test_a_fit_on_few_poses_that_misses_the_rest_is_refused(tmp_path, capsys, model):
    """The paper's 50 selected poses of a two-minute session: the fit converges but
    leaves many of the 2400 samples beyond 5 sigma; on every sample it is fine."""
    s = simulate(model, 120.0, seed=212, truth=TABLE1_TRUTH)
    p = tmp_path / "t1.csv"
    write_csv(p, s.t_s, s.counts)
    line = refused(capsys, tmp_path / "a", "--from", p, "--method", "paper",
                   "--params", "offsets,geometry")
    assert "fit refused: the fitted model leaves the LVDTs disagreeing" in line
    assert "samples: try --poses all" in line
    doc = recalibrate_json(capsys, "--from", p, "--method", "paper", "--params",
                           "offsets,geometry", "--poses", "all", "--state-dir", tmp_path / "b")
    assert doc["fit"]["consistency"]["flagged"] == 0
    _within(doc, TABLE1_TRUTH)
