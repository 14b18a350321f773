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
``verify=<its PEM file>``, or ``verify=False`` (the public client's default) on an isolated
network only.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import json
import ssl
import threading
import time

import numpy as np
import requests
from websockets.exceptions import WebSocketException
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
    verify : the scanner certificate's PEM path (pinned), or False (no verification).
    licence : the licence fields (``DEFAULT_LICENCE`` with the site's ``Hash``).
    client_name : the informal name registered.
    """

    host: str = "127.0.0.1"
    port: int = 7787
    ws_port: int = 7788
    version: str = "v2"
    timeout_s: float = 2.0
    handshake_attempts: int = 3
    verify: object = False
    licence: dict = dataclasses.field(default_factory=lambda: dict(DEFAULT_LICENCE))
    client_name: str = "sunram_lab"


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


def _sct(d) -> np.ndarray:
    return np.array([float(d["sag"]), float(d["cor"]), float(d["tra"])])


def _frame_number(text) -> int | None:
    """The ``frameNumber`` of a message found by its key (it survives damage to the pixels)."""
    text = str(text)
    i = text.rfind('"frameNumber":')
    if i < 0:
        return None
    digits = ""
    for ch in text[i + len('"frameNumber":') :].lstrip():
        if not ch.isdigit():
            break
        digits += ch
    return int(digits) if digits else None


def parse_image_message(text) -> tuple[np.ndarray, float, ScanPlane | None, int] | None:
    """``(raw uint16 (rows, cols), scale, plane or None, number)`` of an image message, or None
    for a message that is not an image (``imageStream`` as its service or request).

    Raises ``ImageMessageError`` (a ``ScannerError``; ``number`` the frame number when it can
    be read) for a message that is not JSON (cut short), pixel data that is not strict base64
    (characters outside the alphabet are refused, not skipped, so damage cannot shorten the
    data unseen) or whose length is not ``rows × columns`` 16-bit values, or a missing field:
    such a message is never turned into a frame.
    """
    try:
        msg = json.loads(text)
    except (TypeError, json.JSONDecodeError) as err:
        n = _frame_number(text)
        raise ImageMessageError(
            f"image stream: an unreadable message, expected JSON, got {len(str(text))} "
            f"characters that do not parse ({err.__class__.__name__}: {err}; cut short or "
            f"damaged by the sender; frame number {n if n is not None else 'lost'}): "
            "discarded",
            n,
        ) from err
    if not isinstance(msg, dict):
        raise ImageMessageError(f"image stream: expected a JSON object, got {str(text)[:80]!r}")
    if "imageStream" not in (msg.get("service"), msg.get("request")):
        return None
    number = _frame_number(text)
    name = f"image message {number}" if number is not None else "an image message"
    try:
        value = msg["response"]["value"]
        image = value["image"]
        rows, cols = int(image["dimensions"]["rows"]), int(image["dimensions"]["columns"])
        try:
            data = base64.b64decode(image["data"], validate=True)
        except (binascii.Error, ValueError) as err:
            raise ImageMessageError(
                f"image stream: {name} is unreadable: its pixel data is not base64 ({err}): "
                "discarded",
                number,
            ) from err
        if rows <= 0 or cols <= 0 or len(data) != 2 * rows * cols:
            raise ImageMessageError(
                f"image stream: {name} is unreadable: its pixel data holds {len(data)} bytes, "
                f"rows × columns = {rows} × {cols} 16-bit values need {2 * rows * cols}: "
                "discarded",
                number,
            )
        raw = np.frombuffer(data, dtype="<u2").reshape(rows, cols)
        scale = float(image.get("scale", 1.0))
        plane = None
        if "slice" in value:
            sl = value["slice"]
            spacing = (float(sl["pixelSpacing"]["row"]), float(sl["pixelSpacing"]["column"]))
            plane = ScanPlane(
                _sct(sl["positionPcs"]),
                _sct(sl["read"]),
                _sct(sl["phase"]),
                _sct(sl["normal"]),
                spacing,
                (rows, cols),
                float(sl.get("thickness", 5.0)),
            )
    except (KeyError, TypeError, ValueError, FeedbackError) as err:
        raise ImageMessageError(
            "image stream: expected response.value.image {data, dimensions {rows, columns}} "
            f"and a slice geometry, got an unreadable message ({name}): {err}",
            number,
        ) from err
    return raw, scale, plane, int(value.get("frameNumber", 0))


def acquisition_time(text) -> float | None:
    """The ``acquisitionTime`` (s since the epoch) of an image message, or None without one.
    Found by its key (base64 pixel data holds no quotes), so the message is not parsed twice."""
    key = '"acquisitionTime":'
    i = str(text).rfind(key)
    if i < 0:
        return None
    tail = str(text)[i + len(key) :].lstrip()
    number = ""
    for ch in tail:
        if ch not in "0123456789.eE+-":
            break
        number += ch
    try:
        return float(number)
    except ValueError:
        return None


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
        try:
            resp = self._http.request(
                method,
                url,
                json=data if (data or method == "POST") else None,
                timeout=s.timeout_s,
                verify=s.verify,
            )
            resp.raise_for_status()
            reply = resp.json()
        except requests.Timeout as err:
            raise ScannerError(f"Access-i {path}: no answer within {s.timeout_s} s") from err
        except (requests.RequestException, ValueError) as err:
            raise ScannerError(f"Access-i {path}: {err}") from err
        result = reply.get("result", {}) if isinstance(reply, dict) else {}
        if not result.get("success", False):
            raise ScannerError(
                f"Access-i {path} refused: {result.get('reason', 'no reason given')}"
            )
        return reply

    def is_active(self) -> bool:
        return bool(self.call("remote/getIsActive", method="GET").get("value"))

    def register(self) -> str:
        reply = self.call(
            "authorization/register",
            {"license": self.settings.licence, "name": self.settings.client_name},
        )
        self.session_id = reply["sessionId"]
        return self.session_id

    def request_control(self) -> None:
        self.call("hostControl/requestControl")
        self.in_control = True

    def templates(self) -> list[dict]:
        return list(self.call("templateExecution/getTemplates", method="GET")["value"])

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
        verify = self.settings.verify
        if verify is False:
            ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
            ctx.check_hostname = False
            ctx.verify_mode = ssl.CERT_NONE
            return ctx
        return ssl.create_default_context(cafile=None if verify is True else str(verify))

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
            except TimeoutError as err:
                # a slow handshake (a loaded machine), not a refusal: try again
                if attempt == attempts:
                    raise ScannerError(
                        f"Access-i image websocket {url}: the opening handshake timed out "
                        f"{attempts} times ({s.timeout_s} s each): {err}; check the scanner "
                        "is reachable and not overloaded"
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
