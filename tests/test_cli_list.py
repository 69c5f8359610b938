"""What ``daqctl calib list`` prints over a realistic store (a file source, session
sources, the daemon's proposals, one superseded, four offsets moved, a long file name,
a refused version): every line within 80 columns without a terminal and on an 80x24
terminal under tmux, and nothing a technician needs lost on the way (the same facts as
``--json``)."""

from __future__ import annotations

import json
import shlex
import sys
import time

import pytest
from conftest import run_daqctl as run
from support import Tmux, write_proposal

from calib.model import OFFSETS
from calib.store import CalibrationStore

LONG_NAME = "bench-run-2026-12-22-after-re-shimming-lvdt3-with-the-new-bracket.csv"


def realistic_store(root, model) -> CalibrationStore:
    """v1 from a file, v2 from a session (d02 moved), v3 from one with all four offsets
    moved, v4 from a file with a long name, v5 and v6 proposals on d02 (v5 superseded),
    v7 one on S3, v8 refused (not valid JSON)."""
    s = CalibrationStore(root / "state")
    values = dict(model.as_dict())
    std = {n: 0.01 for n in OFFSETS}

    def write(change: dict[str, float], **kw) -> None:
        values.update({n: values[n] + d for n, d in change.items()})
        s.write(parameters=values, std=std, identified=list(OFFSETS), fit={"method": "ml"},
                **kw)

    (root / "minute.mcap").write_bytes(b"x" * 100)
    (root / LONG_NAME).write_bytes(b"y" * 100)
    write({}, data_files=[root / "minute.mcap"])
    write({"d02": 0.562}, session_id="20261222T034304Z")
    write({"d01": 0.012 * 10, "d02": 0.562, "d03": -0.020 * 10, "d04": 0.031 * 10},
          session_id="20261222T035012Z")
    write({"d03": 0.25}, data_files=[root / LONG_NAME])
    write_proposal(s, "d02", values["d02"] + 0.55, session_id="auto-20261222-040000-d02")
    write_proposal(s, "d02", values["d02"] + 0.60, session_id="auto-20261222-043323-d02")
    write_proposal(s, "S3", session_id="auto-20261222-050000-S3")
    write({"d04": 0.1}, session_id="20261222T051500Z", activate=False)
    s.path(8).write_text("{oops")
    return s


@pytest.fixture
def store(tmp_path, model, no_system_config) -> CalibrationStore:
    return realistic_store(tmp_path, model)


def _blocks(lines: list[str]) -> dict[str, str]:
    """Each version's lines (a row starts with its mark and version), words joined."""
    out: dict[str, str] = {}
    key = None
    for line in lines:
        if line[:1] in "* " and line[2:3] == "v":
            key = line[2:].split()[0]
            line = line[2:]                          # the mark: checked on its own
        if key is not None:
            out[key] = " ".join((out.get(key, "") + " " + line).split())
    return out


def _check_table(lines: list[str], store: CalibrationStore, width: int) -> None:
    """Every line within ``width``; each version's block says what --json says."""
    assert lines and max(len(line) for line in lines) <= width, "\n".join(lines)
    assert lines[0].split()[:4] == ["VERSION", "STATUS", "CREATED", "(UTC)"]
    assert "OFFSETS CHANGED" in " ".join(lines[:2])
    doc = json.loads(run_json(store))
    blocks = _blocks(lines)
    assert list(blocks) == [f"v{r['version']}" for r in doc["versions"]]
    for r in doc["versions"]:
        text = blocks[f"v{r['version']}"]
        assert text.startswith(f"v{r['version']} {r['status']}" + (": " if "error" in r else " "))
        assert (f"* v{r['version']} " in " ".join(lines)) == r["active"]
        if "error" in r:                     # the message whole, the store's folder left out
            assert text.endswith(r["error"].replace(f"{store.dir}/", "")), text
            continue
        created = r["created"]
        assert f" {created[:10]} {created[11:16]} {r['method']} " in text
        assert f" {'v' + str(r['parent']) if r['parent'] else '-'} " in text
        source = r["session_id"] or r["source"]
        shown = text.split()[6]
        assert shown == source or (shown.endswith("...") and source.startswith(shown[:-3])
                                   and not r["session_id"]), (shown, source)
        changed = r["changed_offsets"]                   # None: the parent is refused
        changes = [f"{n} {d:+.3f}" for n, d in (changed or {}).items()]
        assert text.endswith("?" if changed is None else " ".join(changes) if changes else
                             "(first)" if r["parent"] is None else "none"), text


def run_json(store: CalibrationStore) -> str:
    from daq.cli.main import main
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        main(["calib", "list", "--state-dir", str(store.state_dir), "--json"])
    return buf.getvalue()


def test_every_line_fits_80_columns_without_a_terminal(store, capsys):
    code, out, _ = run(capsys, "calib", "list", "--state-dir", store.state_dir)
    assert code == 1                                    # v8 refused
    lines = out.splitlines()
    _check_table(lines, store, 80)
    blocks = _blocks(lines)
    assert blocks["v3"].endswith("d01 +0.120 d02 +0.562 d03 -0.200 d04 +0.310")
    assert "bench-run-2026-12-22-..." in blocks["v4"]   # cut, not a session id
    assert "auto-20261222-043323-d02 d02 +0.600" in blocks["v6"]
    assert blocks["v8"].startswith("v8 refused: v0008.json: not valid JSON")


def test_json_is_unchanged(store, capsys):
    """The contract: every key as before, the source still ``session ID``."""
    doc = json.loads(run_json(store))
    assert doc["active"] == 4 and len(doc["versions"]) == 8
    assert set(doc["versions"][1]) == {
        "version", "active", "status", "created", "method", "loss", "source", "parent",
        "changed_offsets", "identified", "residual_rms_mm", "data_source", "session_id"}
    assert doc["versions"][1]["source"] == "session 20261222T034304Z"
    assert doc["versions"][3]["source"] == LONG_NAME
    assert doc["versions"][1]["created"].endswith("Z") and "T" in doc["versions"][1]["created"]
    assert set(doc["versions"][7]) == {"version", "active", "status", "error"}


@pytest.mark.parametrize("width", [80, 60])
def test_on_a_terminal_under_tmux(store, width):
    """On a terminal of 80x24 (and 60): the same facts, no line wrapped by the terminal
    (the screen's lines are the lines printed, each within the width)."""
    daqctl = shlex.quote(str(__import__("pathlib").Path(sys.executable).with_name("daqctl")))
    tmux = Tmux(width, 24, f"sh -c '{daqctl} calib list --state-dir "
                           f"{shlex.quote(str(store.state_dir))}; echo rc=$?; sleep 60'")
    try:
        deadline = time.monotonic() + 30
        while not any(line.startswith("rc=") for line in tmux.screen()):
            assert time.monotonic() < deadline, tmux.screen()
            time.sleep(0.1)
        screen = tmux.screen()
    finally:
        tmux.close()
    lines = screen[:next(i for i, line in enumerate(screen) if line.startswith("rc="))]
    assert screen[len(lines)] == "rc=1" and len(lines) <= 23
    _check_table([line.rstrip() for line in lines], store, width)


def test_the_columns_stay_when_the_active_version_is_refused(store, capsys):
    """The mark's column is there when only a refused version has the mark."""
    store.path(4).write_text("{oops")
    code, out, _ = run(capsys, "calib", "list", "--state-dir", store.state_dir)
    lines = out.splitlines()
    assert code == 1 and any(ln.startswith("* v4       refused: v0004.json: not valid JSON")
                             for ln in lines)
    _check_table(lines, store, 80)
