"""The scanner through Siemens Access-i: REST over HTTPS and images over a secure websocket.

The procedure's calls (thesis II-F, Fig. 3), in the scanner's paths and JSON shapes as the
public MIT ``accessi`` client (v0.0.8) uses them: check the remote service is active →
register (the site licence) → request host control → list the templates and open the
interactive one → set the slice (orientation normal/phase/read and position, in PCS) →
choose raw 16-bit images → connect the image websocket → start → frames → stop → release
control → deregister. ``AccessiClient`` is a context manager: its exit stops a running
template, closes the websocket, releases control and deregisters, also after an exception.

Every call has ``timeout_s``; a failure raises ``ScannerError`` naming the call and the
scanner's reason (``result.reason``), or the transport's error.

Images: a reader thread keeps only the **newest** frame (the backlog is dropped and counted:
``ImageFrame.dropped``), so a consumer slower than the sequence always works on the latest
slice. ``next_frame(timeout_s)`` waits for a frame newer than the last one returned and raises
``ScannerError`` when the stream stalls. A frame carries the geometry it was acquired at
(``slice``: centre, normal, phase, read in PCS, pixel spacing); ``check_plane`` compares it
with the plane commanded, so a frame from a stale or wrong plane is caught, not used. A damaged
image message (cut short, pixel data that is not base64 or does not fill rows × columns) is
refused with ``ImageMessageError`` (``parse_image_message``): never a garbage frame.

Position frames: Access-i calls the scanner's device frame "DCS" (``scanner_device`` here,
not the thesis's DCS). The public client sets positions there only; this client sets them in
PCS (``setSlicePositionPcs``, ``{"sag", "cor", "tra"}`` as for the orientation) unless given
``scanner_device_from_pcs``, then with ``setSlicePositionDcs``.

Transport: ``requests`` (REST; GET calls carry a JSON body, as the scanner expects) and
``websockets`` (the stream). The scanner's certificate is self-signed: pin it with
``verify=<its PEM file>``. Verification is on by default; it is off only with an explicit
``insecure=True`` (the public client's default, an isolated network only); ``verify=False``
alone is refused. A certificate file that is missing or unreadable is a ``ScannerError``
naming the path.

Every reply is checked before it is used: a REST reply that is not a JSON object with a
``result {success, reason}``, that lacks the field a call reads (``sessionId``, ``value``) or
has it of the wrong type, or is longer than ``max_reply_bytes``, is a ``ScannerError`` naming
the call; an image message is ``parse_image_message``'s. No other exception comes out of a
reply, whatever the scanner sends.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import json
import os
import ssl
import threading
import time

import numpy as np
import requests
from websockets.exceptions import ConnectionClosed, InvalidMessage, WebSocketException
from websockets.sync.client import connect as ws_connect

from .. import frames
from ..errors import FeedbackError, ImageMessageError, ScannerError
from ..feedback.scanplane import ScanPlane

__all__ = [
    "AccessiSettings",
    "AccessiClient",
    "ImageFrame",
    "plane_mismatch",
    "check_plane",
    "parse_image_message",
    "ImageMessageError",
    "acquisition_time",
    "DEFAULT_LICENCE",
]

#: The licence fields ``register`` sends (the site's own ``Hash`` and dates go here).
DEFAULT_LICENCE = {
    "Name": "sunram_lab",
    "Comment": None,
    "StartDate": "20240101",
    "WarnDate": "20391215",
    "ExpireDate": "20400115",
    "SystemId": "99999999999999",
    "IsReadOptionAvailable": True,
    "IsExecuteOptionAvailable": True,
    "IsAdvancedOptionAvailable": True,
    "Version": "1.0",
    "Hash": "",
}


@dataclasses.dataclass(frozen=True)
class AccessiSettings:
    """Where the scanner is and how to talk to it.

    Attributes
    ----------
    host : scanner host (its address on the isolated network; 127.0.0.1 for the twin).
    port, ws_port : REST and websocket ports (7787, 7788).
    version : API version in the path ("v2").
    timeout_s : timeout of every REST call and of one attempt at opening the websocket.
    handshake_attempts : how many times the websocket's opening handshake is tried before the
        stream counts as unreachable. A TLS + websocket handshake that takes 0.3 s on a quiet
        machine can take several seconds on a loaded one (a 2-core machine running a kernel, a
        twin and a test suite); a timed-out handshake is retried, a refused one is not.
    verify : the scanner certificate's PEM path (pinned; the scanner's is self-signed), or
        True (the system's CAs, the default). ``False`` is refused unless ``insecure``.
    insecure : True to turn certificate verification off (an isolated network only; the
        public client's default). It must be said explicitly: ``verify=False`` alone is
        refused, and ``insecure`` with a pinned certificate is a contradiction, refused too.
    licence : the licence fields (``DEFAULT_LICENCE`` with the site's ``Hash``).
    client_name : the informal name registered.
    max_reply_bytes : a longer REST reply is refused, not read (the scanner's are kilobytes).
    """

    host: str = "127.0.0.1"
    port: int = 7787
    ws_port: int = 7788
    version: str = "v2"
    timeout_s: float = 2.0
    handshake_attempts: int = 3
    verify: object = True
    licence: dict = dataclasses.field(default_factory=lambda: dict(DEFAULT_LICENCE))
    client_name: str = "sunram_lab"
    insecure: bool = False
    max_reply_bytes: int = 4 * 2**20

    def __post_init__(self):
        if not isinstance(self.insecure, bool):
            raise ScannerError(f"insecure: expected True or False, got {self.insecure!r}")
        v = self.verify
        pinned = isinstance(v, str | os.PathLike) and str(v) != ""
        if self.insecure:
            if pinned:
                raise ScannerError(
                    f"Access-i settings: insecure=True with a pinned certificate ({v}) is a "
                    "contradiction: drop insecure to verify against the certificate, or drop "
                    "the certificate to connect without verification"
                )
            return
        if v is True or pinned:
            return
        if v is False or v is None or v == "":
            raise ScannerError(
                f"Access-i settings: verify={v!r} would turn certificate verification off; "
                "pin the scanner's certificate (verify=<its PEM file>) or, on an isolated "
                "network only, set insecure=True explicitly"
            )
        raise ScannerError(
            f"Access-i settings: verify: expected True or the scanner certificate's PEM path, "
            f"got {v!r}"
        )

    @property
    def tls_verify(self):
        """What the transports get: False (insecure), True (system CAs) or the PEM path."""
        return False if self.insecure else (True if self.verify is True else str(self.verify))


@dataclasses.dataclass(frozen=True, eq=False)
class ImageFrame:
    """One image from the stream.

    Attributes
    ----------
    pixels : (rows, cols) float32, raw value / ``scale`` (PVC ≈ 1 on the twin).
    raw : (rows, cols) uint16 as sent.
    plane : ``ScanPlane`` of the geometry the frame reports (None if it reports none).
    number : the frame's number in the stream.
    received_s : ``time.monotonic()`` at arrival.
    dropped : frames that arrived after the previous one returned and were skipped.
    acquired_wall_s : the scanner's acquisition time (``acquisitionTime``, seconds since the
        epoch on the scanner's synchronised clock), or None when the message carries none.
    """

    pixels: np.ndarray
    raw: np.ndarray
    plane: ScanPlane | None
    number: int
    received_s: float
    dropped: int = 0
    acquired_wall_s: float | None = None


#: What ``json.loads`` can raise on hostile text: not JSON (``JSONDecodeError``, a
#: ``ValueError``), bytes that are not UTF-8 (``UnicodeDecodeError``, also), not text at all
#: (``TypeError``), nesting deeper than the parser's stack (``RecursionError``).
_JSON_ERRORS = (TypeError, ValueError, RecursionError)
#: What reading fields of an unchecked JSON value can raise, besides our own errors.
_FIELD_ERRORS = (
    KeyError,
    TypeError,
    ValueError,
    AttributeError,
    OverflowError,
    RecursionError,
    binascii.Error,
    FeedbackError,
)
#: The largest rows or columns an image message may claim (a 16384² raw frame is 512 MiB).
MAX_IMAGE_SIDE = 16384
#: Sanity bounds of an image message's numbers (a slice centre, spacings, the pixel scale).
MAX_PCS_MM = 1e5
MAX_SPACING_MM = 1e3
SCALE_RANGE = (1e-30, 1e30)


class _Bad(Exception):
    """A field that is not what the format says (turned into ``ImageMessageError``)."""


def _field(obj, key: str, path: str):
    if not isinstance(obj, dict):
        raise _Bad(f"{path}: expected an object, got {type(obj).__name__}")
    if key not in obj:
        raise _Bad(f"{path}.{key}: missing")
    return obj[key]


def _finite(value, path: str) -> float:
    """A JSON number as a finite float (bool, strings, NaN, ±inf and 1e400 refused)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _Bad(f"{path}: expected a number, got {_clip(value)}")
    try:
        x = float(value)
    except OverflowError:
        raise _Bad(
            f"{path}: expected a finite number, got an int of {value.bit_length()} bits"
        ) from None
    if not np.isfinite(x):
        raise _Bad(f"{path}: expected a finite number, got {x}")
    return x


def _count(value, path: str, lo: int, hi: int) -> int:
    """A JSON integer in [lo, hi] (an integral float such as 64.0 is taken)."""
    x = _finite(value, path)
    if x != int(x) or not lo <= x <= hi:
        raise _Bad(f"{path}: expected an integer in [{lo}, {hi}], got {_clip(value)}")
    return int(x)


def _clip(value, n: int = 60) -> str:
    try:
        text = repr(value)
    except ValueError:  # an int too long for repr
        return f"an integer of {value.bit_length()} bits"
    return text if len(text) <= n else text[: n - 3] + "..."


def _in(x: float, lo: float, hi: float, path: str) -> float:
    if not lo <= x <= hi:
        raise _Bad(f"{path}: expected a value in [{lo:g}, {hi:g}], got {x:g}")
    return x


def _sct(d, path: str, unit: bool = False) -> np.ndarray:
    """A ``{sag, cor, tra}`` object: a PCS point within ±``MAX_PCS_MM`` or a unit vector."""
    v = np.array([_finite(_field(d, k, path), f"{path}.{k}") for k in ("sag", "cor", "tra")])
    if unit:
        n = float(np.sqrt(np.sum(np.clip(v, -2.0, 2.0) ** 2)))
        if np.any(np.abs(v) > 2.0) or abs(n - 1.0) > 0.01:
            raise _Bad(f"{path}: expected a unit vector, got {v.tolist()}")
    elif np.any(np.abs(v) > MAX_PCS_MM):
        raise _Bad(f"{path}: expected a point within ±{MAX_PCS_MM:g} mm, got {v.tolist()}")
    return v


def _frame_number(text) -> int | None:
    """The ``frameNumber`` of a message found by its key (it survives damage to the pixels);
    None when absent or not a plain decimal of at most 18 digits."""
    text = text.decode("utf-8", "replace") if isinstance(text, bytes | bytearray) else str(text)
    i = text.rfind('"frameNumber":')
    if i < 0:
        return None
    digits = ""
    for ch in text[i + len('"frameNumber":') :].lstrip()[:19]:
        if ch not in "0123456789":
            break
        digits += ch
    return int(digits) if digits and len(digits) <= 18 else None


def parse_image_message(text) -> tuple[np.ndarray, float, ScanPlane | None, int] | None:
    """``(raw uint16 (rows, cols), scale, plane or None, number)`` of an image message, or None
    for a message that is not an image (``imageStream`` as its service or request).

    Raises ``ImageMessageError`` (a ``ScannerError``; ``number`` the frame number when it can
    be read) for anything else, and nothing else, whatever ``text`` holds: a message that is
    not JSON (cut short, not UTF-8, nested too deep), pixel data that is not strict base64
    (characters outside the alphabet are refused, not skipped, so damage cannot shorten the
    data unseen) or whose length is not ``rows × columns`` 16-bit values, a missing field, a
    field of the wrong type, or a number that is not finite (NaN, ±inf, 1e400), a count that is
    not a whole number in range (rows and columns in 1..``MAX_IMAGE_SIDE``, frameNumber ≥ 0),
    a scale outside ``SCALE_RANGE``, a slice centre beyond ±``MAX_PCS_MM``, read / phase /
    normal that are not unit vectors, or spacings and thickness outside (0, ``MAX_SPACING_MM``]:
    such a message is never turned into a frame.
    """
    try:
        msg = json.loads(text)
    except _JSON_ERRORS as err:
        n = _frame_number(text) if isinstance(text, str | bytes | bytearray) else None
        size = len(text) if isinstance(text, str | bytes | bytearray) else 0
        raise ImageMessageError(
            f"image stream: an unreadable message, expected JSON, got {size} "
            f"characters that do not parse ({err.__class__.__name__}: {_clip(str(err), 120)}; "
            f"cut short or damaged by the sender; frame number {n if n is not None else 'lost'}): "
            "discarded",
            n,
        ) from err
    if not isinstance(msg, dict):
        raise ImageMessageError(
            f"image stream: expected a JSON object, got {type(msg).__name__}: discarded"
        )
    if "imageStream" not in (msg.get("service"), msg.get("request")):
        return None
    number = _frame_number(text)
    name = f"image message {number}" if number is not None else "an image message"
    try:
        return _read_image(msg, name, number)
    except ImageMessageError:
        raise
    except (_Bad, *_FIELD_ERRORS) as err:
        raise ImageMessageError(
            "image stream: expected response.value.image {data, dimensions {rows, columns}} "
            f"and a slice geometry, got an unreadable message ({name}): {err}: discarded",
            number,
        ) from err


def _read_image(msg: dict, name: str, number: int | None):
    value = _field(_field(msg, "response", "message"), "value", "response")
    image = _field(value, "image", "response.value")
    dims = _field(image, "dimensions", "image")
    rows = _count(_field(dims, "rows", "image.dimensions"), "rows", 1, MAX_IMAGE_SIDE)
    cols = _count(_field(dims, "columns", "image.dimensions"), "columns", 1, MAX_IMAGE_SIDE)
    encoded = _field(image, "data", "image")
    if not isinstance(encoded, str):
        raise _Bad(f"image.data: expected a base64 string, got {type(encoded).__name__}")
    try:
        data = base64.b64decode(encoded, validate=True)
    except (binascii.Error, ValueError) as err:
        raise ImageMessageError(
            f"image stream: {name} is unreadable: its pixel data is not base64 ({err}): discarded",
            number,
        ) from err
    if len(data) != 2 * rows * cols:
        raise ImageMessageError(
            f"image stream: {name} is unreadable: its pixel data holds {len(data)} bytes, "
            f"rows × columns = {rows} × {cols} 16-bit values need {2 * rows * cols}: "
            "discarded",
            number,
        )
    raw = np.frombuffer(data, dtype="<u2").reshape(rows, cols)
    scale = _in(_finite(image.get("scale", 1.0), "image.scale"), *SCALE_RANGE, "image.scale")
    if "acquisitionTime" in value:
        _finite(value["acquisitionTime"], "value.acquisitionTime")
    plane = None
    if "slice" in value:
        sl = value["slice"]
        spacing = _field(sl, "pixelSpacing", "slice")

        def mm(v, path, lo=1e-6):
            return _in(_finite(v, path), lo, MAX_SPACING_MM, path)

        plane = ScanPlane(
            _sct(_field(sl, "positionPcs", "slice"), "slice.positionPcs"),
            _sct(_field(sl, "read", "slice"), "slice.read", unit=True),
            _sct(_field(sl, "phase", "slice"), "slice.phase", unit=True),
            _sct(_field(sl, "normal", "slice"), "slice.normal", unit=True),
            (
                mm(_field(spacing, "row", "slice.pixelSpacing"), "pixelSpacing.row"),
                mm(_field(spacing, "column", "slice.pixelSpacing"), "pixelSpacing.column"),
            ),
            (rows, cols),
            mm(sl.get("thickness", 5.0) if isinstance(sl, dict) else None, "slice.thickness", 0),
        )
    frame_number = _count(value.get("frameNumber", 0), "value.frameNumber", 0, 2**63 - 1)
    return raw, scale, plane, frame_number


def acquisition_time(text) -> float | None:
    """The ``acquisitionTime`` (s since the epoch) of an image message, or None without a
    finite one. Found by its key (base64 pixel data holds no quotes), so the message is not
    parsed twice; ``parse_image_message`` refuses a message whose time is not finite."""
    text = text.decode("utf-8", "replace") if isinstance(text, bytes | bytearray) else str(text)
    key = '"acquisitionTime":'
    i = text.rfind(key)
    if i < 0:
        return None
    tail = text[i + len(key) :].lstrip()[:64]
    number = ""
    for ch in tail:
        if ch not in "0123456789.eE+-":
            break
        number += ch
    try:
        t = float(number)
    except ValueError:
        return None
    return t if np.isfinite(t) else None


def plane_mismatch(a: ScanPlane, b: ScanPlane) -> tuple[float, float]:
    """``(distance_mm, angle_rad)`` between two slices: the distance between their centres
    and the largest angle between their read, phase and normal."""
    dist = float(np.linalg.norm(a.centre_pcs_mm - b.centre_pcs_mm))
    angles = [
        np.arccos(np.clip(u @ v, -1.0, 1.0))
        for u, v in ((a.read, b.read), (a.phase, b.phase), (a.normal, b.normal))
    ]
    return dist, float(max(angles))


def check_plane(
    frame: ImageFrame, commanded: ScanPlane, tol_mm: float = 0.5, tol_rad: float = 0.01
) -> None:
    """Raise ``ScannerError`` when ``frame`` was not acquired at ``commanded`` (its centre more
    than ``tol_mm`` away, or an axis more than ``tol_rad`` off), or reports no geometry."""
    if frame.plane is None:
        raise ScannerError(f"frame {frame.number}: no slice geometry; cannot check its plane")
    dist, angle = plane_mismatch(frame.plane, commanded)
    if dist > tol_mm or angle > tol_rad:
        raise ScannerError(
            f"frame {frame.number} is from the wrong plane: {dist:.2f} mm and "
            f"{np.degrees(angle):.2f}° from the plane commanded (tolerance {tol_mm} mm, "
            f"{np.degrees(tol_rad):.2f}°); drop it and wait for a frame of the new plane"
        )


class AccessiClient:
    """Access-i client for the procedure's calls (see the module docstring).

    Examples
    --------
    ::

        with AccessiClient(AccessiSettings(host="192.168.2.2", verify="scanner.pem")) as mr:
            mr.open_interactive()
            mr.set_slice(plane)
            mr.connect_images()
            mr.start()
            frame = mr.next_frame(timeout_s=1.0)
            check_plane(frame, plane)
    """

    def __init__(self, settings: AccessiSettings = AccessiSettings(), scanner_device_from_pcs=None):
        self.settings = settings
        self.scanner_device_from_pcs = (
            None
            if scanner_device_from_pcs is None
            else frames.check_transform(scanner_device_from_pcs, "scanner_device_from_pcs")
        )
        self.session_id: str | None = None
        self.in_control = False
        self.template_id: str | None = None
        self.running = False
        self._http = requests.Session()
        self._http.trust_env = False  # never through a proxy: the scanner is on its own network
        self._ws = None
        self._reader = None
        self._cond = threading.Condition()
        self._latest = None  # (text, received_s)
        self._arrived = 0
        self._returned = 0
        self._last_number = None
        self._ws_error: Exception | None = None

    # ------------------------------------------------------------------ REST

    @property
    def base_url(self) -> str:
        s = self.settings
        return f"https://{s.host}:{s.port}/SRC"

    def call(self, path: str, body: dict | None = None, method: str = "POST") -> dict:
        """One REST call: ``path`` under ``/SRC/<version>/product/`` (or ``remote/...``).

        Returns the reply as a dict; raises ``ScannerError`` naming the call and the reason.
        """
        s = self.settings
        if path.startswith("remote/"):
            url = f"{self.base_url}/product/{path}"
        else:
            url = f"{self.base_url}/{s.version}/product/{path}"
        data = dict(body or {})
        if self.session_id is not None and path != "authorization/register":
            data.setdefault("sessionId", self.session_id)
        verify = self._verify()
        try:
            resp = self._http.request(
                method,
                url,
                json=data if (data or method == "POST") else None,
                timeout=s.timeout_s,
                verify=verify,
                stream=True,
            )
            try:
                resp.raise_for_status()
                content = self._read_capped(resp, path)
            finally:
                resp.close()
        except requests.Timeout as err:
            raise ScannerError(f"Access-i {path}: no answer within {s.timeout_s} s") from err
        except (requests.RequestException, OSError, ValueError) as err:
            raise ScannerError(f"Access-i {path}: {err}") from err
        try:
            reply = json.loads(content)
        except _JSON_ERRORS as err:
            raise ScannerError(
                f"Access-i {path}: expected a JSON reply, got {len(content)} bytes that do not "
                f"parse ({err.__class__.__name__}: {_clip(str(err), 120)})"
            ) from err
        if not isinstance(reply, dict):
            raise ScannerError(
                f"Access-i {path}: expected a JSON object as the reply, got "
                f"{type(reply).__name__} {_clip(reply)}"
            )
        result = reply.get("result", {})
        if not isinstance(result, dict):
            raise ScannerError(
                f"Access-i {path}: expected result {{success, reason}} in the reply, got "
                f"{_clip(result)}"
            )
        if result.get("success", False) is not True:
            reason = result.get("reason", "no reason given")
            raise ScannerError(
                f"Access-i {path} refused: {reason if isinstance(reason, str) else _clip(reason)}"
            )
        return reply

    def _read_capped(self, resp, path: str) -> bytes:
        cap = int(self.settings.max_reply_bytes)
        declared = resp.headers.get("Content-Length")
        if declared is not None and declared.strip().isdigit() and int(declared) > cap:
            raise ScannerError(
                f"Access-i {path}: a reply of {int(declared)} bytes is over the cap of {cap} "
                "(max_reply_bytes); not read"
            )
        content = bytearray()
        for chunk in resp.iter_content(65536):
            content += chunk
            if len(content) > cap:
                raise ScannerError(
                    f"Access-i {path}: the reply is over the cap of {cap} bytes "
                    "(max_reply_bytes); not read further"
                )
        return bytes(content)

    def _verify(self):
        """``settings.tls_verify``, after checking a pinned certificate is a readable file."""
        verify = self.settings.tls_verify
        if isinstance(verify, str):
            if not os.path.isfile(verify) or not os.access(verify, os.R_OK):
                raise ScannerError(
                    f"Access-i: the scanner certificate {verify} is missing or unreadable; "
                    "copy the scanner's certificate (PEM) there or point verify at it "
                    "(the twin writes its own: AccessiTwin.cert_path)"
                )
        return verify

    @staticmethod
    def _value(reply: dict, path: str, kind, what: str):
        value = reply.get("value")
        if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
            raise ScannerError(f"Access-i {path}: expected value to be {what}, got {_clip(value)}")
        return value

    def is_active(self) -> bool:
        path = "remote/getIsActive"
        return self._value(self.call(path, method="GET"), path, bool, "true or false")

    def register(self) -> str:
        path = "authorization/register"
        reply = self.call(
            path, {"license": self.settings.licence, "name": self.settings.client_name}
        )
        sid = reply.get("sessionId")
        if not isinstance(sid, str) or not sid or len(sid) > 256 or not sid.isprintable():
            raise ScannerError(
                f"Access-i {path}: expected a sessionId (a non-empty string) in the reply, "
                f"got {_clip(sid)}; the scanner did not register us"
            )
        self.session_id = sid
        return sid

    def request_control(self) -> None:
        self.call("hostControl/requestControl")
        self.in_control = True

    def templates(self) -> list[dict]:
        """The template queue: a list of objects, each with a string ``id``."""
        path = "templateExecution/getTemplates"
        value = self._value(self.call(path, method="GET"), path, list, "a list of templates")
        for t in value:
            if not isinstance(t, dict) or not isinstance(t.get("id"), str):
                raise ScannerError(
                    f"Access-i {path}: expected templates as objects with a string id, got "
                    f"{_clip(t)}"
                )
        return value

    def open_interactive(self, label: str | None = None) -> str:
        """Open the interactive template (the first, or the one labelled ``label``)."""
        found = [
            t
            for t in self.templates()
            if t.get("isInteractive") and (label is None or t.get("label") == label)
        ]
        if not found:
            raise ScannerError(
                f"Access-i: no interactive template{f' labelled {label!r}' if label else ''} "
                "in the queue; load the real-time template at the scanner"
            )
        self.template_id = found[0]["id"]
        self.call("templateModification/open", {"id": self.template_id})
        return self.template_id

    def set_slice(self, plane: ScanPlane) -> None:
        """Orientation (normal, phase, read) in PCS, the centre, FOV, resolution, thickness."""
        g = plane.accessi_slice_group(self.scanner_device_from_pcs)
        if plane.shape[0] != plane.shape[1] or abs(g["fov_mm"][0] - g["fov_mm"][1]) > 1e-6:
            raise ScannerError(
                f"set_slice: a square slice group is set (rows = columns, equal FOV), got "
                f"{plane.shape} and {g['fov_mm']} mm"
            )
        self.call(
            "parameter/standard/setSliceOrientationPcs",
            {
                "index": 0,
                "allowSideEffects": True,
                **{k: g[k] for k in ("normal", "phase", "read")},
            },
        )
        if self.scanner_device_from_pcs is None:
            self.call(
                "parameter/standard/setSlicePositionPcs",
                {"index": 0, "value": g["position_pcs"], "allowSideEffects": True},
            )
        else:
            self.call(
                "parameter/standard/setSlicePositionDcs",
                {"index": 0, "value": g["position_scanner_device"], "allowSideEffects": True},
            )
        self.call("parameter/standard/setFieldOfViewRead", {"value": g["fov_mm"][1]})
        self.call("parameter/standard/setBaseResolution", {"value": g["matrix"][1]})
        self.call("parameter/standard/setSliceThickness", {"value": g["thickness_mm"]})

    def start(self) -> None:
        if self.template_id is None:
            raise ScannerError("Access-i start: open the interactive template first")
        self.call("templateExecution/start", {"id": self.template_id})
        self.running = True

    def stop(self) -> None:
        self.call("templateExecution/stop")
        self.running = False

    def release_control(self) -> None:
        self.call("hostControl/releaseControl")
        self.in_control = False

    def deregister(self) -> None:
        self.call("authorization/deregister")
        self.session_id = None

    # ------------------------------------------------------------------ images

    def _ssl_context(self) -> ssl.SSLContext:
        verify = self._verify()
        if verify is False:
            ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
            ctx.check_hostname = False
            ctx.verify_mode = ssl.CERT_NONE
            return ctx
        try:
            return ssl.create_default_context(cafile=None if verify is True else verify)
        except (OSError, ValueError) as err:  # ssl.SSLError is an OSError
            raise ScannerError(
                f"Access-i: the scanner certificate {verify} cannot be loaded ({err}); "
                "expected a PEM file: copy the scanner's certificate there"
            ) from err

    def connect_images(self, image_format: str = "raw16bit") -> None:
        """Choose the format, connect the image service and open the websocket."""
        self.call("image/setImageFormat", {"value": image_format})
        self.call("image/connectServiceToDefaultWebSocket")
        s = self.settings
        url = f"wss://{s.host}:{s.ws_port}/SRC?sessionId={self.session_id}"
        attempts = max(1, int(s.handshake_attempts))
        for attempt in range(1, attempts + 1):
            try:
                # websockets wants its connection used as a context manager: enter it here,
                # exit in close_images
                self._ws = ws_connect(
                    url,
                    ssl=self._ssl_context(),
                    open_timeout=s.timeout_s,
                    close_timeout=s.timeout_s,
                    max_size=2**24,
                    compression=None,
                    proxy=None,
                ).__enter__()
                break
            except (TimeoutError, InvalidMessage, ConnectionClosed, ConnectionResetError) as err:
                # a handshake that timed out or was cut off (a loaded machine, a scanner that
                # gave up on a slow TLS handshake), not a refusal: try again
                if attempt == attempts:
                    raise ScannerError(
                        f"Access-i image websocket {url}: the opening handshake timed out or "
                        f"was cut off {attempts} times ({s.timeout_s} s each): {err}; check "
                        "the scanner is reachable and not overloaded"
                    ) from err
            except ssl.SSLEOFError as err:  # the peer closed during the TLS handshake
                if attempt == attempts:
                    raise ScannerError(
                        f"Access-i image websocket {url}: the TLS handshake was cut off "
                        f"{attempts} times: {err}; check the scanner is reachable"
                    ) from err
            except (OSError, WebSocketException) as err:
                raise ScannerError(f"Access-i image websocket {url}: {err}") from err
        self._reader = threading.Thread(target=self._read_loop, name="accessi-images", daemon=True)
        self._reader.start()

    def _read_loop(self) -> None:
        try:
            for text in self._ws:
                with self._cond:
                    self._latest = (text, time.monotonic())
                    self._arrived += 1
                    self._cond.notify_all()
        except Exception as err:  # noqa: BLE001 - kept and raised by next_frame
            with self._cond:
                self._ws_error = err
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def next_frame(self, timeout_s: float = 1.0) -> ImageFrame:
        """The newest image frame newer than the last one returned (older ones dropped).

        Raises ``ScannerError`` if none arrives within ``timeout_s`` (a stalled stream) or the
        websocket closed, and ``ImageMessageError`` when the newest message is damaged (it is
        consumed: the next call waits for a newer one).
        """
        if self._ws is None:
            raise ScannerError("next_frame: connect_images() first")
        deadline = time.monotonic() + timeout_s
        while True:
            with self._cond:
                while self._arrived == self._returned:
                    left = deadline - time.monotonic()
                    if self._ws_error is not None or (
                        self._reader is not None and not self._reader.is_alive()
                    ):
                        raise ScannerError(
                            f"Access-i image websocket closed: {self._ws_error or 'by the scanner'}"
                        )
                    if left <= 0:
                        raise ScannerError(
                            f"Access-i image stream: no frame within {timeout_s} s (stalled); "
                            "check the template runs and the slice is set"
                        )
                    self._cond.wait(left)
                text, received = self._latest
                dropped = self._arrived - self._returned - 1
                self._returned = self._arrived
            parsed = parse_image_message(text)
            if parsed is None:
                continue  # a non-image message (tracking, status)
            raw, scale, plane, number = parsed
            return ImageFrame(
                (raw.astype(np.float32) / np.float32(scale)),
                raw,
                plane,
                number,
                received,
                dropped,
                acquisition_time(text),
            )

    def close_images(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            ws.__exit__(None, None, None)
        if self._reader is not None:
            self._reader.join(timeout=self.settings.timeout_s + 1)
            self._reader = None

    # ------------------------------------------------------------------ session

    def __enter__(self) -> AccessiClient:
        if not self.is_active():
            raise ScannerError("Access-i: the remote service is not active on the scanner")
        self.register()
        try:
            self.request_control()
        except ScannerError:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Stop, close the stream, release control, deregister: each tried, in that order;
        the first failure is raised after all were tried."""
        errors = []
        steps = []
        if self.running:
            steps.append(self.stop)
        steps.append(self.close_images)
        if self.in_control:
            steps.append(self.release_control)
        if self.session_id is not None:
            steps.append(self.deregister)
        for step in steps:
            try:
                step()
            except (ScannerError, OSError, WebSocketException) as err:
                errors.append(err)
        self.running = self.in_control = False
        self.session_id = None
        self._http.close()
        if errors:
            raise errors[0]

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.close()
        except ScannerError:
            if exc_type is None:
                raise
