"""The twin scanner's OpenIGTLink server: PLANE_0 in, IMAGE out (as 3D Slicer's bridges do).

Each connection is served by its own thread. A TRANSFORM ``PLANE_0`` (RAS, columns read, phase,
normal; the slice centre) sets the plane and is answered with one IMAGE ``IMAGE_0`` of that
plane (``hardware.igtl.image_message``: float32 signal, (i, j, k) -> RAS); between a STRING
``START_SEQUENCE`` and ``STOP_SEQUENCE`` frames of the current plane follow every
``frame_interval_s`` (the sequence model's). A STRING is acknowledged with ``ACK_<device>``.
Other messages (the session's CALIBRATION, TARGET, ...) are kept in ``received``, newest per
name, as 3D Slicer would show them, within ``max_kept_names`` names and ``max_kept_bytes``
(the oldest dropped first; kept after the sender disconnects, as Slicer keeps showing them).

Safety: OpenIGTLink has no authentication, so the server binds to loopback and refuses peers
from elsewhere unless ``allow_remote`` is set (then bind to the isolated network's address).
Every message refused is answered with an OpenIGTLink STATUS (code, ``error_name``, text) and
recorded in ``rejected``:

- the stream's framing is lost or cannot be trusted (a body over ``max_body_bytes``, announced
  in the header and never read; a CRC mismatch; a message stalled mid-way): STATUS, then the
  connection closes;
- a well-framed message the twin cannot use (a header that does not decode, an unknown header
  version, a body pyigtl cannot unpack, a PLANE_0 that is not a finite rigid transform): STATUS,
  and the connection goes on.

At most ``max_connections`` peers at once (more get STATUS 6 ``CONNECTION_LIMIT`` and are closed
on the accept thread); a connection that sends nothing for ``idle_timeout_s`` (and is not
streaming) gets STATUS 7 ``IDLE_TIMEOUT`` and is closed.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import socket
import struct
import threading
import time

import numpy as np
import pyigtl
from pyigtl.messages import CRC64, MessageBase

from ..errors import FeedbackError, IgtlError
from ..feedback.scanplane import ScanPlane
from ..hardware.igtl import DEFAULT_MAX_BODY_BYTES, image_message, is_loopback, send_message
from ..world.realtime import RealtimeSequence
from .tcp_server import LimitedTCPServer

__all__ = ["IgtlTwinSettings", "IgtlTwin", "status_message"]

_log = logging.getLogger(__name__)

_HEADER = struct.Struct("> H 12s 20s II Q Q")
_STATUS = struct.Struct("> H q 20s")
_STALL_S = 2.0  # s: a message begun must go on arriving
_MAX_REJECTED = 256  # reasons kept in ``rejected`` (the newest)

# OpenIGTLink STATUS codes (Documents/Protocol/status.md)
STATUS_UNKNOWN_ERROR = 2
STATUS_BUSY = 6
STATUS_TIME_OUT = 7
STATUS_OVERFLOW = 8
STATUS_CHECKSUM_ERROR = 9
STATUS_ILLEGAL = 12
STATUS_VERSION_UNKNOWN = 17


@dataclasses.dataclass(frozen=True)
class IgtlTwinSettings:
    """Attributes
    ----------
    host, port : bind address and port (0: any free one; OpenIGTLink's is 18944).
    allow_remote : accept peers other than loopback (an isolated network only).
    max_body_bytes : largest message body accepted (16 MiB: a 512 × 512 float32 slice is 1).
    max_connections : peers served at once.
    idle_timeout_s : a connection that sends nothing this long (and is not streaming) closes.
    max_kept_names, max_kept_bytes : what ``received`` keeps (newest per name; oldest dropped).
    fov_mm, matrix, thickness_mm : the slice a PLANE_0 is imaged with (square FOV).
    sequence : frame timing between START_SEQUENCE and STOP_SEQUENCE.
    """

    host: str = "127.0.0.1"
    port: int = 18944
    allow_remote: bool = False
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES
    max_connections: int = 8
    idle_timeout_s: float = 60.0
    max_kept_names: int = 32
    max_kept_bytes: int = 8 * 2**20
    fov_mm: float = 300.0
    matrix: int = 256
    thickness_mm: float = 5.0
    sequence: RealtimeSequence = RealtimeSequence()


def status_message(code: int, error_name: str, text: str, device_name: str = "TWIN") -> bytes:
    """One OpenIGTLink STATUS message (header version 1), packed: ``code`` (uint16),
    sub-code 0, ``error_name`` (at most 20 bytes) and ``text`` (NUL-terminated)."""
    body = _STATUS.pack(code, 0, error_name.encode("ascii", "replace")[:20])
    body += text.encode("utf-8", "replace")[:4096] + b"\0"
    now = time.time()
    sec = int(now)
    frac = int((now - sec) * 2**32) & 0xFFFFFFFF
    header = _HEADER.pack(
        1, b"STATUS", device_name.encode("ascii", "replace")[:20], sec, frac, len(body), CRC64(body)
    )
    return header + body


class _Refused(Exception):
    """A message refused with STATUS ``code`` / ``error_name``; ``fatal``: the connection ends."""

    def __init__(self, code: int, error_name: str, text: str, device: str, fatal: bool):
        super().__init__(text)
        self.code, self.error_name, self.text = code, error_name, text
        self.device, self.fatal = device, fatal


class _PeerGone(Exception):
    pass


def _recv_exact(sock: socket.socket, n: int, deadline: float) -> bytes:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError
        sock.settimeout(left)
        k = sock.recv_into(view[got:], min(n - got, 1 << 20))
        if not k:
            raise _PeerGone
        got += k
    return bytes(buf)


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
        self.rejected: list[str] = []
        self.images_sent = 0
        self.dropped = 0  # messages dropped from ``received`` (or never kept: too large)
        self._kept: collections.OrderedDict[str, tuple[object, int]] = collections.OrderedDict()
        self._kept_bytes = 0
        self._lock = threading.Lock()
        self._server: LimitedTCPServer | None = None
        self._stop = threading.Event()

    @property
    def received(self) -> dict[str, object]:
        """The newest message per device name (at most ``max_kept_names``), oldest first."""
        with self._lock:
            return {name: m for name, (m, _) in self._kept.items()}

    @property
    def connections(self) -> int:
        return 0 if self._server is None else self._server.connections

    def plane_from_transform(self, matrix) -> ScanPlane:
        s = self.settings
        return ScanPlane.from_igtl_plane_transform(
            matrix, (s.fov_mm / s.matrix,) * 2, (s.matrix, s.matrix), s.thickness_mm
        )

    def start(self) -> IgtlTwin:
        twin = self

        class Handler:
            def __init__(self, request, client_address, server):
                twin._serve(request, client_address)

        s = self.settings
        self._server = LimitedTCPServer(
            (s.host, s.port),
            Handler,
            max_connections=s.max_connections,
            refusal=lambda reason: status_message(STATUS_BUSY, "CONNECTION_LIMIT", reason),
            allow_peer=None if s.allow_remote else is_loopback,
        ).start("igtl-twin")
        return self

    @property
    def port(self) -> int:
        return self._server.server_address[1]

    @property
    def address(self) -> str:
        return f"{self.settings.host}:{self.port}"

    def close(self) -> None:
        """Stop accepting, close every connection, end the threads (idempotent; within ~2 s
        whatever the peers do)."""
        self._stop.set()
        if self._server is not None:
            self._server.close(timeout_s=2.0)
            self._server = None

    def __enter__(self) -> IgtlTwin:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ one connection

    def _reject(self, peer: str, text: str) -> None:
        with self._lock:
            self.rejected.append(f"{peer}: {text}")
            del self.rejected[:-_MAX_REJECTED]

    def _keep(self, name: str, message, nbytes: int) -> None:
        s = self.settings
        with self._lock:
            old = self._kept.pop(name, None)
            if old is not None:
                self._kept_bytes -= old[1]
            if nbytes > s.max_kept_bytes:
                self.dropped += 1
                return
            self._kept[name] = (message, nbytes)
            self._kept_bytes += nbytes
            while len(self._kept) > s.max_kept_names or self._kept_bytes > s.max_kept_bytes:
                _, (_, n) = self._kept.popitem(last=False)
                self._kept_bytes -= n
                self.dropped += 1

    def _read(self, sock: socket.socket, timeout_s: float):
        """(device name, body size, pyigtl message or None for a type pyigtl does not know);
        ``TimeoutError`` when no message starts within ``timeout_s``; ``_Refused``."""
        first = _recv_exact(sock, 1, time.monotonic() + timeout_s)
        try:
            header = first + _recv_exact(sock, _HEADER.size - 1, time.monotonic() + _STALL_S)
        except TimeoutError:
            raise _Refused(
                STATUS_TIME_OUT,
                "STALLED",
                f"header stalled for {_STALL_S} s mid-message",
                "TWIN",
                fatal=True,
            ) from None
        version, kind_raw, name_raw, _, _, size, crc = _HEADER.unpack(header)
        kind = kind_raw.rstrip(b"\0 ").decode("ascii", "replace")
        device = name_raw.rstrip(b"\0 ").decode("ascii", "replace")
        what = f"{kind} {device!r}"
        cap = self.settings.max_body_bytes
        if size > cap:
            raise _Refused(
                STATUS_OVERFLOW,
                "BODY_TOO_LARGE",
                f"{what}: body of {size} bytes over the cap of {cap}; not read, connection "
                "closed (send smaller messages)",
                device,
                fatal=True,
            )
        try:
            body = _recv_exact(sock, size, time.monotonic() + _STALL_S + size / 1e7)
        except TimeoutError:
            raise _Refused(
                STATUS_TIME_OUT,
                "STALLED",
                f"{what}: body of {size} bytes stalled mid-message",
                device,
                fatal=True,
            ) from None
        if CRC64(body) != crc:
            raise _Refused(
                STATUS_CHECKSUM_ERROR,
                "CRC_MISMATCH",
                f"{what}: CRC-64 mismatch; the stream cannot be trusted, connection closed",
                device,
                fatal=True,
            )
        # the framing is intact from here: a refusal leaves the connection open
        if version not in (1, 2, 3):
            raise _Refused(
                STATUS_VERSION_UNKNOWN,
                "BAD_VERSION",
                f"{what}: header version {version}; expected 1, 2 or 3",
                device,
                fatal=False,
            )
        try:
            fields = MessageBase.parse_header(header)
        except UnicodeDecodeError as err:
            raise _Refused(
                STATUS_ILLEGAL,
                "BAD_HEADER",
                f"{what}: type or device name is not UTF-8 ({err})",
                device,
                fatal=False,
            ) from None
        message = MessageBase.create_message(fields["message_type"])
        if message is None:
            return fields["device_name"], size, None
        try:
            message.unpack(fields, body)
        except Exception as err:  # pyigtl's decoders raise anything (even TypeError)
            raise _Refused(
                STATUS_ILLEGAL,
                "BAD_BODY",
                f"{what}: unreadable body ({type(err).__name__}: {err})",
                device,
                fatal=False,
            ) from None
        return fields["device_name"], size, message

    def _plane(self, message) -> ScanPlane:
        try:
            matrix = np.asarray(message.matrix, dtype=float)
            return self.plane_from_transform(matrix)
        except (FeedbackError, ValueError, TypeError, np.linalg.LinAlgError) as err:
            raise _Refused(
                STATUS_ILLEGAL,
                "BAD_PLANE",
                f"TRANSFORM 'PLANE_0': {err}; expected a finite rigid transform (RAS: read, "
                "phase, normal, centre)",
                "PLANE_0",
                fatal=False,
            ) from None

    def _image(self, sock, plane: ScanPlane) -> None:
        pixels = np.asarray(self.render(plane), dtype=np.float32)
        send_message(sock, image_message(pixels, plane, "IMAGE_0"))
        self.images_sent += 1

    def _serve(self, sock: socket.socket, address) -> None:  # noqa: C901 - one loop per peer
        peer = f"{address[0]}:{address[1]}"
        idle_s = self.settings.idle_timeout_s
        interval = self.settings.sequence.frame_interval_s
        plane = None
        streaming = False
        last_heard = next_frame = time.monotonic()
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                active = streaming and plane is not None
                if not active and now - last_heard >= idle_s:
                    raise _Refused(
                        STATUS_TIME_OUT,
                        "IDLE_TIMEOUT",
                        f"nothing received for {idle_s:g} s; connection closed",
                        "TWIN",
                        fatal=True,
                    )
                if active:
                    wait = max(0.0, next_frame - now)
                else:
                    wait = min(0.5, last_heard + idle_s - now)
                try:
                    name, size, message = self._read(sock, max(wait, 1e-3))
                except TimeoutError:
                    message = name = None
                except _Refused as err:
                    self._reject(peer, f"{err.error_name}: {err.text}")
                    _tell(
                        sock,
                        status_message(err.code, err.error_name, err.text, err.device or "TWIN"),
                    )
                    if err.fatal:
                        return
                    last_heard = time.monotonic()
                    continue
                if name is not None:
                    last_heard = time.monotonic()
                if message is not None:
                    self._keep(name, message, size)
                    if isinstance(message, pyigtl.TransformMessage) and name == "PLANE_0":
                        try:
                            plane = self._plane(message)
                        except _Refused as err:
                            self._reject(peer, f"{err.error_name}: {err.text}")
                            _tell(
                                sock, status_message(err.code, err.error_name, err.text, err.device)
                            )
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
        except _Refused as err:  # the idle timeout
            self._reject(peer, f"{err.error_name}: {err.text}")
            _tell(sock, status_message(err.code, err.error_name, err.text))
        except (_PeerGone, OSError):
            pass  # the peer went away (or close() shut the connection)
        except Exception as err:  # a bug of the twin: logged with its traceback, peer told
            _log.exception("OpenIGTLink twin: internal error serving %s", peer)
            self._reject(peer, f"INTERNAL_ERROR: {type(err).__name__}: {err}")
            _tell(
                sock,
                status_message(
                    STATUS_UNKNOWN_ERROR, "INTERNAL_ERROR", f"{type(err).__name__}: {err}"
                ),
            )


def _tell(sock: socket.socket, data: bytes, timeout_s: float = 1.0) -> None:
    """Best effort: a STATUS to a peer that may be gone or not reading."""
    try:
        sock.settimeout(timeout_s)
        sock.sendall(data)
    except OSError:
        pass
