"""The controller's wire format: one fixed 27-byte frame, both directions (thesis II-D.3, Fig. 3).

Everything the host and the pneumatic controller board say to each other is a ``Frame``; this
module is the only place that turns one into bytes and back, so it can be matched to the lab
firmware's format by editing one file. ``environment.md`` gives the same table.

Byte layout (big-endian integers)::

    offset  size  field
    0       1     STX = 0x02
    1       1     kind: ASCII letter (below)
    2       1     seq: sequence number 0..255 (wraps); a reply echoes its command's
    3       1     code: NACK reason (``NackReason``), 0 otherwise
    4       20    five int32 joint values J1..J5: a set-point (MOVE) or a position (replies),
                  in steps from the homed zero (the firmware's counters)
    24      2     CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over bytes 1..23
    26      1     ETX = 0x03

Kinds, host -> controller: ``M`` move to the absolute set-point, ``Q`` query the position
(values ignored), ``S`` stop and hold (values ignored). Controller -> host: ``A`` received
(ACK, values = position now), ``D`` set-point reached (DONE, values = position), ``N`` refused
(NACK, ``code`` says why, values = position), ``R`` position report (answer to ``Q``).

At 115200 baud 8N1 a frame takes 27 × 86.8 µs = 2.3 ms, so a command with its ACK and DONE is
7 ms of a 100 ms cycle; at 9600 baud it would be 84 ms.

A receiver finds frames in a byte stream with ``FrameReader``: it skips to the next STX, waits
for 27 bytes and checks ETX and the CRC; a frame that fails is reported (``BadFrame``) and the
reader resynchronises on the following STX, so one corrupted byte costs one frame.
"""

from __future__ import annotations

import dataclasses
import enum
import struct

import numpy as np

from ..errors import ControllerError

__all__ = [
    "STX",
    "ETX",
    "FRAME_BYTES",
    "N_JOINTS",
    "Kind",
    "NackReason",
    "Frame",
    "BadFrame",
    "crc16_ccitt",
    "encode",
    "decode",
    "FrameReader",
    "values_array",
]

STX = 0x02
ETX = 0x03
N_JOINTS = 5
_BODY = struct.Struct(">cBB5i")  # kind, seq, code, J1..J5
FRAME_BYTES = 1 + _BODY.size + 2 + 1  # 27
_INT32 = (-(2**31), 2**31 - 1)


class Kind(bytes, enum.Enum):
    """The frame kinds (one ASCII byte)."""

    MOVE = b"M"
    QUERY = b"Q"
    STOP = b"S"
    ACK = b"A"
    DONE = b"D"
    NACK = b"N"
    REPORT = b"R"


class NackReason(enum.IntEnum):
    """Why the controller refused a frame (byte 3 of a NACK)."""

    NONE = 0
    CHECKSUM = 1  # CRC mismatch: the frame was damaged on the line
    MALFORMED = 2  # unknown kind, or no ETX
    OUT_OF_RANGE = 3  # the firmware's own limits (a second line of defence after the guard)
    BUSY = 4  # cannot take a set-point now
    FLOATING = 5  # position unknown (the stepper lost count): home or re-synchronise first


@dataclasses.dataclass(frozen=True)
class Frame:
    """One frame. ``values`` are five ints (steps from the homed zero)."""

    kind: Kind
    seq: int
    values: tuple = (0, 0, 0, 0, 0)
    code: int = 0

    def __post_init__(self):
        vals = tuple(int(v) for v in self.values)
        if len(vals) != N_JOINTS:
            raise ControllerError(f"frame values: expected {N_JOINTS} ints, got {self.values!r}")
        if any(not (_INT32[0] <= v <= _INT32[1]) for v in vals):
            raise ControllerError(f"frame values: expected int32, got {vals}")
        if not 0 <= int(self.seq) <= 255 or not 0 <= int(self.code) <= 255:
            raise ControllerError(f"seq, code: expected 0..255, got {self.seq}, {self.code}")
        object.__setattr__(self, "values", vals)
        object.__setattr__(self, "kind", Kind(self.kind))


@dataclasses.dataclass(frozen=True)
class BadFrame:
    """27 bytes that began with STX but failed the ETX or CRC check (``reason``)."""

    raw: bytes
    reason: NackReason
    seq: int | None  # the sequence byte as received (may itself be damaged)


def crc16_ccitt(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor).

    >>> hex(crc16_ccitt(b"123456789"))
    '0x29b1'
    """
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def encode(frame: Frame) -> bytes:
    """The 27 bytes of ``frame``."""
    body = _BODY.pack(frame.kind.value, frame.seq, frame.code, *frame.values)
    return bytes([STX]) + body + struct.pack(">H", crc16_ccitt(body)) + bytes([ETX])


def decode(raw: bytes) -> Frame | BadFrame:
    """A ``Frame`` from exactly ``FRAME_BYTES`` bytes, or a ``BadFrame`` saying what failed."""
    if len(raw) != FRAME_BYTES or raw[0] != STX:
        raise ControllerError(f"decode: expected {FRAME_BYTES} bytes from STX, got {raw!r}")
    seq = raw[2]
    if raw[-1] != ETX:
        return BadFrame(bytes(raw), NackReason.MALFORMED, seq)
    body = raw[1 : 1 + _BODY.size]
    (crc,) = struct.unpack(">H", raw[1 + _BODY.size : 3 + _BODY.size])
    if crc != crc16_ccitt(body):
        return BadFrame(bytes(raw), NackReason.CHECKSUM, seq)
    kind, seq, code, *values = _BODY.unpack(body)
    try:
        kind = Kind(kind)
    except ValueError:
        return BadFrame(bytes(raw), NackReason.MALFORMED, seq)
    return Frame(kind, seq, tuple(values), code)


class FrameReader:
    """Finds frames in a byte stream: ``feed(bytes)`` returns the frames and bad frames found.

    Whatever bytes arrive, ``feed`` returns only ``Frame`` and ``BadFrame`` items and raises
    nothing (a hypothesis property in the suite), and the next good frame is found.
    Bytes before an STX are dropped (counted in ``skipped_bytes``). A frame whose ETX is in
    place but whose CRC (or kind) fails is dropped whole and reported once. Without its ETX
    the framing is lost: the search restarts one byte past the STX, and further bad frames are not
    reported until a good one is found, so one damaged frame is one ``BadFrame``.
    """

    def __init__(self):
        self._buf = bytearray()
        self.skipped_bytes = 0
        self._resyncing = False

    def feed(self, data: bytes) -> list[Frame | BadFrame]:
        self._buf += data
        out = []
        while True:
            start = self._buf.find(STX)
            if start < 0:
                self.skipped_bytes += len(self._buf)
                self._buf.clear()
                return out
            if start:
                self.skipped_bytes += start
                del self._buf[:start]
            if len(self._buf) < FRAME_BYTES:
                return out
            result = decode(bytes(self._buf[:FRAME_BYTES]))
            if isinstance(result, Frame):
                del self._buf[:FRAME_BYTES]
                self._resyncing = False
                out.append(result)
            elif self._buf[FRAME_BYTES - 1] == ETX:  # framing intact: drop the whole frame
                del self._buf[:FRAME_BYTES]
                self.skipped_bytes += FRAME_BYTES
                out.append(result)
            else:
                del self._buf[:1]
                self.skipped_bytes += 1
                if not self._resyncing:
                    out.append(result)
                self._resyncing = True

    def clear(self) -> None:
        self._buf.clear()


def values_array(frame: Frame) -> np.ndarray:
    """(5,) int64 of a frame's values."""
    return np.asarray(frame.values, dtype=np.int64)
