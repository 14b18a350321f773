"""hardware.wire: the 27-byte frame, byte by byte, and the stream reader."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sunram_lab.errors import ControllerError
from sunram_lab.hardware import wire

int32 = st.integers(-(2**31), 2**31 - 1)
frames = st.builds(
    wire.Frame,
    kind=st.sampled_from(list(wire.Kind)),
    seq=st.integers(0, 255),
    values=st.tuples(int32, int32, int32, int32, int32),
    code=st.integers(0, 255),
)


def test_crc_check_value():
    # CRC-16/CCITT-FALSE's published check value
    assert wire.crc16_ccitt(b"123456789") == 0x29B1


def test_layout_byte_by_byte():
    raw = wire.encode(wire.Frame(wire.Kind.MOVE, 7, (1, -2, 3, 256, -166), 0))
    assert len(raw) == wire.FRAME_BYTES == 27
    assert raw[0] == 0x02 and raw[-1] == 0x03
    assert raw[1:2] == b"M" and raw[2] == 7 and raw[3] == 0
    assert struct.unpack(">5i", raw[4:24]) == (1, -2, 3, 256, -166)
    assert struct.unpack(">H", raw[24:26])[0] == wire.crc16_ccitt(raw[1:24])


@settings(derandomize=True, max_examples=200, deadline=None)
@given(frames)
def test_round_trip(frame):
    assert wire.decode(wire.encode(frame)) == frame


@settings(derandomize=True, max_examples=200, deadline=None)
@given(frames, st.integers(1, 25), st.integers(1, 255))
def test_any_flipped_byte_is_caught(frame, index, flip):
    raw = bytearray(wire.encode(frame))
    raw[index] ^= flip
    out = wire.decode(bytes(raw))
    assert isinstance(out, wire.BadFrame)


def test_reader_finds_frames_in_noise_and_split_reads():
    a = wire.encode(wire.Frame(wire.Kind.ACK, 1, (1, 2, 3, 4, 5)))
    b = wire.encode(wire.Frame(wire.Kind.DONE, 1, (1, 2, 3, 4, 5)))
    reader = wire.FrameReader()
    stream = b"\xff\x00" + a + b
    got = []
    for i in range(0, len(stream), 5):
        got += reader.feed(stream[i : i + 5])
    assert [f.kind for f in got] == [wire.Kind.ACK, wire.Kind.DONE]
    assert reader.skipped_bytes == 2


def test_reader_reports_a_damaged_frame_once_and_keeps_the_next():
    bad = bytearray(wire.encode(wire.Frame(wire.Kind.MOVE, 9, (0, 0, 0, 0, 0))))
    bad[10] ^= 0x5A
    good = wire.encode(wire.Frame(wire.Kind.MOVE, 10, (0, 0, 0, 0, 1)))
    got = wire.FrameReader().feed(bytes(bad) + good)
    assert isinstance(got[0], wire.BadFrame) and got[0].reason == wire.NackReason.CHECKSUM
    assert got[1:] == [wire.decode(good)]


def test_reader_after_lost_framing_reports_once():
    good = wire.encode(wire.Frame(wire.Kind.MOVE, 3, (2, 2, 2, 2, 2)))
    truncated = good[:12]  # a frame cut short, then a whole one
    got = wire.FrameReader().feed(truncated + good)
    assert sum(isinstance(g, wire.BadFrame) for g in got) == 1
    assert got[-1] == wire.decode(good)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"values": (1, 2, 3)}, "expected 5 ints"),
        ({"values": (2**31, 0, 0, 0, 0)}, "int32"),
        ({"seq": 256}, "0..255"),
        ({"code": -1}, "0..255"),
    ],
)
def test_rejected_frames(kwargs, match):
    args = {"kind": wire.Kind.MOVE, "seq": 0, "values": (0,) * 5} | kwargs
    with pytest.raises(ControllerError, match=match):
        wire.Frame(**args)


def test_decode_needs_a_whole_frame():
    with pytest.raises(ControllerError, match="27 bytes"):
        wire.decode(b"\x02abc")


def test_the_errors_of_the_wire_are_link_errors():
    from sunram_lab.errors import DeviceError, LinkError

    with pytest.raises(LinkError, match="27 bytes") as err:
        wire.decode(b"\x02")
    assert isinstance(err.value, DeviceError) and ControllerError is LinkError
