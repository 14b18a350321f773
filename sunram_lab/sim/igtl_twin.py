"""The twin scanner's OpenIGTLink server: PLANE_0 in, IMAGE out (as 3D Slicer's bridges do).

Each connection is served by its own thread. A TRANSFORM ``PLANE_0`` (RAS, columns read, phase,
normal; the slice centre) sets the plane and is answered with one IMAGE ``IMAGE_0`` of that
plane (``hardware.igtl.image_message``: float32 signal, (i, j, k) -> RAS); between a STRING
``START_SEQUENCE`` and ``STOP_SEQUENCE`` frames of the current plane follow every
``frame_interval_s`` (the sequence model's). A STRING is acknowledged with ``ACK_<device>``.
Other messages (the session's CALIBRATION, TARGET, ...) are kept in ``received``, newest per
name, as 3D Slicer would show them.

Safety: OpenIGTLink has no authentication, so the server binds to loopback and refuses peers
from elsewhere unless ``allow_remote`` is set (then bind to the isolated network's address). A
header announcing a body over ``max_body_bytes`` closes that connection before anything is
read; so does a CRC mismatch (``rejected`` keeps the reasons).
"""

from __future__ import annotations

import dataclasses
import socket
import socketserver
import threading
import time

import numpy as np
import pyigtl

from ..errors import FeedbackError, IgtlError
from ..feedback.scanplane import ScanPlane
from ..hardware.igtl import (
    DEFAULT_MAX_BODY_BYTES,
    image_message,
    is_loopback,
    read_message,
    send_message,
)
from .realtime import RealtimeSequence

__all__ = ["IgtlTwinSettings", "IgtlTwin"]


@dataclasses.dataclass(frozen=True)
class IgtlTwinSettings:
    """Attributes
    ----------
    host, port : bind address and port (0: any free one; OpenIGTLink's is 18944).
    allow_remote : accept peers other than loopback (an isolated network only).
    max_body_bytes : largest message body accepted.
    fov_mm, matrix, thickness_mm : the slice a PLANE_0 is imaged with (square FOV).
    sequence : frame timing between START_SEQUENCE and STOP_SEQUENCE.
    """

    host: str = "127.0.0.1"
    port: int = 18944
    allow_remote: bool = False
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES
    fov_mm: float = 300.0
    matrix: int = 256
    thickness_mm: float = 5.0
    sequence: RealtimeSequence = RealtimeSequence()


class _Server(socketserver.ThreadingTCPServer):
    allow_reuse_address = True
    daemon_threads = True


class IgtlTwin:
    """The OpenIGTLink side of the twin scanner.

    Parameters
    ----------
    render : ``render(plane: ScanPlane) -> (rows, cols) float`` signal.
    settings : ``IgtlTwinSettings``.
    """

    def __init__(self, render, settings: IgtlTwinSettings = IgtlTwinSettings()):
        if not settings.allow_remote and not is_loopback(settings.host):
            raise IgtlError(
                f"OpenIGTLink twin: {settings.host} is not loopback and OpenIGTLink has no "
                "authentication; bind to 127.0.0.1 or set allow_remote on an isolated network"
            )
        self.render = render
        self.settings = settings
        self.received: dict[str, object] = {}
        self.rejected: list[str] = []
        self.images_sent = 0
        self._lock = threading.Lock()
        self._server = None
        self._thread = None
        self._stop = threading.Event()
        self._conns: set[socket.socket] = set()

    def plane_from_transform(self, matrix) -> ScanPlane:
        s = self.settings
        return ScanPlane.from_igtl_plane_transform(
            matrix, (s.fov_mm / s.matrix,) * 2, (s.matrix, s.matrix), s.thickness_mm
        )

    def start(self) -> IgtlTwin:
        twin = self

        class Handler(socketserver.BaseRequestHandler):
            def handle(self):
                twin._serve(self.request, self.client_address)

        server = _Server((self.settings.host, self.settings.port), Handler, bind_and_activate=True)
        server.verify_request = lambda request, address: (
            self.settings.allow_remote or is_loopback(address[0])
        )
        self._server = server
        self._thread = threading.Thread(target=server.serve_forever, name="igtl-twin", daemon=True)
        self._thread.start()
        return self

    @property
    def port(self) -> int:
        return self._server.server_address[1]

    @property
    def address(self) -> str:
        return f"{self.settings.host}:{self.port}"

    def close(self) -> None:
        """Stop accepting, close every connection, end the threads (idempotent)."""
        self._stop.set()
        if self._server is not None:
            self._server.shutdown()
            with self._lock:
                conns = list(self._conns)
            for c in conns:
                try:
                    c.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
            self._server.server_close()
            self._thread.join(timeout=5)
            self._server = None
        deadline = time.monotonic() + 5
        while self._conns and time.monotonic() < deadline:
            time.sleep(0.01)

    def __enter__(self) -> IgtlTwin:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _image(self, sock, plane: ScanPlane) -> None:
        pixels = np.asarray(self.render(plane), dtype=np.float32)
        send_message(sock, image_message(pixels, plane, "IMAGE_0"))
        self.images_sent += 1

    def _serve(self, sock: socket.socket, address) -> None:
        with self._lock:
            self._conns.add(sock)
        plane = None
        streaming = False
        interval = self.settings.sequence.frame_interval_s
        next_frame = time.monotonic()
        try:
            while not self._stop.is_set():
                wait = interval if not streaming else max(0.0, next_frame - time.monotonic())
                try:
                    message = read_message(sock, max(wait, 1e-3), self.settings.max_body_bytes)
                except TimeoutError:
                    message = None
                if message is not None:
                    name = message.device_name
                    with self._lock:
                        self.received[name] = message
                    if isinstance(message, pyigtl.TransformMessage) and name == "PLANE_0":
                        try:
                            plane = self.plane_from_transform(np.asarray(message.matrix, float))
                        except FeedbackError as err:
                            self.rejected.append(f"{address}: PLANE_0 {err}")
                            continue
                        self._image(sock, plane)
                        next_frame = time.monotonic() + interval
                    elif isinstance(message, pyigtl.StringMessage):
                        text = message.string.strip()
                        if text == "START_SEQUENCE":
                            streaming = True
                        elif text == "STOP_SEQUENCE":
                            streaming = False
                        ack = pyigtl.StringMessage(text, device_name=f"ACK_{name}"[:20])
                        send_message(sock, ack)
                if streaming and plane is not None and time.monotonic() >= next_frame:
                    self._image(sock, plane)
                    next_frame += interval
                    if time.monotonic() > next_frame + 5 * interval:
                        next_frame = time.monotonic() + interval  # behind: skip, never queue
        except IgtlError as err:
            self.rejected.append(f"{address}: {err}")
        except OSError:
            pass  # the peer went away
        finally:
            with self._lock:
                self._conns.discard(sock)
