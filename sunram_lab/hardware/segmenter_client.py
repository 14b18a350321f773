"""TCP client for an external needle-segmentation service (the thesis's YOLOv8 model of Tai et
al. ran behind a TCP connection, III-5).

The wire format is JSON lines: one UTF-8 JSON object per line, ``\\n``-terminated, each request
answered by one reply with the same ``id``. It is documented in ``environment.md``
("Needle segmentation service"); ``twin.segmenter_service`` serves the built-in classical
segmenter with it, so tests run client and server on loopback.

Every call has a connect timeout and a read timeout (the whole reply must arrive within
``read_timeout_s``); a stalled or closed server, an oversized line, or a reply that is not the
documented format raises ``SegmenterError`` saying what was expected and what arrived.
"""

from __future__ import annotations

import base64
import json
import math
import socket
import time

import numpy as np

from ..errors import SegmenterError
from ..feedback.needle import NeedleSegment

__all__ = [
    "PROTOCOL_VERSION",
    "SegmenterClient",
    "encode_request",
    "decode_reply",
]

#: Version of the JSON-lines message format (``environment.md``).
PROTOCOL_VERSION = 1
_MAX_LINE = 4 * 1024 * 1024


def encode_request(request_id: int, pixels, spacing_mm, hint=None) -> bytes:
    """One ``segment`` request line (bytes, ``\\n``-terminated).

    Pixels go as little-endian float32, row-major, base64; ``spacing_mm`` as (Δrow, Δcol);
    ``hint`` as ``{"tip_px": [row, col], "base_px": [row, col]}`` or null.
    """
    img = np.asarray(pixels, dtype="<f4")
    if img.ndim != 2:
        raise SegmenterError(f"pixels: expected a 2D frame (rows, columns), got shape {img.shape}")
    sp = [float(v) for v in np.broadcast_to(np.asarray(spacing_mm, float), (2,))]
    msg = {
        "version": PROTOCOL_VERSION,
        "id": int(request_id),
        "type": "segment",
        "rows": int(img.shape[0]),
        "columns": int(img.shape[1]),
        "dtype": "float32",
        "spacing_mm": sp,
        "pixels": base64.b64encode(np.ascontiguousarray(img).tobytes()).decode("ascii"),
        "hint": None
        if hint is None
        else {
            "tip_px": [float(v) for v in np.asarray(hint[0], float).reshape(2)],
            "base_px": [float(v) for v in np.asarray(hint[1], float).reshape(2)],
        },
    }
    return (json.dumps(msg, separators=(",", ":")) + "\n").encode("utf-8")


