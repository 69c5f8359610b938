"""Wire-protocol parsers and encoders (spec 5): check values, resync, corruption, DBC."""

from __future__ import annotations

import struct
from pathlib import Path

import cantools
import pytest

from drivers.base import Frame
from drivers.framing import (AsciiParser, AutoParser, BinaryParser, DbcLayout, FrameError,
                             Lvdt53Layout, crc16_ccitt_false, encode_ascii, encode_binary,
                             encode_can, make_parser, nmea_checksum)

DBC = Path(__file__).resolve().parents[1] / "drivers" / "lvdt-adc.dbc"


def frames(n: int, start: int = 0) -> list[Frame]:
    return [Frame(((37 * k) % 4096, (101 * k + 5) % 4096, (7 * k + 4000) % 4096, k % 4096),
                  (start + k) % 65536, k % 16) for k in range(n)]


def feed_bytewise(parser, data: bytes) -> list[Frame]:
    out = []
    for i in range(len(data)):
        out += parser.feed(data[i:i + 1])
    return out


# -- check values from the spec -------------------------------------------------------------

def test_crc_check_value():
    assert crc16_ccitt_false(b"123456789") == 0x29B1


def test_binary_layout_matches_spec_table():
    f = Frame((1, 0x0FFF, 0x0123, 4095), 0xBEEF, 0x0A)
    b = encode_binary(f)
    assert len(b) == 15 and b[:2] == b"\xa5\x5a"
    assert struct.unpack("<HHHHHB", b[2:13]) == (0xBEEF, 1, 0x0FFF, 0x0123, 4095, 0x0A)
    assert int.from_bytes(b[13:15], "little") == crc16_ccitt_false(b[2:13])


def test_ascii_spec_example():
    line = encode_ascii(Frame((2048, 2051, 1999, 2100), 17, 0))
    assert line == b"$LVDT,17,2048,2051,1999,2100,0*3F\r\n"
    assert AsciiParser().feed(line) == [Frame((2048, 2051, 1999, 2100), 17, 0)]
    assert nmea_checksum(b"LVDT,17,2048,2051,1999,2100,0") == 0x3F


def test_can_worked_example():
    f = Frame((2048, 4095, 0, 1234), 7, 2)
    data = bytes.fromhex("00f8ff00204d0702")
    assert encode_can(f) == data
    assert Lvdt53Layout().decode(data) == f


def test_encoders_refuse_what_the_board_cannot_send():
    with pytest.raises(FrameError, match="c2 = 4096"):
        encode_binary(Frame((0, 4096, 0, 0), 0, 0))
    with pytest.raises(FrameError, match="reserved"):
        encode_ascii(Frame((0, 0, 0, 0), 0, 0x10))


# -- binary -----------------------------------------------------------------------------

def test_binary_roundtrip_in_any_chunking():
    fs = frames(50)
    data = b"".join(map(encode_binary, fs))
    assert BinaryParser().feed(data) == fs
    p = BinaryParser()
    assert feed_bytewise(p, data) == fs
    assert p.counts.bytes_skipped == 0 and p.counts.crc_errors == 0


def test_binary_starts_mid_frame():
    fs = frames(5)
    data = b"".join(map(encode_binary, fs))
    p = BinaryParser()
    assert p.feed(data[7:]) == fs[1:]
    assert p.counts.bytes_skipped == 8


def test_binary_crc_error_counted_and_skipped():
    fs = frames(3)
    bad = bytearray(encode_binary(fs[1]))
    bad[6] ^= 0x01
    p = BinaryParser()
    assert p.feed(encode_binary(fs[0]) + bytes(bad) + encode_binary(fs[2])) == [fs[0], fs[2]]
    assert p.counts.crc_errors == 1
    assert p.counts.bytes_skipped == 15


def test_false_sync_does_not_swallow_next_frame():
    """A5 5A in noise right before a good frame: its 15-byte window covers the good
    frame's start, fails the CRC, and the parser resyncs one byte later."""
    good = frames(2)
    data = b"\xa5\x5a\x01\x02" + encode_binary(good[0]) + b"\xa5\x5a" + encode_binary(good[1])
    p = BinaryParser()
    assert p.feed(data) == good
    assert p.counts.crc_errors == 2


