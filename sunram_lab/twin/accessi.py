"""The twin scanner behind Siemens Access-i: HTTPS REST + a secure image websocket, on loopback.

``AccessiTwin`` serves the calls a procedure needs under the scanner's paths and JSON shapes
(those of the public MIT ``accessi`` client, v0.0.8): REST under
``/SRC/v2/product/<service>/<call>`` (remote checks under ``/SRC/product/remote/``), JSON
bodies with ``sessionId`` (GET calls carry a body too), replies ``{"result": {"success",
"reason", "time"}, ...}``; images over ``wss://host:<ws_port>/SRC?sessionId=...`` as JSON
``{"service": "imageStream", "request": "image", "response": {"result": ..., "value":
{"image": {"data": base64 uint16, "dimensions": {"columns", "rows"}, ...}, "slice": ...}}}``.

The certificate is self-signed and made at start (an EC P-256 key, valid for 127.0.0.1 and
localhost); ``cert_path`` lets a client pin it instead of switching verification off.

What it checks, as the scanner does (Access-i Developer Guide NX V1.1.2, 2.7): the one
licence hash on ``register`` (``licence_hash``; the privilege level from the licence's option
flags), a known ``sessionId`` on every call (GET calls may carry it in the query, as the guide
writes them, or in a JSON body, as the public client sends it), the privilege a call needs,
host control before anything that changes the scanner (plane, template start, open, close),
an open template before a parameter is set, unit vectors forming an orthonormal right-handed
(normal, phase, read) with ``phase = normal × read``, finite values in range. A refusal is
Access-i's error reply: ``success: false``, ``reason`` the explanation with the guide's reason
code in brackets (``clientNotRegistered``, ``requiresHostControl``, ``licenseInvalid``,
``wrongValueFormat``, ...), ``error`` the code alone. Every malformed request (body too large,
a bad Content-Length, not UTF-8, not JSON, nested too deep, NaN or 1e400, a field of the wrong
type) gets one; the server goes on serving. Limits: ``AccessiTwinSettings`` (environment.md).

Frames: while a template runs (the guide's ``imageStreamStart`` before the first,
``imageStreamEnd`` after stop), every ``frame_interval_s`` (the sequence model's, 1/30 s by
default) the slice (the template's own, a sagittal one through the isocentre, until a client sets
another) is rendered by ``render(plane) -> (rows, cols) float`` (the
phantom resliced, ``world.realtime``) and sent to every session that connected its image
service, as raw 16-bit (``round(1000 · signal)``, ``image.scale`` = 1000), row-major, with the
slice's geometry (centre, normal, phase, read in PCS, pixel spacing). The twin's slice group
is square: the phase field of view equals the read one, rows = columns = base resolution.

The image also carries ``image.coordinates`` in the guide's four systems (mrSlicePcs,
dicomPcs, mrSliceDcs, dicomDcs) and ``dimensions.voxelSize``. Names this twin adds: the
``slice`` block of an image message and ``image.scale`` (read by ``hardware.accessi``).

Faults: ``stall_stream()`` (frames stop, the socket stays open), ``misplace_frames(mm)`` (frames
acquired, and labelled, this far along the commanded plane's normal: the scanner imaging
somewhere other than commanded, as after a slice update it did not take), ``backdate_frames(s)``
(frames stamped ``s`` seconds before they are sent: a reconstruction that lags, or a scanner
clock behind the host's), ``corrupt_images(count, kinds)`` (the next ``count`` image messages, or
every one, damaged as in ``CORRUPTIONS``).

The image corruptions are those that can reach a client at all: TLS authenticates every record,
so bytes damaged on the wire never arrive (the connection drops: a closed stream, not a corrupt
message); what arrives corrupted was sent corrupted, by the scanner's image sender:

``"truncated"``
    the JSON text cut short (half of it sent: a sender that flushes a partly written buffer,
    or a message cut at a gateway's size limit); it does not parse.
``"length"``
    pixel data whose length does not fill ``rows × columns`` (a quarter of it missing: the
    dimensions of one reconstruction sent with the data of another, or a buffer cut short);
    the JSON and the base64 are valid, the rest of the message too, frame number included.
``"base64"``
    pixel data with characters outside the base64 alphabet (a span of it replaced by U+FFFD,
    as a text layer that decodes the payload with replacement does); the frame number survives.
"""

from __future__ import annotations

import base64
import collections
import dataclasses
import datetime
import ipaddress
import json
import math
import secrets
import shutil
import socket
import ssl
import tempfile
import threading
import time
import uuid
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np
from websockets.sync.server import serve as ws_serve

from .. import frames
from ..errors import FeedbackError
from ..feedback.scanplane import ScanPlane
from ..world.realtime import RealtimeSequence, rounded_plane

__all__ = [
    "AccessiTwinSettings",
    "AccessiTwin",
    "make_self_signed_certificate",
    "PIXEL_SCALE",
    "CORRUPTIONS",
    "corrupt_message",
    "new_licence_hash",
    "MAX_POSITION_MM",
]

#: raw 16-bit value of signal 1 (PVC)
PIXEL_SCALE = 1000.0

#: the ways ``AccessiTwin.corrupt_images`` damages an image message (module docstring)
CORRUPTIONS = ("truncated", "length", "base64")


