"""Raw-sample files: CSV (spec 2) and MCAP (spec 3) in, bad input named by file and line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from calib.simulate import simulate
from daq.rawfile import (RAW_TOPIC, RawFileError, detect_format, read_csv,
                         read_mcap, read_raw, write_csv, write_mcap)
from daq.schemas import TOPICS

START_NS = 1_765_000_000_123_000_000


@pytest.fixture(scope="module")
def session(model):
    return simulate(model, 30.0, seed=5)


def _one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


# -- CSV -------------------------------------------------------------------------------

def test_csv_round_trip(tmp_path, session):
    p = tmp_path / "s.csv"
    write_csv(p, session.t_s, session.counts, comment="two\nlines")
    raw = read_raw(p)
    assert raw.format == "csv" and raw.source == str(p)
    assert raw.counts.dtype == np.int64 and raw.counts.shape == session.counts.shape
    np.testing.assert_array_equal(raw.counts, session.counts)
    np.testing.assert_allclose(raw.t_s, session.t_s, atol=1e-6)
    assert raw.seq is None and raw.status is None and raw.warnings == ()
    assert p.read_text().startswith("# two\n# lines\nt_s,c1,c2,c3,c4\n")


def test_csv_comments_blank_lines_and_optional_columns(tmp_path):
    p = tmp_path / "bench.csv"
    p.write_text("# bench logger\n\nt_s,c1,c2,c3,c4,seq,status\n"
                 "0.000,2051,1987,2210,1899,7,0\n# a note\n0.050,2052,1988,2209,1901,8,4\n\n")
    raw = read_csv(p)
    np.testing.assert_array_equal(raw.counts, [[2051, 1987, 2210, 1899],
                                               [2052, 1988, 2209, 1901]])
    np.testing.assert_array_equal(raw.seq, [7, 8])
    np.testing.assert_array_equal(raw.status, [0, 4])
    np.testing.assert_array_equal(raw.t_s, [0.0, 0.05])


def test_csv_from_a_spreadsheet_export(tmp_path):
    """A byte-order mark, CRLF line ends and spaces around fields are not errors."""
    p = tmp_path / "excel.csv"
    p.write_bytes(b"\xef\xbb\xbft_s, c1, c2, c3, c4\r\n0.0, 1, 2, 3, 4\r\n0.05, 5, 6, 7, 8\r\n")
    raw = read_csv(p)
    np.testing.assert_array_equal(raw.counts, [[1, 2, 3, 4], [5, 6, 7, 8]])


def test_csv_quoted_fields_and_repeated_times(tmp_path):
    """A quoting exporter, and a logger whose clock ticks slower than it samples."""
    p = tmp_path / "quoted.csv"
    p.write_text('"t_s","c1","c2","c3","c4"\n0.000,1,2,3,4\n0.000,5,6,7,8\n0.001,9,9,9,9\n')
    raw = read_csv(p)
    np.testing.assert_array_equal(raw.t_s, [0.0, 0.0, 0.001])
    assert raw.counts[1].tolist() == [5, 6, 7, 8]


def test_csv_columns_in_another_order(tmp_path):
    p = tmp_path / "o.csv"
    p.write_text("c4,c3,c2,c1,t_s\n1,2,3,4,0.5\n")
    raw = read_csv(p)
    np.testing.assert_array_equal(raw.counts, [[4, 3, 2, 1]])
    assert raw.t_s[0] == 0.5


HEADER = "t_s,c1,c2,c3,c4\n"
GOOD = "0.000,2051,1987,2210,1899\n"


@pytest.mark.parametrize("body, line, words", [
    (HEADER + GOOD + "0.050,2052,1988,2209\n", 3, "expected 5 columns"),
    (HEADER + GOOD + "0.050,2052,1988,2209,1901,5\n", 3, "expected 5 columns"),
    (HEADER + GOOD + "0.050,2052,19x8,2209,1901\n", 3, "c2 = '19x8' is not an integer"),
    (HEADER + GOOD + "0.050,2052,1988.5,2209,1901\n", 3, "is not an integer"),
    (HEADER + GOOD + "0.050,2052,1988,4096,1901\n", 3, "c3 = 4096 is outside"),
    (HEADER + GOOD + "0.050,-1,1988,2209,1901\n", 3, "c1 = -1 is outside"),
    (HEADER + GOOD + "0.100,1,1,1,1\n0.050,2052,1988,2209,1901\n", 4, "time goes backwards"),
    (HEADER + "abc,1,2,3,4\n", 2, "t_s = 'abc' is not a number"),
    (HEADER + "nan,1,2,3,4\n", 2, "not a finite number"),
    ("# no header here\n" + GOOD, 2, "missing header"),
    ("t_s,c1,c2,c3\n" + GOOD, 1, "lacks column(s) c4"),
    ("t_s,c1,c2,c3,c4,temp\n0,1,2,3,4,5\n", 1, "unknown column 'temp'"),
    ("# only a comment\n", 2, "missing header"),
    (HEADER + "0,1,2,3,4,x\n".replace(",x", ""), None, None),   # a good file, for contrast
])
def test_csv_bad_rows_are_named_by_line(tmp_path, body, line, words):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    if line is None:
        assert len(read_raw(p)) == 1
        return
    with pytest.raises(RawFileError) as exc:
        read_raw(p)
    msg = _one_line(exc)
    assert msg.startswith(f"{p}: line {line}: "), msg
    assert words in msg


def test_csv_without_samples_and_binary_garbage(tmp_path):
    p = tmp_path / "empty.csv"
    p.write_text(HEADER)
    with pytest.raises(RawFileError, match="no samples after the header"):
        read_raw(p)
    g = tmp_path / "garbage.csv"
    g.write_bytes(b"t_s,c1,c2,c3,c4\n\xff\xfe\x00\x01")
    with pytest.raises(RawFileError) as exc:
        read_raw(g)
    assert f"{g}: line 2: not UTF-8" in _one_line(exc)


def test_missing_file(tmp_path):
    with pytest.raises(RawFileError, match="cannot read"):
        read_raw(tmp_path / "nope.csv")


# -- MCAP ------------------------------------------------------------------------------

@pytest.fixture
def mcap_file(tmp_path, session):
    p = tmp_path / "s.mcap"
    write_mcap(p, session.t_s, session.counts, start_ns=START_NS, chunk_size=4096)
    return p


def test_mcap_round_trip_equals_csv(tmp_path, session, mcap_file):
    c = tmp_path / "s.csv"
    write_csv(c, session.t_s, session.counts)
    a, b = read_raw(c), read_raw(mcap_file)
    assert b.format == "mcap" and b.start_ns == START_NS and b.warnings == ()
    np.testing.assert_array_equal(a.counts, b.counts)
    np.testing.assert_array_equal(a.t_s, b.t_s)
    np.testing.assert_array_equal(b.seq, np.arange(len(session.t_s)))
    np.testing.assert_array_equal(b.status, np.zeros(len(session.t_s)))


def test_mcap_read_back_by_the_seeking_reader(mcap_file, session):
    """An independent path (summary, index, chunk decoding by the library) agrees."""
    import jsonschema

    with open(mcap_file, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(session.t_s)
        (channel,) = summary.channels.values()
        schema = summary.schemas[channel.schema_id]
        assert (channel.topic, channel.message_encoding) == (RAW_TOPIC, "json")
        assert schema.encoding == "jsonschema"
        raw_schema = TOPICS[RAW_TOPIC].schema               # the daemon's, as the spec's
        assert json.loads(schema.data) == raw_schema and schema.name == "daq.LvdtRaw"
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        times, counts = [], []
        for _, _, msg in reader.iter_messages(topics=[RAW_TOPIC]):
            doc = json.loads(msg.data)
            jsonschema.validate(doc, raw_schema)
            times.append(msg.log_time)
            counts.append(doc["counts"])
    np.testing.assert_array_equal(counts, session.counts)
    np.testing.assert_array_equal(np.array(times) - START_NS,
                                  np.rint(session.t_s * 1e9).astype(np.int64))


def test_mcap_named_csv_is_still_mcap(tmp_path, mcap_file):
    p = tmp_path / "looks-like.csv"
    p.write_bytes(mcap_file.read_bytes())
    assert detect_format(p) == "mcap"
    assert read_raw(p).format == "mcap"


def test_truncated_mcap_is_read_up_to_the_cut(tmp_path, mcap_file, session):
    data = mcap_file.read_bytes()
    seen = set()
    for cut in (len(data) - 1, len(data) * 2 // 3, len(data) // 3):
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        raw = read_mcap(p)
        assert 0 < len(raw) <= len(session.t_s)
        np.testing.assert_array_equal(raw.counts, session.counts[:len(raw)])
        assert len(raw.warnings) == 1 and "truncated" in raw.warnings[0]
        assert str(p) in raw.warnings[0]
        seen.add(len(raw))
    assert len(seen) == 3             # cuts at different places keep different prefixes


def test_truncated_before_any_sample(tmp_path, mcap_file):
    p = tmp_path / "short.mcap"
    p.write_bytes(mcap_file.read_bytes()[:60])
    with pytest.raises(RawFileError) as exc:
        read_raw(p)
    assert str(p) in _one_line(exc) and "no complete /lvdt/raw message" in str(exc.value)


def test_garbage_and_corrupt_mcap(tmp_path, mcap_file):
    g = tmp_path / "garbage.mcap"
    g.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(RawFileError) as exc:
        read_raw(g)
    assert _one_line(exc) == f"{g}: not an MCAP file (bad magic bytes)"

    with open(mcap_file, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    middle = chunks[len(chunks) // 2]
    data = bytearray(mcap_file.read_bytes())
    data[middle.chunk_start_offset + middle.chunk_length // 2] ^= 0xFF   # inside the data
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RawFileError) as exc:
        read_raw(bad)
    line = _one_line(exc)
    assert line.startswith(f"{bad}: damaged chunk at byte {middle.chunk_start_offset} ")
    assert "CRC mismatch" in line and " message(s) lost" in line


def _write_custom(path, topic="/lvdt/raw", encoding="json", payloads=()):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel(topic, encoding, sid)
        for i, payload in enumerate(payloads):
            w.add_message(cid, log_time=START_NS + i * 50_000_000, publish_time=0,
                          data=payload)
        w.finish()


def test_mcap_without_raw_channel(tmp_path):
    p = tmp_path / "other.mcap"
    _write_custom(p, topic="/camera", payloads=[b"{}"])
    with pytest.raises(RawFileError) as exc:
        read_raw(p)
    assert _one_line(exc) == f"{p}: no /lvdt/raw channel (topics found: /camera)"


def test_mcap_wrong_message_encoding(tmp_path):
    p = tmp_path / "cdr.mcap"
    _write_custom(p, encoding="cdr", payloads=[b"\x00"])
    with pytest.raises(RawFileError, match="message encoding 'cdr', expected 'json'"):
        read_raw(p)


@pytest.mark.parametrize("payload, words", [
    (b"{not json", "not valid JSON"),
    (b"[1, 2]", "expected a JSON object"),
    (b'{"seq": 3, "counts": [1, 2, 3]}', "key counts: expected 4 integers"),
    (b'{"seq": 3, "counts": [1, 2, 3, 5000]}', "key counts"),
    (b'{"seq": 3, "counts": [1, 2, 3, 4.5]}', "key counts"),
    (b'{"counts": [1, 2, 3, 4]}', "key seq"),
    (b'{"seq": 3, "counts": [1, 2, 3, 4], "status": 300}', "key status"),
    # JSON booleans, negatives and numbers beyond int64 (numpy would take them silently)
    (b'{"seq": 3, "counts": [1, 2, true, 4]}', "key counts"),
    (b'{"seq": true, "counts": [1, 2, 3, 4]}', "key seq"),
    (b'{"seq": 3, "counts": [1, 2, 3, 4], "status": false}', "key status"),
    (b'{"seq": -1, "counts": [1, 2, 3, 4]}', "key seq"),
    (b'{"seq": 3, "counts": [1, 2, 3, -4]}', "key counts"),
    (b'{"seq": 99999999999999999999, "counts": [1, 2, 3, 4]}', "key seq"),
])
def test_mcap_bad_message_named_by_index_and_log_time(tmp_path, payload, words):
    good = json.dumps({"seq": 0, "counts": [1, 2, 3, 4]}).encode()
    p = tmp_path / "msg.mcap"
    _write_custom(p, payloads=[good, good, payload, good])
    with pytest.raises(RawFileError) as exc:
        read_raw(p)
    msg = _one_line(exc)
    assert msg.startswith(f"{p}: message 2 of /lvdt/raw (log time {START_NS + 100_000_000} ns)")
    assert words in msg


def test_mcap_status_and_log_time_order(tmp_path):
    msgs = [{"seq": 1, "counts": [1, 2, 3, 4], "status": 0},
            {"seq": 0, "counts": [5, 6, 7, 8], "status": 2}]
    p = tmp_path / "order.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel(RAW_TOPIC, "json", w.register_schema("x", "jsonschema", b"{}"))
        w.add_message(cid, log_time=START_NS + 50_000_000, publish_time=0,
                      data=json.dumps(msgs[0]).encode())
        w.add_message(cid, log_time=START_NS, publish_time=0, data=json.dumps(msgs[1]).encode())
        w.finish()
    raw = read_raw(p)
    np.testing.assert_array_equal(raw.seq, [0, 1])              # ordered by log time
    np.testing.assert_array_equal(raw.status, [2, 0])
    np.testing.assert_array_equal(raw.t_s, [0.0, 0.05])


def test_mcap_status_in_some_messages_only(tmp_path):
    """Messages without a status (or with null) read as status 0 once any has one."""
    msgs = [{"seq": 0, "counts": [1, 2, 3, 4]}, {"seq": 1, "counts": [5, 6, 7, 8], "status": 4},
            {"seq": 2, "counts": [9, 10, 11, 12], "status": None}]
    p = tmp_path / "status.mcap"
    _write_custom(p, payloads=[json.dumps(m).encode() for m in msgs])
    raw = read_raw(p)
    np.testing.assert_array_equal(raw.status, [0, 4, 0])
    np.testing.assert_array_equal(raw.counts, [m["counts"] for m in msgs])
    np.testing.assert_array_equal(raw.seq, [0, 1, 2])


@pytest.mark.parametrize("layout", [
    '{{"seq":{s},"counts":[{a},{b},{c},{d}],"status":{st},"gap":0,'
    '"arrival":{{"sec":1765000000,"nsec":5{s}}}}}',                # daqd's raw message
    '{{"counts": [{a}, {b}, {c}, {d}], "note": "v2 x1", "seq": {s}}}',  # digits in a string
    '{{"seq": {s}, "counts": [{a}, {b}, {c}, {d}], "status": {st}, "t": 1.5e3}}',
])
def test_mcap_messages_of_one_layout_read_as_each_alone(tmp_path, layout):
    """Messages laid out alike are read at once; the numbers are each message's own."""
    rng = np.random.default_rng(3)
    rows = [(int(s), *map(int, rng.integers(0, 4096, 4)), int(rng.integers(0, 256)))
            for s in rng.permutation(300) * 1000]
    payloads = [layout.format(s=s, a=a, b=b, c=c, d=d, st=st).encode()
                for s, a, b, c, d, st in rows]
    p = tmp_path / "layout.mcap"
    _write_custom(p, payloads=payloads)
    raw = read_raw(p)
    docs = [json.loads(x) for x in payloads]
    np.testing.assert_array_equal(raw.counts, [d["counts"] for d in docs])
    np.testing.assert_array_equal(raw.seq, [d["seq"] for d in docs])
    if "status" in docs[0]:
        np.testing.assert_array_equal(raw.status, [d["status"] for d in docs])
    else:
        assert raw.status is None


