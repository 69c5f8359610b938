"""daqctl calib list / diff / rollback / report on real fits (issue 11's "done when"):
two versions from two sessions, the second after LVDT 3 moved."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import pytest
from conftest import run_daqctl as run

from calib.simulate import simulate
from calib.store import CalibrationStore
from daq.rawfile import write_csv, write_mcap

D03_MOVED = 98.3                                     # blueprint d03 is 97.0


@pytest.fixture(scope="module")
def two_versions(tmp_path_factory, model):
    """v1 from a session on the blueprint shoulder, v2 from one after d03 moved."""
    d = tmp_path_factory.mktemp("two")
    s1 = simulate(model, 90.0, seed=41)
    s2 = simulate(model, 90.0, seed=42, truth={"d03": D03_MOVED})
    write_mcap(d / "s1.mcap", s1.t_s, s1.counts, start_ns=1_765_000_000_000_000_000)
    write_csv(d / "s2.csv", s2.t_s, s2.counts)
    from daq.cli.main import main
    state = d / "state"
    for src in ("s1.mcap", "s2.csv"):
        assert main(["recalibrate", "--from", str(d / src), "--state-dir", str(state),
                     "--json"]) == 0
    return state


def test_list_has_a_header_the_active_mark_and_the_offsets_that_moved(two_versions, capsys,
                                                                      no_system_config):
    code, out, _ = run(capsys, "calib", "list", "--state-dir", two_versions)
    lines = out.splitlines()
    assert code == 0 and len(lines) == 3                 # one line each in 80 columns
    assert lines[0].split() == ["VERSION", "STATUS", "CREATED", "(UTC)", "METHOD", "PARENT",
                                "SOURCE", "OFFSETS", "CHANGED"]
    v1, v2 = lines[1].split(), lines[2].split()
    created = [json.loads(two_versions.joinpath("calibrations", f"v000{n}.json").read_text()
                          )["created"] for n in (1, 2)]
    assert v1[:2] == ["v1", "inactive"] and v1[2:] == [
        created[0][:10], created[0][11:16], "ml", "-", "s1.mcap", "(first)"]
    assert v2[:3] == ["*", "v2", "active"] and v2[3:8] == [
        created[1][:10], created[1][11:16], "ml", "v1", "s2.csv"]
    assert v2[8] == "d03" and abs(float(v2[9]) - (D03_MOVED - 97.0)) < 0.1 and len(v2) == 10
    assert max(len(line) for line in lines) <= 80
    code, out, _ = run(capsys, "calib", "list", "--state-dir", two_versions, "--json")
    doc = json.loads(out)
    assert doc["active"] == 2 and [r["version"] for r in doc["versions"]] == [1, 2]
    assert [(r["status"], r["active"]) for r in doc["versions"]] == [("inactive", False),
                                                                    ("active", True)]
    assert list(doc["versions"][1]["changed_offsets"]) == ["d03"]
    assert doc["versions"][1]["parent"] == 1 and doc["versions"][0]["changed_offsets"] == {}


def test_diff_names_d03_as_moved_with_both_provenances(two_versions, capsys, no_system_config):
    code, out, _ = run(capsys, "calib", "diff", "1", "v2", "--state-dir", two_versions, "--json")
    doc = json.loads(out)
    assert code == 0 and doc["moved"] == ["d03"]
    rows = {r["name"]: r for r in doc["parameters"]}
    assert len(rows) == 23                              # every parameter
    d03 = rows["d03"]
    assert abs(d03["change"] - (D03_MOVED - 97.0)) < 0.1 and d03["z"] > 3
    assert d03["sigma_combined"] == pytest.approx((d03["std_a"] ** 2 + d03["std_b"] ** 2) ** 0.5)
    assert rows["S1"]["sigma_combined"] is None and not rows["S1"]["moved"]   # fixed, equal
    assert doc["a"]["version"] == 1 and doc["b"]["version"] == 2
    assert doc["a"]["data_files"][0]["file"].endswith("s1.mcap")
    assert doc["b"]["data_files"][0]["file"].endswith("s2.csv") and doc["b"]["parent"] == 1
    for p in (doc["a"], doc["b"]):
        assert p["method"] == "ml" and p["host"] and p["user"] and p["software_version"]
    code, out, _ = run(capsys, "calib", "diff", "v1", "2", "--state-dir", two_versions)
    marked = [ln.split()[1] for ln in out.splitlines() if ln.startswith("!")]
    assert code == 0 and marked == ["d03"] and "moved (> 3 combined sigma, marked !): d03" in out


def test_diff_shows_changed_parameters_and_all_with_all(two_versions, capsys,
                                                         no_system_config):
    """Issue 18: the unchanged fixed parameters only with --all (v2 fitted S3 too: the
    moved d03 made it refit LVDT 3's gain)."""
    code, out, _ = run(capsys, "calib", "diff", "1", "2", "--state-dir", two_versions)
    names = [ln[2:].split()[0] for ln in out.splitlines()[3:-2]]
    assert code == 0 and names == ["d01", "d02", "d03", "d04", "S3"]
    assert out.splitlines()[-3].endswith("(model -> fit, v2)")
    assert out.splitlines()[-2] == "  (18 fixed parameters unchanged, not shown: --all shows them)"
    code, out, _ = run(capsys, "calib", "diff", "1", "2", "--all", "--state-dir", two_versions)
    names = [ln[2:].split()[0] for ln in out.splitlines()[3:-1]]
    assert code == 0 and len(names) == 23 and "not shown" not in out
    assert "  S1         3.7500     3.7500    +0.0000    fixed          (model)" in out


@pytest.fixture(scope="module")
def bench_then_none(tmp_path_factory, model):
    """v1 fitted with --gains S3=3.731, v2 from another session without --gains."""
    d = tmp_path_factory.mktemp("bench")
    for seed, name in ((44, "s1.csv"), (45, "s2.csv")):
        s = simulate(model, 60.0, seed=seed, truth={"S3": 3.731})
        write_csv(d / name, s.t_s, s.counts)
    from daq.cli.main import main
    state = d / "state"
    assert main(["recalibrate", "--from", str(d / "s1.csv"), "--state-dir", str(state),
                 "--gains", "S3=3.731", "--json"]) == 0
    assert main(["recalibrate", "--from", str(d / "s2.csv"), "--state-dir", str(state),
                 "--json"]) == 0
    return state


def test_a_bench_gain_stays_bench_in_the_next_version(bench_then_none, capsys,
                                                      no_system_config):
    """Issue 18's "done when": v2 records S3 as the bench gain given in v1, and says so."""
    capsys.readouterr()
    code, out, _ = run(capsys, "calib", "show", "2", "--state-dir", bench_then_none, "--json")
    doc = json.loads(out)
    assert code == 0 and doc["parameters"]["S3"] == 3.731 and doc["previous"] == 1
    assert doc["gains"] == {"S1": "model", "S2": "model", "S3": "bench", "S4": "model"}
    assert doc["gain_versions"] == {"S3": 1}
    code, out, _ = run(capsys, "calib", "show", "2", "--state-dir", bench_then_none)
    assert "  S3        3.7310  (bench, v1)" in out.splitlines()
    assert "  S1        3.7500  (model)" in out.splitlines()
    code, out, _ = run(capsys, "calib", "diff", "1", "2", "--state-dir", bench_then_none)
    assert ("  S3         3.7310     3.7310    +0.0000    fixed          (bench, v1)"
            in out.splitlines())                       # a bench gain is always shown
    code, out, _ = run(capsys, "calib", "diff", "1", "2", "--state-dir", bench_then_none,
                       "--json")
    s3 = {r["name"]: r for r in json.loads(out)["parameters"]}["S3"]
    assert (s3["source_a"], s3["source_b"], s3["unchanged"]) == ("bench, v1", "bench, v1",
                                                                 False)


def test_rollback_makes_v1_active_and_keeps_v2(two_versions, capsys, no_system_config,
                                               tmp_path):
    import shutil
    state = tmp_path / "state"
    shutil.copytree(two_versions, state)
    code, out, _ = run(capsys, "calib", "rollback", "--state-dir", state)
    assert code == 0 and out.strip() == ("active calibration: v1 (rolled back from v2, its "
                                         "parent; no version deleted)")
    store = CalibrationStore(state)
    assert store.active_version() == 1 and store.versions() == [1, 2]
    code, _, err = run(capsys, "calib", "rollback", "--state-dir", state)
    assert code == 1 and "v1 has no parent" in err
    code, out, _ = run(capsys, "calib", "activate", "v2", "--state-dir", state)
    assert code == 0 and out.strip() == "active calibration: v2 (was v1)"


def test_versions_as_2_or_v2_everywhere(two_versions, capsys, no_system_config):
    for v in ("2", "v2", "V2"):
        code, out, _ = run(capsys, "calib", "show", v, "--state-dir", two_versions, "--json")
        assert code == 0 and json.loads(out)["version"] == 2
    with pytest.raises(SystemExit):
        run(capsys, "calib", "show", "vx", "--state-dir", two_versions)
    assert "expected a version such as 2 or v2, got 'vx'" in capsys.readouterr().err


def _png(path: Path) -> tuple[int, int]:
    """A valid PNG with content: signature, IHDR CRC, decodable, not a blank canvas."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13
    ihdr = data[16:29]
    assert struct.unpack(">I", data[29:33])[0] == zlib.crc32(b"IHDR" + ihdr)
    width, height = struct.unpack(">II", ihdr[:8])
    import matplotlib.image
    pixels = matplotlib.image.imread(path)
    assert pixels.shape[:2] == (height, width)
    assert pixels[..., :3].std() > 0.02, f"{path} is blank"        # something was drawn
    return width, height


def test_report_writes_valid_plots_and_a_summary(two_versions, capsys, no_system_config,
                                                 tmp_path):
    from daq.cli.plots import FIGURES
    out = tmp_path / "rep"
    code, stdout, err = run(capsys, "calib", "report", "v2", "--out", out,
                            "--state-dir", two_versions)
    assert code == 0, err
    assert stdout.strip() == f"report of v2 written to {out / 'report.md'}"
    assert sorted(p.name for p in out.iterdir()) == sorted([*FIGURES, "report.md"])
    for name in FIGURES:
        w, h = _png(out / name)
        assert w >= 400 and h >= 300
    md = (out / "report.md").read_text()
    for name in FIGURES:
        assert f"]({name})" in md
    assert "# Calibration v2" in md and "parent: v1" in md and "s2.csv" in md
    assert "| d03 |" in md and "Held-out check" in md and "ratio" in md
    ratio = float(md.split("held out (predicted")[1].split(", ratio ")[1].split(" ")[0])
    assert 0.8 < ratio < 1.25                            # the fit does not fit noise
    assert "| the noise alone |" in md


def test_recalibrate_report_also_for_a_refused_fit(tmp_path, capsys, no_system_config, model):
    from daq.cli.plots import FIGURES
    s = simulate(model, 40.0, seed=43, truth={"d03": D03_MOVED})
    write_csv(tmp_path / "s.csv", s.t_s, s.counts)
    out = tmp_path / "why"
    code, stdout, err = run(capsys, "recalibrate", "--from", tmp_path / "s.csv",
                            "--state-dir", tmp_path / "state", "--max-condition", "1.01",
                            "--report", out)
    assert code == 1 and stdout == "" and len(err.strip().splitlines()) == 1
    assert "condition" in err and f"(report: {out / 'report.md'})" in err
    assert not (tmp_path / "state" / "calibrations").exists()   # nothing written
    md = (out / "report.md").read_text()
    assert md.startswith("# Refused recalibration") and "**refused** (gate `condition`)" in md
    for name in ("residuals_per_lvdt.png", "residuals_over_time.png", "poses.png"):
        assert name in FIGURES and _png(out / name)
    # an accepted fit names its version in the summary and the report
    code, stdout, _ = run(capsys, "recalibrate", "--from", tmp_path / "s.csv",
                          "--state-dir", tmp_path / "state", "--report", tmp_path / "ok")
    assert code == 0 and f"  report: {tmp_path / 'ok' / 'report.md'}" in stdout
    assert "v1" in (tmp_path / "ok" / "report.md").read_text()


def test_report_refuses_changed_data_and_says_how_to_get_matplotlib(two_versions, capsys,
                                                                   no_system_config, tmp_path,
                                                                   monkeypatch):
    import shutil
    state = tmp_path / "state"
    shutil.copytree(two_versions, state)
    rec = CalibrationStore(state).get(2)
    data = Path(rec.data_files[0]["file"])
    copy = tmp_path / "s2.csv"
    shutil.copy(data, copy)
    try:
        with open(data, "a") as f:
            f.write("# appended\n")
        code, _, err = run(capsys, "calib", "report", "2", "--out", tmp_path / "r",
                           "--state-dir", state)
        assert code == 1 and f"{data}: changed since v2 was fitted" in err
    finally:
        shutil.copy(copy, data)
    monkeypatch.setitem(__import__("sys").modules, "matplotlib", None)
    code, _, err = run(capsys, "calib", "report", "2", "--out", tmp_path / "r",
                       "--state-dir", state)
    assert code == 1 and "pip install 'shoulder-daq[report]'" in err


class _RefusingDaemon:
    """A real control socket whose daemon cannot load the calibration it is told to."""

    def __init__(self, path: Path, reply: bytes):
        import socket
        import threading
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.bind(str(path))
        self.sock.listen(1)
        self.reply = reply
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        conn, _ = self.sock.accept()
        with conn:
            conn.makefile("rb").readline()
            conn.sendall(self.reply)

    def close(self) -> None:
        self.thread.join(10)
        self.sock.close()


@pytest.mark.parametrize("reply, said", [
    (b'{"ok": false, "error": "reload: cannot load the active calibration: v0001.json: '
     b'cannot read: Permission denied; blueprint (no calibration yet) stays in force"}\n',
     "the running daemon could not load v1: reload: cannot load the active calibration: "),
    (b'{"ok": true, "result": {"version": null, "label": "blueprint"}}\n',
     "the running daemon did not take v1: it reports no calibration in force")])
def test_recalibrate_says_plainly_when_the_daemon_could_not_load_it(tmp_path, capsys, model,
                                                                    reply, said):
    s = simulate(model, 40.0, seed=44)
    write_csv(tmp_path / "s.csv", s.t_s, s.counts)
    (tmp_path / "run").mkdir()
    cfg = tmp_path / "daqd.toml"
    cfg.write_text(f'[paths]\nstate_dir = "{tmp_path / "state"}"\n'
                   f'runtime_dir = "{tmp_path / "run"}"\n')
    daemon = _RefusingDaemon(tmp_path / "run" / "daqd.sock", reply)
    try:
        code, out, err = run(capsys, "--config", cfg, "recalibrate", "--from",
                             tmp_path / "s.csv")
    finally:
        daemon.close()
    assert code == 0                                   # the version is written and active
    assert f"  {said}" in out and said in err and "warning" in err
    assert "told to reload" not in out
