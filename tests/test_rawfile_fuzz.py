"""Damaged files never crash the readers: either samples that are valid, or a RawFileError.

A traceback in ``daqctl recalibrate`` is a failure of its own, so any byte sequence,
any cut and any flipped byte of a good file must end in one of those two.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calib.model import default_model
from calib.simulate import simulate
from daq.rawfile import RawFileError, read_raw, write_csv, write_mcap

SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    d = tmp_path_factory.mktemp("good")
    s = simulate(default_model(), 10.0, seed=51)
    write_csv(d / "s.csv", s.t_s, s.counts)
    write_mcap(d / "s.mcap", s.t_s, s.counts, start_ns=1_765_000_000_000_000_000,
               chunk_size=1024)
    return (d / "s.csv").read_bytes(), (d / "s.mcap").read_bytes(), s


def _read(path):
    try:
        raw = read_raw(path)
    except RawFileError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
        return None
    assert raw.counts.dtype == np.int64 and raw.counts.shape == (len(raw), 4)
    assert raw.counts.min() >= 0 and raw.counts.max() <= 4095
    assert raw.t_s.shape == (len(raw),) and np.all(np.isfinite(raw.t_s))
    assert np.all(np.diff(raw.t_s) >= 0)
    return raw


@SETTINGS
@given(data=st.binary(max_size=400), suffix=st.sampled_from([".csv", ".mcap", ".dat"]))
def test_any_bytes(tmp_path, data, suffix):
    p = tmp_path / f"x{suffix}"
    p.write_bytes(data)
    _read(p)


@SETTINGS
@given(cut=st.integers(min_value=0), flips=st.lists(st.tuples(st.integers(min_value=0),
                                                               st.integers(1, 255)),
                                                     max_size=3))
def test_cut_and_flipped_mcap(tmp_path, good, cut, flips):
    _, data, sim = good
    b = bytearray(data[: cut % (len(data) + 1)])
    for pos, x in flips:
        if b:
            b[pos % len(b)] ^= x
    p = tmp_path / "x.mcap"
    p.write_bytes(bytes(b))
    raw = _read(p)
    if raw is not None and not flips:                  # a clean cut keeps a true prefix
        np.testing.assert_array_equal(raw.counts, sim.counts[:len(raw)])


@SETTINGS
@given(line=st.integers(min_value=0), text=st.text(max_size=30))
def test_a_csv_line_replaced_by_anything(tmp_path, good, line, text):
    data, _, sim = good
    lines = data.decode().splitlines()
    k = line % len(lines)
    lines[k] = text.replace("\n", " ").replace("\r", " ")
    p = tmp_path / "x.csv"
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    _read(p)


def test_a_huge_length_field_is_corruption_not_a_crash(tmp_path, good):
    """Found by the fuzz test: a chunk's data length flipped to ~2**63 made the MCAP
    library try to read (allocate) that much: OverflowError or MemoryError."""
    from mcap.reader import make_reader
    _, data, _ = good
    with open(tmp_path / "x", "wb") as f:
        f.write(data)
    with open(tmp_path / "x", "rb") as f:
        first = make_reader(f).get_summary().chunk_indexes[0]
    # opcode 1 + record length 8, then start/end time 8+8, size 8, crc 4, "zstd" 4+4
    field = first.chunk_start_offset + 9 + 28 + 8
    for top in (0x80, 0x01):
        b = bytearray(data)
        b[field + 7] ^= top
        p = tmp_path / f"huge{top}.mcap"
        p.write_bytes(bytes(b))
        with pytest.raises(RawFileError, match="damaged chunk at byte|truncated"):
            read_raw(p)