def _finite(v) -> float | None:
    """``v`` as a finite float, or None (bool, not a number, NaN, ±inf, an int beyond float)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        x = float(v)
    except OverflowError:
        return None
    return x if math.isfinite(x) else None


def _clip(value, n: int = 80) -> str:
    try:
        text = repr(value)
    except ValueError:  # an int too long to print
        return "an integer too long to print"
    return text if len(text) <= n else text[: n - 3] + "..."


def _point(value, name: str) -> np.ndarray:
    xs = [_finite(v) for v in value] if isinstance(value, list) and len(value) == 2 else None
    if xs is None or None in xs:
        raise SegmenterError(
            f"reply: {name} must be [row, col] with two finite numbers, got {_clip(value)}"
        )
    return np.array(xs, dtype=float)


def _load_line(line: bytes, what: str) -> dict:
    """One reply line as a JSON object; ``SegmenterError`` for anything else (not UTF-8, not
    JSON, an integer too long to read, nesting deeper than the parser's stack, not an object)."""
    try:
        msg = json.loads(bytes(line).decode("utf-8"))
    except (TypeError, ValueError, RecursionError) as err:  # JSONDecodeError, UnicodeDecodeError
        raise SegmenterError(
            f"{what}: expected one JSON object per line, got {bytes(line)[:80]!r}: "
            f"{err.__class__.__name__}: {_clip(str(err), 120)}"
        ) from err
    if not isinstance(msg, dict):
        raise SegmenterError(f"{what}: expected a JSON object, got {type(msg).__name__}")
    return msg


def decode_reply(line: bytes, request_id: int) -> NeedleSegment | None:
    """The ``NeedleSegment`` (or None) of one reply line; ``SegmenterError`` unless the line is
    exactly the documented format for ``request_id``, and no other exception, whatever the
    line holds."""
    msg = _load_line(line, "reply")
    rid = msg.get("id")
    if isinstance(rid, bool) or not isinstance(rid, int) or rid != request_id:
        raise SegmenterError(f"reply: expected id {request_id}, got {_clip(rid)}")
    status = msg.get("status")
    if status == "error":
        text = msg.get("message", "(no message)")
        raise SegmenterError(
            f"segmentation service refused request {request_id}: "
            f"{text if isinstance(text, str) else _clip(text)}"[:500]
        )
    if status != "ok":
        raise SegmenterError(f"reply: status must be 'ok' or 'error', got {_clip(status)}")
    if "needle" not in msg:
        raise SegmenterError("reply: missing 'needle' (an object, or null for no needle)")
    needle = msg["needle"]
    if needle is None:
        return None
    if not isinstance(needle, dict):
        raise SegmenterError(f"reply: 'needle' must be an object or null, got {_clip(needle)}")
    tip = _point(needle.get("tip_px"), "needle.tip_px")
    base = _point(needle.get("base_px"), "needle.base_px")
    conf = _finite(needle.get("confidence"))
    if conf is None or not 0.0 <= conf <= 1.0:
        raise SegmenterError(
            f"reply: needle.confidence must be a number in [0, 1], "
            f"got {_clip(needle.get('confidence'))}"
        )
    return NeedleSegment(tip_px=tip, base_px=base, confidence=conf)


class SegmenterClient:
    """A connection to a needle-segmentation service.

    Parameters
    ----------
    host, port : the service's address.
    connect_timeout_s : seconds to establish the connection.
    read_timeout_s : seconds for a whole reply to arrive after a request is sent.
    max_line_bytes : a longer reply line is refused (the service is not trusted to bound it).

    Examples
    --------
    ``with SegmenterClient("127.0.0.1", 5600) as seg: segment = seg.segment(frame, (1.17, 1.17))``
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        connect_timeout_s: float = 2.0,
        read_timeout_s: float = 1.0,
        max_line_bytes: int = _MAX_LINE,
    ):
        if not (connect_timeout_s > 0 and read_timeout_s > 0):
            raise SegmenterError(
                f"timeouts must be positive seconds, got connect {connect_timeout_s}, "
                f"read {read_timeout_s}"
            )
        self.host, self.port = host, int(port)
        self.connect_timeout_s = float(connect_timeout_s)
        self.read_timeout_s = float(read_timeout_s)
        self.max_line_bytes = int(max_line_bytes)
        self._sock: socket.socket | None = None
        self._buffer = b""
        self._next_id = 1

    # ------------------------------------------------------------------ connection

    def connect(self) -> SegmenterClient:
        if self._sock is not None:
            return self
        try:
            self._sock = socket.create_connection(
                (self.host, self.port), timeout=self.connect_timeout_s
            )
        except (TimeoutError, OSError) as err:
            raise SegmenterError(
                f"could not connect to the segmentation service at {self.host}:{self.port} "
                f"within {self.connect_timeout_s} s ({err}); is it running?"
            ) from err
        self._buffer = b""
        return self

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def __enter__(self) -> SegmenterClient:
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ calls

    def segment(self, pixels, spacing_mm, hint=None) -> NeedleSegment | None:
        """Tip and base of the needle in one frame (None: the service found none)."""
        rid = self._take_id()
        line = self._call(encode_request(rid, pixels, spacing_mm, hint))
        return decode_reply(line, rid)

    def ping(self) -> dict:
        """The service's ``ping`` reply (``service`` name and protocol ``version``)."""
        rid = self._take_id()
        line = self._call(
            (json.dumps({"version": PROTOCOL_VERSION, "id": rid, "type": "ping"}) + "\n").encode()
        )
        msg = _load_line(line, "ping reply")
        if msg.get("id") != rid or msg.get("status") != "ok":
            raise SegmenterError(f"ping reply: expected id {rid} and status 'ok', got {_clip(msg)}")
        return msg

    def _take_id(self) -> int:
        rid = self._next_id
        self._next_id += 1
        return rid

    def _call(self, payload: bytes) -> bytes:
        sock = self.connect()._sock
        try:
            sock.settimeout(self.read_timeout_s)
            sock.sendall(payload)
            return self._read_line(time.monotonic() + self.read_timeout_s)
        except SegmenterError:
            self.close()  # a half-read stream cannot be trusted for the next request
            raise
        except OSError as err:
            self.close()
            raise SegmenterError(
                f"segmentation service at {self.host}:{self.port}: link failed ({err})"
            ) from err

    def _read_line(self, deadline: float) -> bytes:
        while b"\n" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SegmenterError(
                    f"segmentation service at {self.host}:{self.port} sent no complete reply "
                    f"within {self.read_timeout_s} s ({len(self._buffer)} bytes of a line); "
                    "is it stalled? raise read_timeout_s if frames are large"
                )
            self._sock.settimeout(left)
            try:
                chunk = self._sock.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                raise SegmenterError(
                    f"segmentation service at {self.host}:{self.port} closed the connection "
                    f"mid-message ({len(self._buffer)} bytes of a reply received)"
                )
            self._buffer += chunk
            if len(self._buffer) > self.max_line_bytes and b"\n" not in self._buffer:
                raise SegmenterError(
                    f"reply line longer than {self.max_line_bytes} bytes: not the documented format"
                )
        line, self._buffer = self._buffer.split(b"\n", 1)
        return line