def test_truncated_frame_then_good_frame():
    fs = frames(2)
    data = encode_binary(fs[0])[:9] + encode_binary(fs[1])
    p = BinaryParser()
    assert feed_bytewise(p, data) == [fs[1]]
    assert p.counts.bytes_skipped == 9


@pytest.mark.parametrize("field,value", [("count", 0x1000), ("status", 0x10)])
def test_binary_valid_crc_but_invalid_fields(field, value):
    counts = (1, value if field == "count" else 2, 3, 4)
    status = value if field == "status" else 0
    body = struct.pack("<HHHHHB", 9, *counts, status)
    raw = b"\xa5\x5a" + body + struct.pack("<H", crc16_ccitt_false(body))
    good = frames(1)[0]
    p = BinaryParser()
    assert p.feed(raw + encode_binary(good)) == [good]
    assert p.counts.invalid == 1 and p.counts.crc_errors == 0


def test_trailing_sync_half_kept_across_chunks():
    f = frames(1)[0]
    data = b"\x00\x01" + encode_binary(f)
    p = BinaryParser()
    assert p.feed(data[:3]) == []           # ends in A5
    assert p.feed(data[3:]) == [f]
    assert p.counts.bytes_skipped == 2


def test_reset_counts_the_dropped_tail():
    p = BinaryParser()
    p.feed(encode_binary(frames(1)[0])[:10])
    p.reset()
    assert p.counts.bytes_skipped == 10
    f = frames(1)[0]
    assert p.feed(encode_binary(f)) == [f]


# -- ASCII -------------------------------------------------------------------------------

def test_ascii_roundtrip_bytewise_and_mid_line_start():
    fs = frames(30)
    data = b"".join(map(encode_ascii, fs))
    assert feed_bytewise(AsciiParser(), data) == fs
    p = AsciiParser()
    assert p.feed(data[3:]) == fs[1:]
    assert p.counts.bytes_skipped == len(encode_ascii(fs[0])) - 3


def test_ascii_checksum_error():
    fs = frames(3)
    bad = encode_ascii(fs[1]).replace(b"LVDT,1,", b"LVDT,3,")
    p = AsciiParser()
    assert p.feed(encode_ascii(fs[0]) + bad + encode_ascii(fs[2])) == [fs[0], fs[2]]
    assert p.counts.crc_errors == 1


def test_ascii_cut_line_does_not_swallow_next():
    fs = frames(2)
    p = AsciiParser()
    assert p.feed(encode_ascii(fs[0])[:12] + encode_ascii(fs[1])) == [fs[1]]
    assert p.counts.invalid == 1


@pytest.mark.parametrize("body", [b"LVDT,1,4096,0,0,0,0", b"LVDT,1,0,0,0,0,16",
                                  b"LVDT,70000,0,0,0,0,0", b"LVDT,1,0,0,0,0", b"LVDT,1,-1,0,0,0,0",
                                  b"XYZ,1,0,0,0,0,0", b"LVDT,1, 2,0,0,0,0"])
def test_ascii_checksummed_but_invalid(body):
    line = b"$" + body + b"*%02X\r\n" % nmea_checksum(body)
    good = frames(1)[0]
    p = AsciiParser()
    assert p.feed(line + encode_ascii(good)) == [good]
    assert p.counts.invalid == 1 and p.counts.crc_errors == 0


@pytest.mark.parametrize("mangle", [lambda b: b.replace(b"*3F", b"*3f"),     # bit 5 of 'F'
                                    lambda b: b.replace(b"\r\n", b"\n")])
def test_ascii_only_exactly_as_specified(mangle):
    line = encode_ascii(Frame((2048, 2051, 1999, 2100), 17, 0))
    p = AsciiParser()
    assert p.feed(mangle(line)) == []
    assert p.counts.invalid == 1


def test_ascii_runaway_line_without_end():
    good = frames(1)[0]
    p = AsciiParser()
    assert p.feed(b"$LVDT," + b"1" * 100 + encode_ascii(good)) == [good]
    assert p.counts.invalid == 1


# -- auto ----------------------------------------------------------------------------------

