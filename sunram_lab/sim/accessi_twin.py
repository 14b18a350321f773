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

What it checks, as the scanner does: a licence on ``register`` (any, or the one given), a known
``sessionId`` on every call, host control before anything that changes the scanner, an open
or running interactive template before a parameter is set, an orthonormal right-handed
(normal, phase, read) with ``phase = normal × read``. A refusal is ``success: false`` with the
reason.

Frames: while a template runs, every ``frame_interval_s`` (the sequence model's, 1/30 s by
default) the commanded slice is rendered by ``render(plane) -> (rows, cols) float`` (the
phantom resliced, ``sim.realtime``) and sent to every session that connected its image
service, as raw 16-bit (``round(1000 · signal)``, ``image.scale`` = 1000), row-major, with the
slice's geometry (centre, normal, phase, read in PCS, pixel spacing). The twin's slice group
is square: the phase field of view equals the read one, rows = columns = base resolution.

Names this twin adds where the public client gives none (to be matched to the scanner's when
live): ``parameter/standard/setSlicePositionPcs`` / ``getSlicePositionPcs`` (``{"sag", "cor",
"tra"}`` as for the orientation), and the ``slice`` block of an image message.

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
import dataclasses
import datetime
import ipaddress
import json
import shutil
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
from .realtime import RealtimeSequence

