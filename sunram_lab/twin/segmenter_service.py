"""The reference needle-segmentation service: the built-in classical segmenter
(``feedback.segment_needle``) served over TCP with the JSON-lines format of
``hardware.segmenter_client`` (documented in ``environment.md``).

It stands in for the thesis's external YOLOv8 service on the twin and in tests:

>>> from sunram_lab.twin.segmenter_service import SegmenterService
>>> with SegmenterService() as service:            # loopback, a free port
...     host, port = service.address

Every request that is not the documented format gets an error reply naming what was expected
and what arrived, and the connection goes on. Limits (a client cannot stall or exhaust it): at
most ``max_connections`` connections (more get one error line and are closed on the accept
thread); a request line over ``max_line_bytes`` gets an error line and the connection closes
(its framing is lost); a connection silent for ``idle_timeout_s`` gets an error line and closes.
"""

from __future__ import annotations

import base64
import binascii
import json
import logging
import math
import socketserver

import numpy as np

from ..errors import FeedbackError
from ..feedback.needle import SegmenterSettings, segment_needle
from ..hardware.segmenter_client import PROTOCOL_VERSION
from .tcp_server import LimitedTCPServer

__all__ = ["SegmenterService", "handle_request", "reply_to_line"]

_log = logging.getLogger(__name__)

#: a 1024 × 1024 float32 frame is 5.6 MB of base64; 16 MiB leaves room
DEFAULT_MAX_LINE_BYTES = 16 * 2**20
SPACING_RANGE_MM = (0.01, 100.0)  # a pixel outside is no MR image (and would make huge kernels)


def _error(rid, message: str) -> dict:
    return {"version": PROTOCOL_VERSION, "id": rid, "status": "error", "message": message}


def _line(reply: dict) -> bytes:
    return (json.dumps(reply, separators=(",", ":"), allow_nan=False) + "\n").encode()


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _point(value, name: str) -> list[float]:
    if not (isinstance(value, list) and len(value) == 2 and all(_is_number(v) for v in value)):
        raise FeedbackError(f"{name}: expected [row, col], two finite numbers; got {_short(value)}")
    return [float(v) for v in value]