def test_mcap_message_with_a_leading_zero_is_refused_by_name(tmp_path):
    """Not JSON although laid out like the others: named, never read as 7."""
    good = b'{"seq": 1, "counts": [1, 2, 3, 4]}'
    p = tmp_path / "zero.mcap"
    _write_custom(p, payloads=[good, good, b'{"seq": 1, "counts": [1, 2, 07, 4]}', good])
    with pytest.raises(RawFileError, match="message 2 of /lvdt/raw .*not valid JSON"):
        read_raw(p)


def test_writers_check_their_arguments(tmp_path):
    with pytest.raises(ValueError, match="counts must be integers"):
        write_csv(tmp_path / "x.csv", [0.0], [[1, 2, 3, 4096]])
    with pytest.raises(ValueError, match="never decrease"):
        write_mcap(tmp_path / "x.mcap", [0.1, 0.0], [[1, 2, 3, 4]] * 2, start_ns=0)
    assert not list(tmp_path.iterdir())


def test_parts_of_a_split_session_merge_in_log_time_order(tmp_path, session):
    from daq.rawfile import read_parts
    n = len(session.t_s)
    half = n // 2
    a, b = tmp_path / "p1.mcap", tmp_path / "p2.mcap"
    write_mcap(a, session.t_s[:half], session.counts[:half], start_ns=START_NS)
    t2 = session.t_s[half:] - session.t_s[half]
    start_b = START_NS + int(round(session.t_s[half] * 1e9))
    write_mcap(b, t2, session.counts[half:], start_ns=start_b, seq=np.arange(half, n))
    raw = read_parts([b, a])                       # any order: log time decides
    np.testing.assert_array_equal(raw.counts, session.counts)
    np.testing.assert_array_equal(raw.seq, np.arange(n))
    np.testing.assert_allclose(raw.t_s, session.t_s, atol=1e-9)
    assert raw.source == f"{b},{a}" and raw.start_ns == START_NS
    c = tmp_path / "p.csv"
    write_csv(c, session.t_s, session.counts)
    with pytest.raises(RawFileError, match="a part of a split session must be MCAP"):
        read_parts([a, c])