__all__ = [
    "AccessiTwinSettings",
    "AccessiTwin",
    "make_self_signed_certificate",
    "PIXEL_SCALE",
    "CORRUPTIONS",
    "corrupt_message",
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
    """Where and how the twin serves.

    Attributes
    ----------
    host : bind address (loopback by default).
    port, ws_port : REST and websocket ports (0: any free one; the scanner's are 7787, 7788).
    licence_hash : the licence ``Hash`` accepted by ``register`` (None: any).
    sequence : the frame timing (``sim.realtime.RealtimeSequence``).
    fov_mm, base_resolution, thickness_mm : the slice group before a client sets it.
    """

    host: str = "127.0.0.1"
    port: int = 7787
    ws_port: int = 7788
    licence_hash: str | None = None
    sequence: RealtimeSequence = RealtimeSequence()
    fov_mm: float = 300.0
    base_resolution: int = 256
    thickness_mm: float = 5.0


def _now() -> str:
    return datetime.datetime.now().strftime("%Y%m%d_%H%M%S.%f")[:-3]


def _ok(**extra) -> dict:
    return {"result": {"success": True, "reason": "ok", "time": _now()}, **extra}


class _Refused(Exception):
    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def _vec(d, keys, name) -> np.ndarray:
    try:
        return np.array([float(d[k]) for k in keys])
    except (KeyError, TypeError, ValueError) as err:
        raise _Refused(f"{name}: expected {{{', '.join(keys)}}}, got {d!r}") from err


def _named(keys, values) -> dict:
    """``{"sag": x, "cor": y, "tra": z}`` (or x, y, z) of a 3-vector, as floats."""
    return {k: float(v) for k, v in zip(keys, values, strict=True)}


_SCT = ("sag", "cor", "tra")
_XYZ = ("x", "y", "z")


class AccessiTwin:
    """The scanner's Access-i service on loopback.

    Parameters
    ----------
    render : ``render(plane: ScanPlane) -> (rows, cols) float`` signal (PVC ≈ 1).
    settings : ``AccessiTwinSettings``.
    scanner_device_from_pcs : (4, 4) PCS mm -> the scanner's device frame (Siemens' "DCS"),
        for the ``...Dcs`` calls; identity: a head-first supine patient with the table at
        the isocentre, where the two coincide.

    ``start()`` / ``close()`` or a ``with`` block; ``close`` shuts both servers and their threads
    and deletes the certificate.
    """

    def __init__(
        self,
        render,
        settings: AccessiTwinSettings = AccessiTwinSettings(),
        scanner_device_from_pcs=None,
    ):
        self.render = render
        self.settings = settings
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
        self.open_template: str | None = None
        self.running_template: str | None = None
        s = settings
        self.slice = {
            "position_pcs": np.zeros(3),
            "normal": np.array([1.0, 0.0, 0.0]),
            "phase": np.array([0.0, 0.0, -1.0]),
            "read": np.array([0.0, 1.0, 0.0]),
            "fov_mm": float(s.fov_mm),
            "base_resolution": int(s.base_resolution),
            "thickness_mm": float(s.thickness_mm),
        }
        self.calls: list[tuple[str, str]] = []  # (method, path) of every request
        self.frames_sent = 0
        self._ws: dict[str, object] = {}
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
        self._http = ThreadingHTTPServer((self.settings.host, self.settings.port), Handler)
        self._http.daemon_threads = True
        self._http.socket = ctx.wrap_socket(self._http.socket, server_side=True)
        self._wss = ws_serve(
            self._ws_handler,
            self.settings.host,
            self.settings.ws_port,
            ssl=ctx,
            max_size=2**16,
            compression=None,
        )
        for target, name in (
            (self._http.serve_forever, "accessi-rest"),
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
        """Shut both servers, end their threads, delete the certificate (idempotent)."""
        self._stop.set()
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        if self._wss is not None:
            with self._lock:
                conns = list(self._ws.values())
            for conn in conns:
                conn.close()
            self._wss.shutdown()
        for t in self._threads:
            t.join(timeout=5)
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

    def handle(self, method: str, path: str, body: dict) -> dict:
        """The reply to one REST call (used by the HTTPS handler)."""
        with self._lock:
            self.calls.append((method, path))
            try:
                return self._dispatch(path, body)
            except _Refused as err:
                return {"result": {"success": False, "reason": err.reason, "time": _now()}}

    def _session(self, body) -> str:
        sid = body.get("sessionId") if isinstance(body, dict) else None
        if sid not in self.sessions:
            raise _Refused(f"invalid sessionId {sid!r}: register first")
        return sid

    def _in_control(self, body) -> str:
        sid = self._session(body)
        if self.control != sid:
            raise _Refused("client not in control: request host control first")
        return sid

    def _editable(self, body) -> str:
        sid = self._in_control(body)
        if self.open_template is None and self.running_template is None:
            raise _Refused("no template open: open the interactive template first")
        return sid

    def _template(self, body) -> dict:
        tid = body.get("id")
        for t in self.templates:
            if t["id"] == tid:
                return t
        raise _Refused(f"unknown template id {tid!r}: see templateExecution/getTemplates")

    def _dispatch(self, path: str, body: dict) -> dict:  # noqa: C901 - one table of calls
        remote = "/SRC/product/remote/"
        base = f"/SRC/{'v2'}/product/"
        if path.startswith(remote):
            call = path[len(remote) :]
            if call == "getIsActive":
                return _ok(value=True, isProductionSystem=False)
            if call == "getVersion":
                return _ok(value="2.0")
            raise _Refused(f"unknown call {path}")
        if not path.startswith(base):
            raise _Refused(f"unknown call {path}")
        call = path[len(base) :]
        s = self.slice
        if call == "authorization/register":
            lic = body.get("license") if isinstance(body, dict) else None
            if not isinstance(lic, dict) or "Hash" not in lic:
                raise _Refused("register: expected a license with a Hash")
            want = self.settings.licence_hash
            if want is not None and lic["Hash"] != want:
                raise _Refused("register: invalid license")
            sid = str(uuid.uuid4())
            self.sessions[sid] = {"name": body.get("name"), "format": None, "images": False}
            return _ok(sessionId=sid, privilegeLevel="advanced")
        sid = self._session(body)
        if call == "authorization/getIsRegistered":
            return _ok(value=True, privilegeLevel="advanced")
        if call == "authorization/deregister":
            if self.control == sid:
                self.control = None
            self.sessions.pop(sid)
            conn = self._ws.pop(sid, None)
            if conn is not None:
                conn.close()
            return _ok()
        if call == "hostControl/getState":
            mine, free = self.control == sid, self.control is None
            return _ok(
                value={
                    "hasControl": mine,
                    "canRequestControl": free,
                    "canReleaseControl": mine,
                    "cannotRequestControlReason": "clientInControl" if not free else "none",
                }
            )
        if call == "hostControl/requestControl":
            if self.control not in (None, sid):
                raise _Refused("cannot request control: another client is in control")
            self.control = sid
            return _ok()
        if call == "hostControl/releaseControl":
            self._in_control(body)
            self.control = None
            return _ok()
        if call == "templateExecution/getTemplates":
            return _ok(value=self.templates)
        if call == "templateExecution/getState":
            running = self.running_template
            return _ok(
                value={
                    "runningTemplate": next(
                        (t for t in self.templates if t["id"] == running), None
                    ),
                    "canStart": running is None,
                    "canStop": running is not None,
                    "executionState": "scanning" if running else "idle",
                }
            )
        if call == "templateExecution/start":
            self._in_control(body)
            t = self._template(body)
            if not t["isInteractive"]:
                raise _Refused("the twin runs interactive templates only")
            self.running_template = t["id"]
            return _ok()
        if call == "templateExecution/stop":  # always allowed to a registered client
            self.running_template = None
            return _ok()
        if call == "templateModification/getState":
            return _ok(value={"openTemplate": self.open_template, "canOpen": True})
        if call == "templateModification/open":
            self._in_control(body)
            self.open_template = self._template(body)["id"]
            return _ok()
        if call == "templateModification/close":
            self._in_control(body)
            self.open_template = None
            return _ok()
        if call.startswith("parameter/standard/"):
            return self._parameter(call[len("parameter/standard/") :], body, s)
        if call == "image/setImageFormat":
            self._in_control(body)
            value = body.get("value")
            if value != "raw16bit":
                raise _Refused(f"image format {value!r}: the twin sends raw16bit only")
            self.sessions[sid]["format"] = value
            return _ok()
        if call == "image/connectServiceToDefaultWebSocket":
            self.sessions[sid]["images"] = True
            return _ok()
        if call == "image/getLastSeriesNumber":
            return _ok(value=1)
        if call == "systemInformation/getSystemInfo":
            return _ok(value={"systemModel": "Aera (twin)", "fieldStrength": "1.5"})
        raise _Refused(f"unknown call {path}")

    def _parameter(self, name: str, body: dict, s: dict) -> dict:
        if name.startswith("get"):
            self._session(body)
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
                "getBaseResolution": lambda: _ok(value=s["base_resolution"]),
                "getSliceThickness": lambda: _ok(value=s["thickness_mm"]),
                "getNumberOfSliceGroups": lambda: _ok(value=1),
            }
            if name not in getters:
                raise _Refused(f"unknown parameter call {name}")
            return {k: _jsonable(v) for k, v in getters[name]().items()}
        self._editable(body)
        if body.get("index", 0) != 0:
            raise _Refused(f"slice group {body.get('index')}: the twin has one (index 0)")
        if name in ("setSlicePositionPcs", "setSlicePositionDcs"):
            keys = _SCT if name.endswith("Pcs") else _XYZ
            p = _vec(body.get("value"), keys, "value")
            if name.endswith("Dcs"):
                p = frames.apply(frames.invert(self.scanner_device_from_pcs), p)
            s["position_pcs"] = p
            return _ok(valueSet=_named(keys, _vec(body["value"], keys, "")))
        if name in ("setSliceOrientationPcs", "setSliceOrientationDcs"):
            keys = _SCT if name.endswith("Pcs") else _XYZ
            vecs = {k: _vec(body.get(k), keys, k) for k in ("normal", "phase", "read")}
            if name.endswith("Dcs"):
                back = frames.invert(self.scanner_device_from_pcs)[:3, :3]
                vecs = {k: back @ v for k, v in vecs.items()}
            try:
                ScanPlane(np.zeros(3), vecs["read"], vecs["phase"], vecs["normal"], (1, 1), (1, 1))
            except FeedbackError as err:
                raise _Refused(f"slice orientation: {err}") from err
            for k, v in vecs.items():
                s[k] = v / np.linalg.norm(v)
            return _ok(**{f"{k}Set": body[k] for k in ("normal", "phase", "read")})
        setters = {
            "setFieldOfViewRead": ("fov_mm", float, 10.0, 600.0),
            "setBaseResolution": ("base_resolution", int, 16, 1024),
            "setSliceThickness": ("thickness_mm", float, 0.5, 50.0),
        }
        if name not in setters:
            raise _Refused(f"unknown parameter call {name}")
        key, kind, lo, hi = setters[name]
        try:
            value = kind(body.get("value"))
        except (TypeError, ValueError) as err:
            raise _Refused(f"{name}: expected a number, got {body.get('value')!r}") from err
        if not lo <= value <= hi:
            raise _Refused(f"{name}: {value} outside [{lo}, {hi}]")
        s[key] = value
        return _ok(valueSet=value)

    # ------------------------------------------------------------------ images

    def _ws_handler(self, conn) -> None:
        query = parse_qs(urlsplit(conn.request.path).query)
        sid = (query.get("sessionId") or [None])[0]
        with self._lock:
            known = sid in self.sessions
            if known:
                old = self._ws.get(sid)
                self._ws[sid] = conn
        if not known:
            conn.close(1008, "invalid sessionId: register first")
            return
        if old is not None:
            old.close()
        try:
            for _ in conn:  # the client sends nothing we need; wait for the close
                pass
        except Exception:  # noqa: BLE001 - a dropped client just ends its handler
            pass
        finally:
            with self._lock:
                if self._ws.get(sid) is conn:
                    del self._ws[sid]

    def _message(self, plane: ScanPlane, pixels: np.ndarray, number: int) -> str:
        raw = np.clip(np.rint(pixels * PIXEL_SCALE), 0, 65535).astype("<u2")
        rows, cols = raw.shape
        dr, dc = plane.pixel_spacing_mm
        value = {
            "image": {
                "data": base64.b64encode(raw.tobytes()).decode("ascii"),
                "dimensions": {"columns": int(cols), "rows": int(rows)},
                "format": "raw16bit",
                "scale": PIXEL_SCALE,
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
            "acquisitionTime": time.time() - self._backdate_s,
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

    def _frames_loop(self) -> None:
        interval = self.settings.sequence.frame_interval_s
        next_t = time.monotonic()
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            next_t += interval
            if time.monotonic() - next_t > 5 * interval:
                next_t = time.monotonic() + interval  # rendering fell behind: skip, never queue
            with self._lock:
                if self.running_template is None or self._stall:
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
            pixels = self.render(acquired)
            self.frames_sent += 1
            text = self._message(acquired, np.asarray(pixels, dtype=float), self.frames_sent)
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


class _Handler(BaseHTTPRequestHandler):
    twin: AccessiTwin = None
    timeout = 5  # s: a client that stops mid-request does not hold a thread forever

    def log_message(self, *args):  # quiet: the twin keeps its own record in ``calls``
        pass

    def _serve(self, method: str) -> None:
        length = int(self.headers.get("Content-Length") or 0)
        raw = self.rfile.read(length) if length else b""
        try:
            body = json.loads(raw) if raw else {}
        except json.JSONDecodeError:
            body = None
        if body is None:
            reply = {"result": {"success": False, "reason": "body is not JSON", "time": _now()}}
        else:
            reply = self.twin.handle(method, urlsplit(self.path).path, body or {})
        data = json.dumps(_jsonable(reply)).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self):  # noqa: N802 - http.server's names
        self._serve("GET")

    def do_POST(self):  # noqa: N802
        self._serve("POST")