@pytest.mark.parametrize("encode,name", [(encode_binary, "binary"), (encode_ascii, "ascii")])
def test_auto_detects_framing(encode, name):
    fs = frames(10)
    data = b"\x13\x37noise" + b"".join(map(encode, fs))
    p = AutoParser()
    assert p.detected is None
    assert feed_bytewise(p, data) == fs
    assert p.detected == name


def test_make_parser_names_framing():
    with pytest.raises(ValueError, match="'nmea'"):
        make_parser("nmea")


# -- CAN ------------------------------------------------------------------------------------

def test_builtin_layout_agrees_with_cantools_on_the_shipped_dbc():
    db = cantools.database.load_file(str(DBC))
    msg = db.get_message_by_frame_id(0x181)
    layout = Lvdt53Layout()
    for f in frames(200):
        ours = encode_can(f)
        theirs = msg.encode({"c1": f.counts[0], "c2": f.counts[1], "c3": f.counts[2],
                             "c4": f.counts[3], "seq": f.seq % 256, "status": f.status})
        assert ours == theirs
        assert layout.decode(theirs) == Frame(f.counts, f.seq % 256, f.status)
        d = msg.decode(ours)
        assert (d["c1"], d["c2"], d["c3"], d["c4"], d["seq"], d["status"]) == \
            (*f.counts, f.seq % 256, f.status)


def test_dbc_layout_of_shipped_file_matches_builtin():
    dbc = DbcLayout(DBC, frame_id=0x181)
    assert dbc.seq_modulus == 256
    for f in frames(50):
        data = encode_can(f)
        assert dbc.decode(data) == Lvdt53Layout().decode(data)


def test_builtin_layout_rejects_bad_frames():
    with pytest.raises(FrameError, match="7 instead of 8"):
        Lvdt53Layout().decode(bytes(7))
    with pytest.raises(FrameError, match="reserved"):
        Lvdt53Layout().decode(bytes(7) + b"\x20")


USER_DBC = """VERSION ""
NS_ :
BS_:
BU_: ADC DAQ
BO_ 1234 OTHER_BOARD: 8 ADC
 SG_ counter : 0|12@1+ (1,0) [0|4095] "" DAQ
 SG_ ch1 : 23|12@0+ (1,0) [0|4095] "" DAQ
 SG_ ch2 : 27|12@0+ (1,0) [0|4095] "" DAQ
 SG_ ch3 : 47|12@0+ (1,0) [0|4095] "" DAQ
 SG_ ch4 : 51|12@0+ (1,0) [0|4095] "" DAQ
 SG_ status : 12|4@1+ (1,0) [0|15] "" DAQ
"""


def test_user_dbc_with_another_layout(tmp_path):
    path = tmp_path / "other.dbc"
    path.write_text(USER_DBC)
    layout = DbcLayout(path, message="OTHER_BOARD",
                       signals={"c1": "ch1", "c2": "ch2", "c3": "ch3", "c4": "ch4",
                                "seq": "counter"})
    assert layout.frame_id == 1234 and layout.seq_modulus == 4096
    msg = cantools.database.load_file(str(path)).get_message_by_name("OTHER_BOARD")
    for f in frames(50, start=4070):
        f = Frame(f.counts, f.seq % 4096, f.status)
        data = msg.encode({"counter": f.seq, "ch1": f.counts[0], "ch2": f.counts[1],
                           "ch3": f.counts[2], "ch4": f.counts[3], "status": f.status})
        assert layout.decode(data) == f


def test_user_dbc_errors_name_what_is_missing(tmp_path):
    path = tmp_path / "other.dbc"
    path.write_text(USER_DBC)
    with pytest.raises(ValueError, match=r"lacks c1 \(signal 'c1'\)"):
        DbcLayout(path, frame_id=1234)
    with pytest.raises(ValueError, match="no frame id 0x181"):
        DbcLayout(path, frame_id=0x181)
    with pytest.raises(ValueError, match="signals.volts: not a field"):
        DbcLayout(path, frame_id=1234, signals={"volts": "ch1"})
    with pytest.raises(ValueError, match="cannot read DBC"):
        DbcLayout(tmp_path / "missing.dbc", frame_id=1234)