def _segment(msg: dict, settings: SegmenterSettings):
    """The ``NeedleSegment`` (or None) of a ``segment`` request; ``FeedbackError`` naming the
    first field that is not the documented format."""
    rows, cols = msg.get("rows"), msg.get("columns")
    for name, v in (("rows", rows), ("columns", cols)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise FeedbackError(f"{name}: expected a positive integer, got {_short(v)}")
    if msg.get("dtype") != "float32":
        raise FeedbackError(f"dtype: expected 'float32', got {_short(msg.get('dtype'))}")
    pixels = msg.get("pixels")
    if not isinstance(pixels, str):
        raise FeedbackError(f"pixels: expected a base64 string, got {type(pixels).__name__}")
    if len(pixels) > 4 * (4 * rows * cols + 2) // 3 + 4:
        raise FeedbackError(f"pixels: {len(pixels)} base64 characters for {rows} x {cols} float32")
    try:
        raw = base64.b64decode(pixels, validate=True)
    except (binascii.Error, ValueError) as err:
        raise FeedbackError(f"pixels: not base64 ({err})") from None
    if len(raw) != 4 * rows * cols:
        raise FeedbackError(f"pixels: {len(raw)} bytes for {rows} x {cols} float32")
    spacing = msg.get("spacing_mm")
    sp = [spacing] * 2 if _is_number(spacing) else spacing
    lo, hi = SPACING_RANGE_MM
    if not (
        isinstance(sp, list) and len(sp) == 2 and all(_is_number(v) and lo <= v <= hi for v in sp)
    ):
        raise FeedbackError(
            f"spacing_mm: expected [Δrow, Δcol], two numbers in [{lo}, {hi}] mm; "
            f"got {_short(spacing)}"
        )
    hint = msg.get("hint")
    if hint is not None:
        if not isinstance(hint, dict):
            raise FeedbackError(f"hint: expected an object or null, got {_short(hint)}")
        hint = (
            _point(hint.get("tip_px"), "hint.tip_px"),
            _point(hint.get("base_px"), "hint.base_px"),
        )
    image = np.frombuffer(raw, dtype="<f4").reshape(rows, cols)
    return segment_needle(image, sp, hint=hint, settings=settings)


def handle_request(msg, settings: SegmenterSettings | None = None) -> dict:
    """The reply (a dict) to one decoded request (``ping`` or ``segment``): a result, or an
    error reply naming what was expected and what arrived; never an exception."""
    settings = SegmenterSettings() if settings is None else settings
    if not isinstance(msg, dict):
        return _error(None, f"expected a JSON object per line, got {type(msg).__name__}")
    rid = msg.get("id")
    if not isinstance(rid, int) or isinstance(rid, bool) or abs(rid) >= 2**63:
        return _error(None, f"id: expected an integer, got {_short(rid)}")
    version = msg.get("version", PROTOCOL_VERSION)
    if version != PROTOCOL_VERSION or isinstance(version, bool):
        return _error(rid, f"version: expected {PROTOCOL_VERSION}, got {_short(version)}")
    kind = msg.get("type")
    if kind == "ping":
        return {
            "version": PROTOCOL_VERSION,
            "id": rid,
            "status": "ok",
            "service": "sunram_lab classical segmenter",
        }
    if kind != "segment":
        return _error(rid, f"unknown type {_short(kind)}; expected 'segment' or 'ping'")
    try:
        seg = _segment(msg, settings)
    except FeedbackError as err:
        return _error(rid, f"bad request: {err}")
    except Exception as err:  # the segmenter failed on an input it accepted: say so, go on
        _log.exception("segmentation service: request %s failed", rid)
        return _error(rid, f"segmentation failed: {type(err).__name__}: {err}")
    needle = None
    if seg is not None:
        values = [*seg.tip_px, *seg.base_px, seg.confidence]
        if not all(math.isfinite(float(v)) for v in values):
            return _error(rid, "segmentation failed: a non-finite result")
        needle = {
            "tip_px": [float(v) for v in seg.tip_px],
            "base_px": [float(v) for v in seg.base_px],
            "confidence": float(seg.confidence),
        }
    return {"version": PROTOCOL_VERSION, "id": rid, "status": "ok", "needle": needle}


def reply_to_line(line: bytes, settings: SegmenterSettings | None = None) -> dict:
    """The reply to one request line as received (bytes): decoding errors included."""
    try:
        msg = json.loads(line)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        return _error(None, f"expected one UTF-8 JSON object per line: {err}")
    except (RecursionError, ValueError) as err:  # nesting too deep, digits beyond int's limit
        return _error(None, f"expected one JSON object per line: {type(err).__name__}: {err}")
    return handle_request(msg, settings)


class _Handler(socketserver.StreamRequestHandler):
    def setup(self):
        self.timeout = self.server.idle_timeout_s  # every read and write
        super().setup()

    def _send(self, reply: dict) -> None:
        self.wfile.write(_line(reply))

    def handle(self):
        cap, idle = self.server.max_line_bytes, self.server.idle_timeout_s
        try:
            while True:
                try:
                    line = self.rfile.readline(cap + 1)
                except TimeoutError:
                    self._send(_error(None, f"nothing received for {idle:g} s; connection closed"))
                    return
                if not line:
                    return
                if not line.endswith(b"\n"):
                    if len(line) > cap:
                        self._send(
                            _error(
                                None,
                                f"request line over {cap} bytes; connection closed "
                                "(send smaller frames)",
                            )
                        )
                    return  # over the cap, or the peer closed mid-line
                self._send(reply_to_line(line, self.server.settings))
        except OSError:
            pass  # the peer went away, stopped reading, or stop() shut the connection


class SegmenterService:
    """The classical segmenter on a TCP port (a background thread); ``stop`` ends it.

    Parameters
    ----------
    host : interface to listen on (loopback by default: the protocol has no authentication).
    port : 0 picks a free port (see ``address``).
    settings : the segmenter's ``SegmenterSettings``.
    max_connections : connections served at once.
    max_line_bytes : the longest request line read.
    idle_timeout_s : a connection silent this long (or not reading its replies) is closed.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        settings: SegmenterSettings | None = None,
        *,
        max_connections: int = 8,
        max_line_bytes: int = DEFAULT_MAX_LINE_BYTES,
        idle_timeout_s: float = 60.0,
    ):
        if not idle_timeout_s > 0 or max_line_bytes < 1:
            raise ValueError(
                f"idle_timeout_s and max_line_bytes must be positive, got {idle_timeout_s}, "
                f"{max_line_bytes}"
            )
        self._server = LimitedTCPServer(
            (host, port),
            _Handler,
            max_connections=max_connections,
            refusal=lambda reason: _line(_error(None, reason)),
        )
        self._server.settings = SegmenterSettings() if settings is None else settings
        self._server.max_line_bytes = int(max_line_bytes)
        self._server.idle_timeout_s = float(idle_timeout_s)
        self._started = False

    @property
    def address(self) -> tuple[str, int]:
        return self._server.server_address[:2]

    @property
    def connections(self) -> int:
        return self._server.connections

    def start(self) -> SegmenterService:
        if not self._started:
            self._server.start("segmenter-service")
            self._started = True
        return self

    def stop(self) -> None:
        """Stop accepting, close every connection, end the threads (idempotent)."""
        self._server.close(timeout_s=2.0)

    def __enter__(self) -> SegmenterService:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
