"""daqctl calib list / diff / rollback / report on real fits (issue 11's "done when"):
two versions from two sessions, the second after LVDT 3 moved."""

from __future__ import annotations

import json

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
    from daq.cli import main
    state = d / "state"
    for src in ("s1.mcap", "s2.csv"):
        assert main(["recalibrate", "--from", str(d / src), "--state-dir", str(state),
                     "--json"]) == 0
    return state


def test_list_has_a_header_the_active_mark_and_the_offsets_that_moved(two_versions, capsys,
                                                                      no_system_config):
    code, out, _ = run(capsys, "calib", "list", "--state-dir", two_versions)
    lines = out.splitlines()
    assert code == 0 and len(lines) == 3
    assert lines[0].split() == ["VERSION", "CREATED", "METHOD", "SOURCE", "PARENT", "OFFSETS",
                                "CHANGED"]
    v1, v2 = lines[1].split(), lines[2].split()
    assert v1[0] == "v1" and v1[2:] == ["ml", "s1.mcap", "-", "(first)"]
    assert v2[:2] == ["*", "v2"] and v2[3:6] == ["ml", "s2.csv", "v1"]
    assert v2[6] == "d03" and abs(float(v2[7]) - (D03_MOVED - 97.0)) < 0.1 and len(v2) == 8
    code, out, _ = run(capsys, "calib", "list", "--state-dir", two_versions, "--json")
    doc = json.loads(out)
    assert doc["active"] == 2 and [r["version"] for r in doc["versions"]] == [1, 2]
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
