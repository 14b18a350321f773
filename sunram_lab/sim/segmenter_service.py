"""The reference needle-segmentation service: the built-in classical segmenter
(``feedback.segment_needle``) served over TCP with the JSON-lines format of
``hardware.segmenter_client`` (documented in ``environment.md``).

It stands in for the thesis's external YOLOv8 service on the twin and in tests:

>>> from sunram_lab.sim.segmenter_service import SegmenterService
>>> with SegmenterService() as service:            # loopback, a free port
...     host, port = service.address
"""

from __future__ import annotations

import base64
import json
import socketserver
import threading

import numpy as np

from ..feedback.needle import SegmenterSettings, segment_needle
from ..hardware.segmenter_client import PROTOCOL_VERSION

__all__ = ["SegmenterService", "handle_request"]

_MAX_LINE = 16 * 1024 * 1024


def _error(rid, message: str) -> dict:
    return {"version": PROTOCOL_VERSION, "id": rid, "status": "error", "message": message}


def handle_request(msg, settings: SegmenterSettings | None = None) -> dict:
    """The reply (a dict) to one decoded request (``ping`` or ``segment``)."""
    settings = SegmenterSettings() if settings is None else settings
    if not isinstance(msg, dict):
        return _error(None, "expected a JSON object per line")
    rid = msg.get("id")
    kind = msg.get("type")
    if kind == "ping":
        return {
            "version": PROTOCOL_VERSION,
            "id": rid,
            "status": "ok",
            "service": "sunram_lab classical segmenter",
        }
    if kind != "segment":
        return _error(rid, f"unknown type {kind!r}; expected 'segment' or 'ping'")
    try:
        rows, cols = int(msg["rows"]), int(msg["columns"])
        if msg.get("dtype") != "float32":
            return _error(rid, f"dtype must be 'float32', got {msg.get('dtype')!r}")
        raw = base64.b64decode(msg["pixels"], validate=True)
        if len(raw) != 4 * rows * cols:
            return _error(rid, f"pixels: {len(raw)} bytes for {rows} x {cols} float32")
        pixels = np.frombuffer(raw, dtype="<f4").reshape(rows, cols)
        hint = msg.get("hint")
        hint = None if hint is None else (hint["tip_px"], hint["base_px"])
        seg = segment_needle(pixels, msg["spacing_mm"], hint=hint, settings=settings)
    except (KeyError, TypeError, ValueError) as err:
        return _error(rid, f"bad request: {err}")
    needle = None
    if seg is not None:
        needle = {
            "tip_px": [float(v) for v in seg.tip_px],
            "base_px": [float(v) for v in seg.base_px],
            "confidence": float(seg.confidence),
        }
    return {"version": PROTOCOL_VERSION, "id": rid, "status": "ok", "needle": needle}


class _Handler(socketserver.StreamRequestHandler):
    def handle(self):
        while True:
            line = self.rfile.readline(_MAX_LINE)
            if not line:
                return
            try:
                msg = json.loads(line)
            except json.JSONDecodeError:
                reply = _error(None, "expected one JSON object per line")
            else:
                reply = handle_request(msg, self.server.settings)
            self.wfile.write((json.dumps(reply, separators=(",", ":")) + "\n").encode())


class _Server(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True


class SegmenterService:
    """The classical segmenter on a TCP port (a background thread); ``stop`` ends it.

    Parameters
    ----------
    host : interface to listen on (loopback by default: the protocol has no authentication).
    port : 0 picks a free port (see ``address``).
    settings : the segmenter's ``SegmenterSettings``.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        settings: SegmenterSettings | None = None,
    ):
        self._server = _Server((host, port), _Handler)
        self._server.settings = SegmenterSettings() if settings is None else settings
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> tuple[str, int]:
        return self._server.server_address[:2]

    def start(self) -> SegmenterService:
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._server.serve_forever, name="segmenter-service", daemon=True
            )
            self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is not None:
            self._server.shutdown()
            self._thread.join(timeout=5)
            self._thread = None
        self._server.server_close()

    def __enter__(self) -> SegmenterService:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
