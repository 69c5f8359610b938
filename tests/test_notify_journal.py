"""daq.daemon.journal: one journald line per event, a readable form on a terminal."""

from __future__ import annotations

import io
import logging
import os
import re

import pytest

from daq.daemon.journal import setup_logging, stderr_is_journal, syslog_priority


@pytest.fixture(autouse=True)
def restore_root_logger():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    root.setLevel(level)


def test_priorities():
    assert [syslog_priority(lv) for lv in (logging.DEBUG, logging.INFO, 25, logging.WARNING,
                                           logging.ERROR, logging.CRITICAL)] == [7, 6, 5, 4, 3, 2]


def test_journal_lines_are_prefixed_and_one_per_event():
    out = io.StringIO()
    setup_logging("DEBUG", journal=True, stream=out)
    log = logging.getLogger("daq.test")
    log.debug("d")
    log.info("two\nlines")
    log.warning("w")
    try:
        raise RuntimeError("bad\\thing")
    except RuntimeError:
        log.exception("failed")
    lines = out.getvalue().splitlines()
    assert lines[:3] == ["<7>daq.test: d", "<6>daq.test: two\\nlines", "<4>daq.test: w"]
    assert len(lines) == 4
    assert lines[3].startswith("<3>daq.test: failed\\nTraceback (most recent call last):\\n")
    assert lines[3].endswith("RuntimeError: bad\\\\thing")


def test_terminal_form_and_level():
    out = io.StringIO()
    setup_logging("WARNING", journal=False, stream=out)
    logging.getLogger("daq.test").info("hidden")
    logging.getLogger("daq.test").error("shown")
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} ERROR daq.test: shown\n",
                        out.getvalue())


def test_second_setup_replaces_the_first():
    a, b = io.StringIO(), io.StringIO()
    setup_logging("INFO", journal=True, stream=a)
    setup_logging("INFO", journal=True, stream=b)
    logging.getLogger("daq.test").info("once")
    assert a.getvalue() == "" and b.getvalue() == "<6>daq.test: once\n"


def test_unknown_level():
    with pytest.raises(ValueError, match="unknown log level 'LOUD'"):
        setup_logging("LOUD")


def test_journal_stream_detection(tmp_path, monkeypatch):
    with open(tmp_path / "f", "w") as f, open(tmp_path / "g", "w") as g:
        st = os.fstat(f.fileno())
        env = {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        assert stderr_is_journal(f, env)
        assert not stderr_is_journal(g, env)
        assert not stderr_is_journal(f, {})
        assert not stderr_is_journal(f, {"JOURNAL_STREAM": "garbage"})
        # auto-detection: the stream journald connected gets prefixed lines, others not
        monkeypatch.setenv("JOURNAL_STREAM", env["JOURNAL_STREAM"])
        setup_logging("INFO", stream=f)
        logging.getLogger("daq.test").info("to the journal")
        setup_logging("INFO", stream=g)
        logging.getLogger("daq.test").info("to a file")
    assert (tmp_path / "f").read_text() == "<6>daq.test: to the journal\n"
    assert (tmp_path / "g").read_text().endswith(" INFO daq.test: to a file\n")
    assert not stderr_is_journal(io.StringIO(), {"JOURNAL_STREAM": "1:2"})  # no fileno