def corrupt_message(value: dict, kind: str) -> str:
    """The image message of ``value`` (its ``response.value``) as JSON text, damaged as
    ``kind`` (one of ``CORRUPTIONS``, module docstring)."""
    value = {**value, "image": dict(value["image"])}
    data = value["image"]["data"]
    if kind == "length":  # valid base64 of three quarters of the pixel bytes
        raw = base64.b64decode(data)
        value["image"]["data"] = base64.b64encode(raw[: (3 * len(raw) // 4) & ~1]).decode()
    elif kind == "base64":  # a span of the text replaced, as a decode with replacement does
        i = len(data) // 3
        value["image"]["data"] = data[:i] + "\ufffd" * 16 + data[i + 16 :]
    elif kind != "truncated":
        raise ValueError(f"corruption {kind!r}: expected one of {CORRUPTIONS}")
    text = json.dumps({"service": "imageStream", "request": "image", "response": _ok(value=value)})
    return text[: len(text) // 2] if kind == "truncated" else text


def make_self_signed_certificate(folder, host: str = "127.0.0.1") -> tuple[Path, Path]:
    """Write ``cert.pem`` and ``key.pem`` (EC P-256, 2 days, SAN: ``host`` and localhost)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "sunram-lab twin scanner")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=2))
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.IPAddress(ipaddress.ip_address(host)), x509.DNSName("localhost")]
            ),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    folder = Path(folder)
    cert_path, key_path = folder / "cert.pem", folder / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    return cert_path, key_path


@dataclasses.dataclass(frozen=True)
class AccessiTwinSettings:
    """Where and how the twin serves, and the limits no client can push it past.

    Attributes
    ----------
    host : bind address (loopback by default).
    port, ws_port : REST and websocket ports (0: any free one; the scanner's are 7787, 7788).
    licence_hash : the licence ``Hash`` ``register`` accepts (None: a fresh random one, read
        back from ``AccessiTwin.licence_hash``); no other hash, and no empty one, registers.
    sequence : the frame timing (``world.realtime.RealtimeSequence``).
    fov_mm, base_resolution, thickness_mm : the slice group before a client sets it.
    stop_requires_control : False (the guide, 2.7.6.2.5: any registered client with the
        execute privilege may stop a running template); True: only the client in control.
    handshake_timeout_s : a TLS (REST) or TLS + websocket handshake not done within this is
        dropped; it runs on the connection's own thread, never the accept thread, so a
        half-open peer holds one connection slot, not the server (10 s: a 2 s bound cut off
        the honest handshakes of a loaded 2-core machine).
    idle_timeout_s : a REST connection silent this long (between or inside requests) is closed.
    max_connections : REST connections served at once; more are closed at accept.
    max_ws_connections : image websockets open at once; more are closed (1013, try again).
    max_body_bytes : the largest REST body read (a larger Content-Length: HTTP 413 and a
        named refusal, the body never read).
    max_ws_message_bytes : the largest websocket message a client may send (larger: closed, 1009).
    reported_plane_decimals : the image messages report the slice position rounded to this
        many decimals of a mm (None: exact; world field ``imaging.reported_plane_decimals``).
    latency : True: each frame is sent ``sequence``'s latency after its acquisition (drawn
        per frame, uniform in ``[latency_min_s, latency_max_s]``; frames stay in order; world
        field ``imaging.latency_s``), stamped with its acquisition time; False: sent when
        acquired.
    drop_rate : probability that a frame is lost (never sent; its number is skipped; world
        field ``imaging.drop_rate``).
    """

    host: str = "127.0.0.1"
    port: int = 7787
    ws_port: int = 7788
    licence_hash: str | None = None
    sequence: RealtimeSequence = RealtimeSequence()
    fov_mm: float = 300.0
    base_resolution: int = 256
    thickness_mm: float = 5.0
    stop_requires_control: bool = False
    handshake_timeout_s: float = 10.0
    idle_timeout_s: float = 10.0
    max_connections: int = 32
    max_ws_connections: int = 8
    max_body_bytes: int = 1 << 20
    max_ws_message_bytes: int = 1 << 16
    reported_plane_decimals: int | None = None
    latency: bool = False
    drop_rate: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.drop_rate < 1.0:
            raise ValueError(f"drop_rate: expected a probability in [0, 1), got {self.drop_rate}")


def new_licence_hash() -> str:
    """A fresh random licence hash (URL-safe text, 256 bits)."""
    return secrets.token_urlsafe(32)


def _now() -> str:
    return datetime.datetime.now().strftime("%Y%m%d_%H%M%S.%f")[:-3]


def _ok(**extra) -> dict:
    return {"result": {"success": True, "reason": "ok", "time": _now()}, **extra}


def _refusal(code: str, text: str) -> dict:
    """Access-i's error reply: ``success: false``, the explanation with the guide's reason code
    in brackets (``reason``), and the code alone (``error``)."""
    return {"result": {"success": False, "reason": f"{text} ({code})", "error": code, "time": _now()}}


class _Refused(Exception):
    """A refusal: ``code`` one of the guide's reason codes, ``text`` what was expected, what
    arrived and what to do."""

    def __init__(self, text: str, code: str = "unknownError"):
        super().__init__(text)
        self.reason = text
        self.code = code


#: the largest |coordinate| of a slice position accepted, mm (beyond: outside any bore)
MAX_POSITION_MM = 5000.0


def _vec(d, keys, name, unit: bool = False) -> np.ndarray:
    try:
        if not isinstance(d, dict):
            raise TypeError(d)
        v = []
        for k in keys:
            x = d[k]
            if isinstance(x, bool) or not isinstance(x, int | float):
                raise TypeError(x)
            v.append(float(x))
        v = np.array(v)
    except (KeyError, TypeError, ValueError, OverflowError) as err:
        raise _Refused(
            f"{name}: expected {{{', '.join(keys)}}} of numbers, got {_short(d)}",
            "wrongValueFormat",
        ) from err
    if not np.all(np.isfinite(v)) or np.abs(v).max() > MAX_POSITION_MM:
        raise _Refused(
            f"{name}: expected finite numbers within ±{MAX_POSITION_MM:g}, got {_short(d)}",
            "wrongValueFormat",
        )
    if unit and abs(np.linalg.norm(v) - 1.0) > 1e-4:
        raise _Refused(
            f"{name}: expected a unit vector (length 1), got length {np.linalg.norm(v):.6g}; "
            "normalise it",
            "wrongValueFormat",
        )
    return v


def _short(v, n: int = 120) -> str:
    text = repr(v)
    return text if len(text) <= n else text[:n] + "…"


def _named(keys, values) -> dict:
    """``{"sag": x, "cor": y, "tra": z}`` (or x, y, z) of a 3-vector, as floats."""
    return {k: float(v) for k, v in zip(keys, values, strict=True)}


_SCT = ("sag", "cor", "tra")
_XYZ = ("x", "y", "z")

#: the privilege levels a licence grants, lowest first (guide 2.7.2)
_LEVELS = ("read", "execute", "advanced")

#: services whose calls need the execute privilege (the rest: read)
_EXECUTE_SERVICES = ("hostControl", "templateExecution", "templateModification", "parameter")

#: services that accept the websocket (dis)connect calls (only ``image`` sends anything)
_WS_SERVICES = (
    "hostControl",
    "systemInformation",
    "templateExecution",
    "templateModification",
    "image",
)

#: nominal measurement time of an interactive template, s (it runs until stopped)
INTERACTIVE_MEASUREMENT_S = 600.0


class AccessiTwin:
    """The scanner's Access-i service on loopback.

    Parameters
    ----------
    render : ``render(plane: ScanPlane) -> (rows, cols) float`` signal (PVC ≈ 1).
    settings : ``AccessiTwinSettings``.
    scanner_device_from_pcs : (4, 4) PCS mm -> the scanner's device frame (Siemens' "DCS"),
        for the ``...Dcs`` calls; identity: a head-first supine patient with the table at
        the isocentre, where the two coincide.
    rng : the frames' latencies and losses (``settings.latency``, ``settings.drop_rate``;
        default: a fresh generator).

    ``licence_hash`` is the one licence hash ``register`` accepts (the settings', or a fresh
    random one). ``start()`` / ``close()`` or a ``with`` block; ``close`` ends within 3 s
    whatever the clients do (idle peers, handshakes never finished), shuts both servers and
    their threads and deletes the certificate.
    """

    def __init__(
        self,
        render,
        settings: AccessiTwinSettings = AccessiTwinSettings(),
        scanner_device_from_pcs=None,
        rng: np.random.Generator | None = None,
    ):
        self.render = render
        self.settings = settings
        lic = settings.licence_hash
        if lic is not None and (not isinstance(lic, str) or not lic.strip()):
            raise ValueError(
                f"licence_hash: expected a non-empty text or None (a fresh one), got {lic!r}"
            )
        self.licence_hash: str = new_licence_hash() if lic is None else lic
        sd = np.eye(4) if scanner_device_from_pcs is None else scanner_device_from_pcs
        self.scanner_device_from_pcs = frames.check_transform(sd, "scanner_device_from_pcs")
        self._lock = threading.RLock()
        self.sessions: dict[str, dict] = {}
        self.control: str | None = None
        ident = lambda: str(uuid.uuid4())  # noqa: E731
        self.templates = [
            {"id": ident(), "label": "Sunram real-time (interactive)", "isInteractive": True},
            {"id": ident(), "label": "T1 3D calibration scan", "isInteractive": False},
        ]
        self.serial_number = "TWIN-" + uuid.uuid4().hex[:8].upper()
        self.open_template: str | None = None
        self.running_template: str | None = None
        self.paused = False
        self._started_at = 0.0
        s = settings
        # the template's own slice (a valid sagittal one), streamed until a client sets another
        self.slice = {
            "position_pcs": np.zeros(3),
            "normal": np.array([1.0, 0.0, 0.0]),
            "phase": np.array([0.0, 0.0, 1.0]),
            "read": np.array([0.0, 1.0, 0.0]),
            "fov_mm": float(s.fov_mm),
            "base_resolution": int(s.base_resolution),
            "thickness_mm": float(s.thickness_mm),
        }
        # (method, path) of the latest requests, (path, reason code) of the latest refusals
        self.calls: collections.deque = collections.deque(maxlen=100_000)
        self.refusals: collections.deque = collections.deque(maxlen=100_000)
        self.frames_sent = 0
        self.frames_acquired = 0  # the frames' numbers (a lost frame leaves a gap)
        self.frames_lost = 0
        self.rng = np.random.default_rng() if rng is None else rng
        self._ws: dict[str, object] = {}
        self._pending_ws: list[tuple[object, str]] = []  # (conn, text) to send outside the lock
        self._stall = False
        self._misplace_mm = 0.0
        self._backdate_s = 0.0
        self._corrupt_left: int | None = 0  # image messages still to damage (None: all)
        self._corrupt_kinds: tuple = CORRUPTIONS
        self.images_corrupted = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._tmp = None
        self._http = self._wss = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> AccessiTwin:
        self._tmp = Path(tempfile.mkdtemp(prefix="sunram-accessi-"))
        self.cert_path, key_path = make_self_signed_certificate(self._tmp, "127.0.0.1")
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        ctx.load_cert_chain(self.cert_path, key_path)
        twin = self

        class Handler(_Handler):
            pass

        Handler.twin = twin
        s = self.settings
        try:
            self._http = _RestServer((s.host, s.port), Handler, ctx, s)
            self._wss = ws_serve(
                self._ws_handler,
                s.host,
                s.ws_port,
                ssl=ctx,
                max_size=s.max_ws_message_bytes,
                compression=None,
                open_timeout=s.handshake_timeout_s,
                close_timeout=0.5,
                ping_interval=None,
            )
        except BaseException:
            self.close()
            raise
        for target, name in (
            (lambda: self._http.serve_forever(poll_interval=0.05), "accessi-rest"),
            (self._wss.serve_forever, "accessi-wss"),
            (self._frames_loop, "accessi-frames"),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    @property
    def port(self) -> int:
        return self._http.server_address[1]

    @property
    def ws_port(self) -> int:
        return self._wss.socket.getsockname()[1]

    @property
    def url(self) -> str:
        return f"https://{self.settings.host}:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"wss://{self.settings.host}:{self.ws_port}"

    def close(self) -> None:
        """Shut both servers, end their threads, delete the certificate (idempotent; within
        3 s whatever the clients do)."""
        self._stop.set()
        http, wss = self._http, self._wss
        closers = []
        if http is not None:

            def close_http():
                http.shutdown()
                http.server_close()
                http.close_connections()

            closers.append(close_http)
        if wss is not None:
            with self._lock:
                conns = list(self._ws.values())

            def close_wss():
                for conn in conns:
                    try:
                        conn.close()
                    except Exception:  # noqa: BLE001 - a peer gone meanwhile
                        pass
                wss.shutdown()

            closers.append(close_wss)
        workers = [threading.Thread(target=c, daemon=True) for c in closers]
        for w in workers:
            w.start()
        deadline = time.monotonic() + 2.5
        for w in workers + self._threads:
            w.join(timeout=max(0.0, deadline - time.monotonic()))
        self._threads = []
        self._http = self._wss = None
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __enter__(self) -> AccessiTwin:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ faults

    def stall_stream(self, stall: bool = True) -> None:
        """Stop sending frames (the websocket stays open)."""
        self._stall = stall

    def misplace_frames(self, offset_mm: float) -> None:
        """Acquire (and label) frames ``offset_mm`` along the commanded plane's normal."""
        self._misplace_mm = float(offset_mm)

    def backdate_frames(self, seconds: float) -> None:
        """Stamp frames ``seconds`` before they are sent (their ``acquisitionTime``)."""
        self._backdate_s = float(seconds)

    def corrupt_images(self, count: int | None = None, kinds=CORRUPTIONS) -> None:
        """Damage the next ``count`` image messages (None: every one until
        ``corrupt_images(0)``), taking the corruptions of ``kinds`` (``CORRUPTIONS``, module
        docstring) in turn. ``images_corrupted`` counts the messages damaged so far."""
        kinds = tuple(kinds)
        unknown = [k for k in kinds if k not in CORRUPTIONS]
        if not kinds or unknown:
            raise ValueError(f"corruptions {kinds!r}: expected some of {CORRUPTIONS}")
        if count is not None and int(count) < 0:
            raise ValueError(f"corrupt_images: count {count} < 0; give a count >= 0 or None")
        with self._lock:
            self._corrupt_kinds = kinds
            self._corrupt_left = None if count is None else int(count)

    # ------------------------------------------------------------------ state

    def plane(self) -> ScanPlane:
        """The commanded slice as a ``ScanPlane`` (PCS)."""
        s = self.slice
        n = s["base_resolution"]
        return ScanPlane(
            s["position_pcs"],
            s["read"],
            s["phase"],
            s["normal"],
            (s["fov_mm"] / n, s["fov_mm"] / n),
            (n, n),
            s["thickness_mm"],
        )

    # ------------------------------------------------------------------ REST

    def handle(self, method: str, path: str, body) -> dict:
        """The reply to one REST call (used by the HTTPS handler): a result, or Access-i's
        error reply (``_refusal``); never an exception, whatever ``body`` holds."""
        with self._lock:
            self.calls.append((method, path))
            try:
                if not isinstance(body, dict):
                    raise _Refused(
                        f"body: expected a JSON object, got {type(body).__name__}",
                        "wrongValueFormat",
                    )
                reply = self._dispatch(path, body)
                json.dumps(_jsonable(reply), allow_nan=False)  # a reply that cannot be sent
                return reply
            except _Refused as err:
                self.refusals.append((path, err.code))
                return _refusal(err.code, err.reason)
            except Exception as err:  # noqa: BLE001 - a twin's slip is an error reply, not a drop
                self.refusals.append((path, "unknownError"))
                return _refusal(
                    "unknownError", f"{path}: the twin failed ({err.__class__.__name__}: {err})"
                )

    def _session(self, body, level: str = "read") -> str:
        sid = body.get("sessionId")
        if not isinstance(sid, str) or sid not in self.sessions:
            raise _Refused(f"invalid sessionId {_short(sid)}: register first", "clientNotRegistered")
        have = self.sessions[sid]["privilege"]
        if _LEVELS.index(have) < _LEVELS.index(level):
            raise _Refused(
                f"this call needs the {level} privilege, the licence grants {have}; "
                "register with a licence that has it",
                "clientPrivilegeInsufficient",
            )
        return sid

    def _in_control(self, body) -> str:
        sid = self._session(body, "execute")
        if self.control != sid:
            raise _Refused(
                "client not in control: request host control first", "requiresHostControl"
            )
        return sid

    def _editable(self, body) -> str:
        sid = self._in_control(body)
        if self.open_template is None:
            raise _Refused(
                "no template open: open the interactive template first", "protocolNotAvailable"
            )
        return sid

    def _template(self, body) -> dict:
        tid = body.get("id")
        for t in self.templates:
            if isinstance(tid, str) and t["id"] == tid:
                return t
        raise _Refused(
            f"unknown template id {_short(tid)}: see templateExecution/getTemplates", "idInvalid"
        )

    def _template_state(self, tid) -> dict:
        t = next((t for t in self.templates if t["id"] == tid), None)
        if t is None:
            return {
                "isApplicable": False,
                "isTemplate": False,
                "isInteractive": False,
                "id": "",
                "label": "",
            }
        return {"isApplicable": True, "isTemplate": True, **t}

    def _stop_running(self) -> None:
        if self.running_template is not None:
            self.running_template = None
            self.paused = False
            self._announce("imageStreamEnd", {})

    def _announce(self, request: str, value: dict) -> None:
        """Queue an image-service message (``imageStreamStart`` / ``imageStreamEnd``) for every
        session that connected its image service (sent by the frames thread)."""
        text = json.dumps({"service": "product/image", "request": request, "response": _ok(value=value)})
        for sid, conn in self._ws.items():
            if self.sessions.get(sid, {}).get("images"):
                self._pending_ws.append((conn, text))

    def _dispatch(self, path: str, body: dict) -> dict:  # noqa: C901 - one table of calls
        remote = "/SRC/product/remote/"
        for version_remote in ("/SRC/v2/product/remote/",):
            if path.startswith(version_remote):
                path = remote + path[len(version_remote) :]
        base = "/SRC/v2/product/"
        if path.startswith(remote):
            call = path[len(remote) :]
            if call == "getIsActive":
                return _ok(value=True, isProductionSystem=False)
            if call == "getVersion":
                return _ok(value="2.0")
            raise _Refused(f"unknown call {_short(path)}: the remote service has getIsActive, getVersion")
        if not path.startswith(base):
            raise _Refused(
                f"unknown call {_short(path)}: expected /SRC/v2/product/<service>/<call>"
            )
        call = path[len(base) :]
        service = call.split("/", 1)[0]
        s = self.slice
        if call == "authorization/register":
            return self._register(body)
        if call == "systemInformation/getSerialNumber":  # needs no session (guide 2.7.5.2.4)
            return _ok(value=self.serial_number)
        op = call.rsplit("/", 1)[-1]
        if service in _WS_SERVICES and op in (
            "connectServiceToDefaultWebSocket",
            "disconnectServiceFromDefaultWebSocket",
            "connectServiceToWebSocket",
            "disconnectServiceFromWebSocket",
            "resendServiceStateViaWebSockets",
        ):
            sid = self._session(body, "read")
            if service == "image" and op.startswith(("connect", "disconnect")):
                self.sessions[sid]["images"] = op.startswith("connect")
            return _ok()
        sid = self._session(body, "execute" if service in _EXECUTE_SERVICES else "read")
        if call == "authorization/getIsRegistered":
            return _ok(value=True, privilegeLevel=self.sessions[sid]["privilege"])
        if call == "authorization/deregister":
            if self.control == sid:
                self._stop_running()
                self.control = None
            self.sessions.pop(sid)
            conn = self._ws.pop(sid, None)
            if conn is not None:
                self._pending_ws.append((conn, None))  # None: close it
            return _ok()
        if call == "hostControl/getState":
            mine, free = self.control == sid, self.control is None
            why = "none"
            if mine:
                why = "clientInControl"
            elif not free:
                why = "anotherClientInControl"
            return _ok(
                value={
                    "hasControl": mine,
                    "canRequestControl": free,
                    "canReleaseControl": mine and self.running_template is None,
                    "cannotRequestControlReason": why,
                }
            )
        if call == "hostControl/requestControl":
            if self.control not in (None, sid):
                raise _Refused(
                    "cannot request control: another client is in control",
                    "anotherClientInControl",
                )
            self.control = sid
            return _ok()
        if call == "hostControl/releaseControl":
            if self.control != sid:
                raise _Refused("client not in control: nothing to release", "clientNotInControl")
            if self.running_template is not None:
                raise _Refused(
                    "cannot release control while a template runs: stop it first", "scanning"
                )
            self.open_template = None  # the twin closes the open template (discarding changes)
            self.control = None
            return _ok()
        if call == "templateExecution/getTemplates":
            return _ok(value=self.templates)
        if call == "templateExecution/getState":
            running = self.running_template
            return _ok(
                value={
                    "runningTemplate": self._template_state(running),
                    "canStart": running is None and self.control == sid,
                    "canStop": running is not None,
                    "canPause": running is not None and not self.paused,
                    "canContinue": running is not None and self.paused,
                    "executionState": "scanning" if running else "idle",
                }
            )
        if call == "templateExecution/getRemainingMeasurementTimeInSeconds":
            if self.running_template is None:
                return _ok(isApplicable=False, value=0.0)
            left = INTERACTIVE_MEASUREMENT_S - (time.monotonic() - self._started_at)
            return _ok(isApplicable=True, value=round(max(0.0, left), 3))
        if call == "templateExecution/start":
            self._in_control(body)
            t = self._template(body)
            if self.running_template is not None:
                raise _Refused(
                    "a template is running: stop it before starting another",
                    "templateExecutionActionInProgress",
                )
            if not t["isInteractive"]:
                raise _Refused(
                    "the twin runs interactive templates only; start the interactive one",
                    "unknownError",
                )
            if self.open_template is None:
                raise _Refused(
                    "an interactive template must be open to start: templateModification/open",
                    "interactiveTemplateNotOpen",
                )
            if self.open_template != t["id"]:
                raise _Refused(
                    "another template is open: start the open one or close it first",
                    "onlyOpenTemplateCanBeStarted",
                )
            self.running_template = t["id"]
            self.paused = False
            self._started_at = time.monotonic()
            self._announce(
                "imageStreamStart",
                {"id": t["id"], "label": t["label"], "isInteractive": t["isInteractive"]},
            )
            return _ok()
        if call == "templateExecution/stop":
            if self.settings.stop_requires_control:
                self._in_control(body)
            if self.running_template is None:
                raise _Refused("no template running: nothing to stop", "noTemplateRunning")
            self._stop_running()
            return _ok()
        if call in ("templateExecution/pause", "templateExecution/continue"):
            self._in_control(body)
            if self.running_template is None:
                raise _Refused("no template running", "noTemplateRunning")
            pause = call.endswith("pause")
            if self.paused == pause:
                raise _Refused(
                    f"the template is {'paused' if pause else 'not paused'} already",
                    "templateExecutionActionInProgress",
                )
            self.paused = pause
            return _ok()
        if call == "templateModification/getState":
            mine = self.control == sid
            return _ok(
                value={
                    "openTemplate": self._template_state(self.open_template),
                    "canOpen": mine and self.open_template is None,
                    "canClose": mine and self.open_template is not None,
                }
            )
        if call == "templateModification/open":
            self._in_control(body)
            tid = self._template(body)["id"]
            if self.open_template not in (None, tid):
                raise _Refused(
                    "another template is open: close it first", "anotherTemplateAlreadyOpen"
                )
            self.open_template = tid
            return _ok()
        if call == "templateModification/close":
            self._in_control(body)
            if self.open_template is None:
                raise _Refused("no template open: nothing to close", "noTemplateOpen")
            self.open_template = None
            return _ok()
        if call.startswith("parameter/standard/"):
            return self._parameter(call[len("parameter/standard/") :], body, s)
        if call == "image/setImageFormat":
            value = body.get("value")
            if value != "raw16bit":
                raise _Refused(
                    f"image format {_short(value)}: the twin sends raw16bit only",
                    "unsupportedImageFormat",
                )
            self.sessions[sid]["format"] = value
            return _ok()
        if call == "image/getLastSeriesNumber":
            return _ok(value=1)
        if call == "systemInformation/getSystemInfo":
            return _ok(
                value={
                    "systemModel": "Aera (twin)",
                    "fieldStrength": "1.5",
                    "gradientType": "XQ",
                    "numberOfRxChannels": 48,
                    "softwareVersion": "sunram-lab twin",
                }
            )
        if call == "systemInformation/getIsocenterPosition":
            return _ok(isDefined=True, value=0)
        if call == "systemInformation/getHandballState":
            return _ok(value="idle")
        raise _Refused(f"unknown call {_short(path)}: not served by the twin (environment.md)")

    def _register(self, body: dict) -> dict:
        lic = body.get("license")
        if not isinstance(lic, dict) or not lic.get("Hash"):
            raise _Refused(
                "register: expected a license with a Hash; give the site's licence",
                "noLicenseProvided",
            )
        if lic["Hash"] != self.licence_hash:
            raise _Refused(
                "register: invalid license: its Hash is not this scanner's; use the licence "
                "the twin printed (accessi_licence)",
                "licenseInvalid",
            )
        flags = [lic.get(k) is True for k in (
            "IsReadOptionAvailable", "IsExecuteOptionAvailable", "IsAdvancedOptionAvailable"
        )]
        if not any(flags):
            raise _Refused("register: the license grants no option", "licenseInvalid")
        level = _LEVELS[max(i for i, f in enumerate(flags) if f)]
        name = body.get("name")
        sid = str(uuid.uuid4())
        self.sessions[sid] = {
            "name": name if isinstance(name, str) else None,
            "format": None,
            "images": False,
            "privilege": level,
        }
        return _ok(sessionId=sid, privilegeLevel=level)

    def _index(self, body) -> None:
        index = body.get("index", 0)
        if isinstance(index, str) and index.strip().isdigit():  # a GET query's text
            index = int(index)
        if isinstance(index, bool) or not isinstance(index, int):
            raise _Refused(f"index: expected a whole number, got {_short(index)}", "wrongValueFormat")
        if index != 0:
            raise _Refused(
                f"slice group {index}: the twin has one (index 0)", "parameterNotAvailable"
            )

    def _parameter(self, name: str, body: dict, s: dict) -> dict:
        if name.startswith("get"):
            self._session(body, "execute")
            self._index(body)
            sd = frames.apply(self.scanner_device_from_pcs, s["position_pcs"])
            rot = self.scanner_device_from_pcs[:3, :3]
            getters = {
                "getSlicePositionPcs": lambda: _ok(value=_named(_SCT, s["position_pcs"])),
                "getSlicePositionDcs": lambda: _ok(value=_named(_XYZ, sd)),
                "getSliceOrientationPcs": lambda: _ok(
                    **{k: _named(_SCT, s[k]) for k in ("normal", "phase", "read")}
                ),
                "getSliceOrientationDcs": lambda: _ok(
                    **{k: _named(_XYZ, rot @ s[k]) for k in ("normal", "phase", "read")}
                ),
                "getFieldOfViewRead": lambda: _ok(value=s["fov_mm"]),
                "getFieldOfViewPhase": lambda: _ok(value=s["fov_mm"]),
                "getBaseResolution": lambda: _ok(value=s["base_resolution"]),
                "getPhaseResolution": lambda: _ok(value=1.0),
                "getSliceThickness": lambda: _ok(value=s["thickness_mm"]),
                "getNumberOfSliceGroups": lambda: _ok(value=1),
                "getNumberOfSlices": lambda: _ok(value=1),
            }
            if name not in getters:
                raise _Refused(
                    f"parameter {_short(name)}: not served by the twin", "parameterNotAvailable"
                )
            return {k: _jsonable(v) for k, v in getters[name]().items()}
        self._editable(body)
        self._index(body)
        if name in ("setSlicePositionPcs", "setSlicePositionDcs"):
            keys = _SCT if name.endswith("Pcs") else _XYZ
            given = _vec(body.get("value"), keys, "value")
            p = given
            if name.endswith("Dcs"):
                p = frames.apply(frames.invert(self.scanner_device_from_pcs), p)
            s["position_pcs"] = p
            return _ok(valueSet=_named(keys, given))
        if name in ("setSliceOrientationPcs", "setSliceOrientationDcs"):
            keys = _SCT if name.endswith("Pcs") else _XYZ
            given = {k: _vec(body.get(k), keys, k, unit=True) for k in ("normal", "phase", "read")}
            vecs = given
            if name.endswith("Dcs"):
                back = frames.invert(self.scanner_device_from_pcs)[:3, :3]
                vecs = {k: back @ v for k, v in given.items()}
            try:
                ScanPlane(np.zeros(3), vecs["read"], vecs["phase"], vecs["normal"], (1, 1), (1, 1))
            except FeedbackError as err:
                raise _Refused(f"slice orientation: {err}", "wrongValueFormat") from err
            for k, v in vecs.items():
                s[k] = v / np.linalg.norm(v)
            return _ok(**{f"{k}Set": _named(keys, given[k]) for k in ("normal", "phase", "read")})
        setters = {
            "setFieldOfViewRead": ("fov_mm", float, 10.0, 600.0),
            "setBaseResolution": ("base_resolution", int, 16, 1024),
            "setSliceThickness": ("thickness_mm", float, 0.5, 50.0),
        }
        if name not in setters:
            raise _Refused(
                f"parameter {_short(name)}: not served by the twin", "parameterNotAvailable"
            )
        key, kind, lo, hi = setters[name]
        raw = body.get("value")
        try:
            ok = (
                not isinstance(raw, bool)
                and isinstance(raw, int | float)
                and math.isfinite(raw)
                and (kind is float or float(raw).is_integer())
            )
        except OverflowError:  # an integer beyond any float
            ok = False
        if not ok:
            want = "a whole number" if kind is int else "a finite number"
            raise _Refused(f"{name}: expected {want}, got {_short(raw)}", "wrongValueFormat")
        value = kind(raw)
        if not lo <= value <= hi:
            raise _Refused(f"{name}: {value} outside [{lo}, {hi}]", "parameterNotEditable")
        s[key] = value
        return _ok(valueSet=value)

    # ------------------------------------------------------------------ images

    def _ws_handler(self, conn) -> None:
        query = parse_qs(urlsplit(conn.request.path).query)
        sid = (query.get("sessionId") or [None])[0]
        with self._lock:
            known = sid in self.sessions
            full = len(self._ws) >= self.settings.max_ws_connections and sid not in self._ws
            if known and not full:
                old = self._ws.get(sid)
                self._ws[sid] = conn
        if not known:
            conn.close(1008, "invalid sessionId: register first")
            return
        if full:
            conn.close(1013, f"at most {self.settings.max_ws_connections} image websockets")
            return
        if old is not None:
            old.close()
        try:
            for _ in conn:  # the client sends nothing we need; wait for the close
                if self._stop.is_set():
                    break
        except Exception:  # noqa: BLE001 - a dropped client (or one over the size cap) ends here
            pass
        finally:
            with self._lock:
                if self._ws.get(sid) is conn:
                    del self._ws[sid]

    def _coordinates(self, plane: ScanPlane) -> dict:
        """The image's geometry in the guide's four systems (2.7.11.3): mrSlicePcs (slice
        centre; read, phase, normal), dicomPcs (centre of the upper-left pixel; row = the
        direction along a row, column = down a column), and the same in the scanner's device
        frame (mrSliceDcs, dicomDcs; x, y, z)."""
        p00 = plane.pcs_from_ics[:3, 3]
        rot = self.scanner_device_from_pcs[:3, :3]

        def dev(v):
            return _named(_XYZ, rot @ v)

        def devp(p):
            return _named(_XYZ, frames.apply(self.scanner_device_from_pcs, p))

        return {
            "mrSlicePcs": {
                "position": _named(_SCT, plane.centre_pcs_mm),
                **{k: _named(_SCT, getattr(plane, k)) for k in ("read", "phase", "normal")},
            },
            "dicomPcs": {
                "position": _named(_SCT, p00),
                "row": _named(_SCT, plane.read),
                "column": _named(_SCT, plane.phase),
                "normal": _named(_SCT, plane.normal),
            },
            "mrSliceDcs": {
                "position": devp(plane.centre_pcs_mm),
                **{k: dev(getattr(plane, k)) for k in ("read", "phase", "normal")},
            },
            "dicomDcs": {
                "position": devp(p00),
                "row": dev(plane.read),
                "column": dev(plane.phase),
                "normal": dev(plane.normal),
            },
        }

    def _message(
        self, plane: ScanPlane, pixels: np.ndarray, number: int, acquired_wall: float | None = None
    ) -> str:
        raw = np.clip(np.rint(pixels * PIXEL_SCALE), 0, 65535).astype("<u2")
        rows, cols = raw.shape
        dr, dc = plane.pixel_spacing_mm
        value = {
            "image": {
                "data": base64.b64encode(raw.tobytes()).decode("ascii"),
                "dimensions": {
                    "columns": int(cols),
                    "rows": int(rows),
                    "voxelSize": {
                        "row": float(dr),
                        "column": float(dc),
                        "slice": float(plane.thickness_mm),
                    },
                },
                "format": "raw16bit",
                "scale": PIXEL_SCALE,
                "rescaling": {"intercept": 0.0, "slope": 1.0 / PIXEL_SCALE},
                "coordinates": self._coordinates(plane),
            },
            "slice": {
                "positionPcs": _named(_SCT, plane.centre_pcs_mm),
                "normal": _named(_SCT, plane.normal),
                "phase": _named(_SCT, plane.phase),
                "read": _named(_SCT, plane.read),
                "pixelSpacing": {"row": float(dr), "column": float(dc)},
                "thickness": plane.thickness_mm,
            },
            "frameNumber": number,
            "acquisitionTime": (time.time() if acquired_wall is None else acquired_wall)
            - self._backdate_s,
        }
        with self._lock:
            damage = self._corrupt_left is None or self._corrupt_left > 0
            if damage:
                kind = self._corrupt_kinds[self.images_corrupted % len(self._corrupt_kinds)]
                self.images_corrupted += 1
                if self._corrupt_left is not None:
                    self._corrupt_left -= 1
        if damage:
            return corrupt_message(value, kind)
        msg = {"service": "imageStream", "request": "image", "response": _ok(value=value)}
        return json.dumps(msg)

    def _flush_pending(self) -> None:
        with self._lock:
            pending, self._pending_ws = self._pending_ws, []
        for conn, text in pending:
            try:
                conn.close() if text is None else conn.send(text)
            except Exception:  # noqa: BLE001 - a client gone meanwhile
                pass

    def _frames_loop(self) -> None:
        interval = self.settings.sequence.frame_interval_s
        next_t = time.monotonic()
        in_flight: collections.deque = collections.deque()  # (due, text, targets), in order
        while True:
            wake = next_t if not in_flight else min(next_t, in_flight[0][0])
            if self._stop.wait(max(0.0, wake - time.monotonic())):
                return
            self._deliver(in_flight)
            if time.monotonic() < next_t:
                continue
            next_t += interval
            if time.monotonic() - next_t > 5 * interval:
                next_t = time.monotonic() + interval  # rendering fell behind: skip, never queue
            self._flush_pending()
            with self._lock:
                if self.running_template is None or self._stall or self.paused:
                    in_flight.clear()  # a stopped stream delivers nothing more
                    continue
                targets = [
                    (sid, conn)
                    for sid, conn in self._ws.items()
                    if self.sessions.get(sid, {}).get("images")
                    and self.sessions[sid].get("format") == "raw16bit"
                ]
                if not targets:
                    continue
                try:
                    plane = self.plane()
                except FeedbackError:
                    continue
                acquired = plane
                if self._misplace_mm:
                    acquired = dataclasses.replace(
                        plane, centre_pcs_mm=plane.centre_pcs_mm + self._misplace_mm * plane.normal
                    )
            self.frames_acquired += 1
            latency = self._latency()  # drawn for every frame, lost or not (one stream)
            lost = self.settings.drop_rate > 0 and self.rng.random() < self.settings.drop_rate
            if lost:
                self.frames_lost += 1
                continue
            # the acquisition's time is taken before the scene is read: a frame stamped after
            # a move was acknowledged shows the robot where that move left it
            acquired_wall, acquired_mono = time.time(), time.monotonic()
            pixels = self.render(acquired)
            reported = rounded_plane(acquired, self.settings.reported_plane_decimals)
            text = self._message(
                reported, np.asarray(pixels, dtype=float), self.frames_acquired, acquired_wall
            )
            due = acquired_mono + latency
            if in_flight:
                due = max(due, in_flight[-1][0])  # a frame never overtakes the one before
            in_flight.append((due, text, targets))
            self._deliver(in_flight)

    def _latency(self) -> float:
        """This frame's acquisition-to-delivery latency, s (0 without ``settings.latency``)."""
        if not self.settings.latency:
            return 0.0
        seq = self.settings.sequence
        return float(self.rng.uniform(seq.latency_min_s, seq.latency_max_s))

    def _deliver(self, in_flight) -> None:
        """Send the frames in flight whose delivery time has come."""
        while in_flight and in_flight[0][0] <= time.monotonic():
            _, text, targets = in_flight.popleft()
            with self._lock:
                if self.running_template is None:
                    in_flight.clear()
                    return
            self.frames_sent += 1
            for _, conn in targets:
                try:
                    conn.send(text)
                except Exception:  # noqa: BLE001 - a client gone mid-send is dropped
                    pass


def _jsonable(v):
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, np.ndarray | np.floating | np.integer):
        return v.tolist()
    return v


def _finite_float(text: str) -> float:
    x = float(text)
    if not math.isfinite(x):
        raise ValueError(f"number {text[:40]} is beyond a double")
    return x


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


def decode_body(raw: bytes) -> dict:
    """The JSON object of a REST body (empty: ``{}``); raises ``_Refused`` (wrongValueFormat)
    for text that is not UTF-8, not JSON, nests too deep, holds NaN / Infinity or a number
    beyond a double, or is not an object."""
    if not raw.strip():
        return {}
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise _Refused(
            f"body is not UTF-8 ({err.reason} at byte {err.start}); send JSON text in UTF-8",
            "wrongValueFormat",
        ) from err
    try:
        body = json.loads(text, parse_float=_finite_float, parse_constant=_no_constant)
    except RecursionError as err:
        raise _Refused(
            "body is not JSON the twin reads: it nests too deep; send a flat JSON object",
            "wrongValueFormat",
        ) from err
    except ValueError as err:  # JSONDecodeError, non-finite numbers, too many digits
        raise _Refused(f"body is not JSON: {_short(str(err))}", "wrongValueFormat") from err
    if not isinstance(body, dict):
        raise _Refused(
            f"body: expected a JSON object, got {type(body).__name__}", "wrongValueFormat"
        )
    return body


class _RestServer(ThreadingHTTPServer):
    """HTTPS on a plain listening socket: each accepted connection gets its own thread, which
    does the TLS handshake (``handshake_timeout_s``) and then serves with ``idle_timeout_s``;
    at most ``max_connections`` at once (more are closed at accept)."""

    daemon_threads = True
    block_on_close = False
    request_queue_size = 64

    def __init__(self, address, handler, ctx: ssl.SSLContext, settings: AccessiTwinSettings):
        self.ctx, self.limits = ctx, settings
        self._active: dict[int, socket.socket] = {}
        self._active_lock = threading.Lock()
        self.connections_refused = 0
        super().__init__(address, handler)

    def verify_request(self, request, client_address) -> bool:
        with self._active_lock:
            if len(self._active) >= self.limits.max_connections:
                self.connections_refused += 1
                return False  # BaseServer closes it
            self._active[id(request)] = request
        return True

    def finish_request(self, request, client_address) -> None:
        try:
            tls = self.ctx.wrap_socket(request, server_side=True, do_handshake_on_connect=False)
        except (OSError, ValueError):
            return
        with self._active_lock:
            self._active[id(request)] = tls
        try:
            tls.settimeout(self.limits.handshake_timeout_s)
            tls.do_handshake()
            tls.settimeout(self.limits.idle_timeout_s)
            self.RequestHandlerClass(tls, client_address, self)
        except (OSError, ValueError):  # a handshake timed out or failed, a peer gone
            pass
        finally:
            try:
                tls.close()
            except OSError:
                pass

    def shutdown_request(self, request) -> None:
        with self._active_lock:
            self._active.pop(id(request), None)
        super().shutdown_request(request)

    def handle_error(self, request, client_address) -> None:  # quiet: one connection's end
        pass

    def close_connections(self) -> None:
        """Wake every connection's thread (its socket shut down), so none outlives ``close``."""
        with self._active_lock:
            socks = list(self._active.values())
        for sock in socks:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except (OSError, ValueError):
                pass


class _Handler(BaseHTTPRequestHandler):
    """One HTTPS connection's requests: the body capped and decoded, GET query parameters
    merged into it, every outcome a JSON reply."""

    twin: AccessiTwin = None
    timeout = None  # the server set the socket's timeout (idle_timeout_s)

    def log_message(self, *args):  # quiet: the twin keeps its own record in ``calls``
        pass

    def _reply(self, reply: dict, status: int = 200) -> None:
        data = json.dumps(_jsonable(reply), allow_nan=False).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        if status != 200:
            self.send_header("Connection", "close")
            self.close_connection = True
        self.end_headers()
        self.wfile.write(data)

    def _serve(self, method: str) -> None:
        cap = self.server.limits.max_body_bytes
        path = urlsplit(self.path).path
        text = self.headers.get("Content-Length")
        if text is None:
            length = 0
        elif text.strip().isascii() and text.strip().isdigit():
            length = int(text.strip())
        else:
            self.twin.refusals.append((path, "wrongValueFormat"))
            self._reply(
                _refusal(
                    "wrongValueFormat",
                    f"Content-Length {_short(text, 40)}: expected a whole number of bytes "
                    "(0 or more); send the body's length",
                ),
                400,
            )
            return
        if length > cap:
            self.twin.refusals.append((path, "wrongValueFormat"))
            self._reply(
                _refusal(
                    "wrongValueFormat",
                    f"body of {length} bytes: the twin reads at most {cap}; send a smaller one",
                ),
                413,
            )
            return
        raw = self.rfile.read(length) if length else b""
        if len(raw) < length:
            self.close_connection = True  # the peer went before its body was sent
            return
        try:
            body = decode_body(raw)
            query = parse_qs(urlsplit(self.path).query, max_num_fields=32)
        except _Refused as err:
            self.twin.refusals.append((path, err.code))
            self._reply(_refusal(err.code, err.reason))
            return
        except ValueError as err:  # too many query fields
            self._reply(_refusal("wrongValueFormat", f"query: {err}"))
            return
        for key, values in query.items():  # GET parameters (the guide's form)
            body.setdefault(key, values[0] if len(values) == 1 else values)
        self._reply(self.twin.handle(method, path, body))

    def do_GET(self):  # noqa: N802 - http.server's names
        self._serve("GET")

    def do_POST(self):  # noqa: N802
        self._serve("POST")
