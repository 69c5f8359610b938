"""Property: random garbage between valid frames, fed in random chunks, yields every
valid frame once, in order, and nothing else.

The garbage is drawn without the framing's start byte (``A5`` for binary, ``$`` for
ASCII). Garbage that may hold a start byte can legitimately contain or complete a
valid frame (noise that *is* a frame is indistinguishable from one), so the
property could not be "nothing else" for it; corrupted frames (which do contain
start bytes) are covered by the example tests and by the emulator tests.
"""

from __future__ import annotations

import functools
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import Frame
from drivers.framing import (AsciiParser, AutoParser, BinaryParser, Lvdt53Layout, encode_ascii,
                             encode_binary, encode_can)

count = st.integers(0, 4095)
frame_st = st.builds(lambda c, s, x: Frame(tuple(c), s, x),
                     st.tuples(count, count, count, count), st.integers(0, 65535),
                     st.integers(0, 15))


def garbage(forbidden: int) -> st.SearchStrategy[bytes]:
    return st.lists(st.integers(0, 255).filter(lambda b: b != forbidden), max_size=40
                    ).map(bytes)


def check(parser, encode, forbidden: int, data: st.DataObject) -> None:
    fs = data.draw(st.lists(frame_st, max_size=20), label="frames")
    stream = bytearray(data.draw(garbage(forbidden), label="lead"))
    junk = 0
    for f in fs:
        stream += encode(f)
        g = data.draw(garbage(forbidden))
        stream += g
        junk += len(g)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10), label="cuts"))
    out = []
    prev = 0
    for c in cuts + [len(stream)]:
        out += parser.feed(bytes(stream[prev:c]))
        prev = c
    assert out == fs
    assert parser.counts.crc_errors == 0


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_binary_garbage_between_frames(data):
    check(BinaryParser(), encode_binary, 0xA5, data)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_ascii_garbage_between_frames(data):
    check(AsciiParser(), encode_ascii, ord("$"), data)


@settings(max_examples=100, deadline=None)
@given(st.data(), st.sampled_from(["binary", "ascii"]))
def test_auto_garbage_between_frames(data, framing):
    # auto sees both start bytes as special: keep both out of the noise
    encode = encode_binary if framing == "binary" else encode_ascii
    fs = data.draw(st.lists(frame_st, min_size=1, max_size=10))
    noise = st.lists(st.integers(0, 255).filter(lambda b: b not in (0xA5, 0x24)),
                     max_size=30).map(bytes)
    stream = b"".join(data.draw(noise) + encode(f) for f in fs) + data.draw(noise)
    p = AutoParser()
    out = []
    for i in range(0, len(stream), 7):
        out += p.feed(stream[i:i + 7])
    assert out == fs and p.detected == framing


def flip(data: bytes, where: int, bit: int) -> bytes:
    b = bytearray(data)
    b[where % len(b)] ^= 1 << bit
    return bytes(b)


@settings(max_examples=200, deadline=None)
@given(st.data(), st.sampled_from(["binary", "ascii"]))
def test_corrupted_frames_between_good_ones(data, framing):
    """Frames with one bit flipped (anywhere: sync, body, CRC, line end) between good
    ones: the good ones come out, in order, and no corrupted one does. For ASCII this
    is exact (a one-bit change always breaks the XOR or the framing). For binary a
    false sync inside a corrupted frame would need a 16-bit CRC collision with the
    bytes that follow: 2^-16 per false sync, not worth excluding."""
    encode = encode_binary if framing == "binary" else encode_ascii
    parser = BinaryParser() if framing == "binary" else AsciiParser()
    good = data.draw(st.lists(frame_st, min_size=1, max_size=15), label="good")
    stream = bytearray()
    for f in good:
        for bad in data.draw(st.lists(st.tuples(frame_st, st.integers(0, 63),
                                                st.integers(0, 7)), max_size=2)):
            stream += flip(encode(bad[0]), bad[1], bad[2])
        stream += encode(f)
    out = []
    for i in range(0, len(stream), 11):
        out += parser.feed(bytes(stream[i:i + 11]))
    assert out == good


@settings(max_examples=300, deadline=None)
@given(frame_st)
def test_can_layout_matches_cantools_for_any_frame(f):
    """Spec 5.3 packing, ours against cantools reading the shipped lvdt-adc.dbc."""
    msg = _dbc_message()
    data = encode_can(f)
    want = msg.decode(data)
    assert (want["c1"], want["c2"], want["c3"], want["c4"], want["seq"], want["status"]) == \
        (*f.counts, f.seq % 256, f.status)
    assert Lvdt53Layout().decode(data) == Frame(f.counts, f.seq % 256, f.status)


@functools.cache
def _dbc_message():
    import cantools
    dbc = Path(__file__).resolve().parents[1] / "drivers" / "lvdt-adc.dbc"
    return cantools.database.load_file(str(dbc)).get_message_by_frame_id(0x181)
