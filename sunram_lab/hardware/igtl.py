"""OpenIGTLink: the scanner's scan plane and images, and the procedure shown live in 3D Slicer.

The conventions of 3D Slicer's MRI-robot bridges: the scan plane is a TRANSFORM named
``PLANE_0`` in RAS (columns read, phase, normal; translation the slice centre,
``ScanPlane.igtl_plane_transform``); ``START_SEQUENCE`` / ``STOP_SEQUENCE`` are STRING messages;
the scanner answers with IMAGE messages whose (i, j, k) -> RAS matrix gives the slice's
geometry (i along read with the column spacing, j along phase with the row spacing, k along
the normal with the thickness, origin at pixel (0, 0)), so Slicer places the slice where it was
acquired. A command STRING is acknowledged with a STRING ``ACK_<device>`` carrying the same
text. The session also publishes the calibration (``CALIBRATION``, RBF -> RAS), the target
(POINT ``TARGET``), the planned path (POINT ``PLANNED_PATH``) and the needle estimate
(TRANSFORM ``NEEDLE``, its z axis along the needle, at the tip), all in RAS.

Framing: the 58-byte header (version, type, device name, timestamp, body size, CRC-64) is read
first and the body size checked against ``max_body_bytes`` **before** anything is allocated;
the CRC is checked (pyigtl packs it but does not check it on receipt). Messages are packed and
unpacked with pyigtl's classes. OpenIGTLink has no authentication or encryption: loopback or an
isolated network only.
"""

from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pyigtl
from pyigtl.messages import CRC64, MessageBase

from .. import frames
from ..errors import FeedbackError, IgtlError
from ..feedback.scanplane import ScanPlane

__all__ = [
    "HEADER_BYTES",
    "DEFAULT_MAX_BODY_BYTES",
    "parse_header",
    "unpack_body",
    "read_message",
    "send_message",
    "IgtlClient",
    "plane_message",
    "image_message",
    "plane_from_image",
    "calibration_message",
    "target_message",
    "path_message",
    "needle_message",
    "is_loopback",
]

HEADER_BYTES = MessageBase.IGTL_HEADER_SIZE  # 58
#: a 512 × 512 float32 slice is 1 MiB; 16 MiB leaves room and still refuses nonsense sizes
DEFAULT_MAX_BODY_BYTES = 16 * 2**20
_HEADER = struct.Struct("> H 12s 20s II Q Q")
_STALL_S = 2.0  # s: a message begun must go on arriving


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and localhost."""
    return host in ("localhost", "::1") or host.startswith("127.")


def _recv_exact(sock: socket.socket, n: int, deadline: float | None) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            sock.settimeout(left)
        chunk = sock.recv(min(n - len(buf), 1 << 20))
        if not chunk:
            raise IgtlError("OpenIGTLink peer closed the connection")
        buf += chunk
    return bytes(buf)


#: What pyigtl's unpacking can raise on a hostile body: struct.error (cut short), ValueError
#: (a reshape that does not fit, text that is not UTF-8/ASCII), LookupError (an unknown scalar
#: type), TypeError (its unknown-encoding path raises a string), NotImplementedError
#: (subvolumes), ArithmeticError, AttributeError, RecursionError.
_UNPACK_ERRORS = (
    struct.error,
    ValueError,
    LookupError,
    TypeError,
    NotImplementedError,
    ArithmeticError,
    AttributeError,
    RecursionError,
)


def parse_header(header: bytes) -> dict:
    """pyigtl's header fields of a 58-byte header plus ``crc`` (the body's CRC-64); the type
    and device name are checked (printable ASCII type, UTF-8 name) and the header version is
    1 or 2. Raises ``IgtlError`` for anything else."""
    if not isinstance(header, bytes | bytearray) or len(header) != HEADER_BYTES:
        raise IgtlError(f"OpenIGTLink: expected a {HEADER_BYTES}-byte header, got {header[:80]!r}")
    version, kind, name = _HEADER.unpack(header)[:3]
    try:
        fields = MessageBase.parse_header(bytes(header))
    except (UnicodeDecodeError, struct.error, ValueError) as err:
        raise IgtlError(
            f"OpenIGTLink: unreadable header (type {kind!r}, device {name!r}): {err}; "
            "expected an ASCII type and a UTF-8 device name"
        ) from err
    mtype = fields["message_type"]
    if not mtype or not mtype.isascii() or not mtype.isprintable():
        raise IgtlError(f"OpenIGTLink: expected a printable ASCII message type, got {kind!r}")
    if version not in (1, 2):
        raise IgtlError(
            f"OpenIGTLink {mtype} {fields['device_name']!r}: header version {version}, expected "
            "1 or 2"
        )
    fields["crc"] = _HEADER.unpack(header)[6]
    return fields


def unpack_body(fields: dict, body: bytes):
    """The pyigtl message of a header's ``fields`` and its ``body`` (None for a type pyigtl
    does not know), its CRC checked and its numbers finite (a TRANSFORM's matrix, an IMAGE's
    matrix and float pixels, POINT positions). Raises ``IgtlError`` for anything else."""
    what = f"OpenIGTLink {fields['message_type']} {fields['device_name']!r}"
    if len(body) != fields["body_size"]:
        raise IgtlError(f"{what}: body of {len(body)} bytes, the header says {fields['body_size']}")
    if "crc" in fields and CRC64(body) != fields["crc"]:
        raise IgtlError(f"{what}: CRC mismatch")
    message = MessageBase.create_message(fields["message_type"])
    if message is None:
        return None
    try:
        message.unpack(fields, body)
        arrays = [
            (attr, np.asarray(getattr(message, attr), dtype=float))
            for attr in ("matrix", "ijk_to_world_matrix", "positions", "quaternions")
            if getattr(message, attr, None) is not None
        ]
        image = getattr(message, "image", None)
        if image is not None and np.asarray(image).dtype.kind == "f":
            arrays.append(("image", np.asarray(image)))
    except _UNPACK_ERRORS as err:
        raise IgtlError(f"{what}: unreadable body: {err.__class__.__name__}: {err}") from err
    for attr, values in arrays:
        if not np.all(np.isfinite(values)):
            raise IgtlError(f"{what}: {attr} holds non-finite values (NaN or inf): refused")
    return message


def read_message(
    sock: socket.socket,
    timeout_s: float | None = None,
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
):
    """The next message on ``sock`` (a pyigtl message; None for a type pyigtl does not know),
    or ``TimeoutError`` when none starts within ``timeout_s`` (nothing consumed then).

    Raises ``IgtlError`` for a body over ``max_body_bytes`` (before reading it), a header or
    body that cannot be read (``parse_header``, ``unpack_body``: a CRC mismatch, non-finite
    numbers included), a stall mid-message, or a closed connection; nothing else for what the
    peer sends.
    """
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    first = _recv_exact(sock, 1, deadline)  # the only wait that may time out quietly
    try:
        header = first + _recv_exact(sock, HEADER_BYTES - 1, time.monotonic() + _STALL_S)
    except TimeoutError as err:
        raise IgtlError(f"OpenIGTLink: header stalled for {_STALL_S} s mid-message") from err
    fields = parse_header(header)
    size = fields["body_size"]
    if size > max_body_bytes:
        raise IgtlError(
            f"OpenIGTLink {fields['message_type']} {fields['device_name']!r}: body of {size} "
            f"bytes over the cap of {max_body_bytes}; not read (raise max_body_bytes if real)"
        )
    # the body follows the header; give it time in proportion to its size
    try:
        body = _recv_exact(sock, size, time.monotonic() + _STALL_S + size / 1e7)
    except TimeoutError as err:
        raise IgtlError(f"OpenIGTLink: body of {size} bytes stalled mid-message") from err
    return unpack_body(fields, body)


def send_message(sock: socket.socket, message, timeout_s: float = 2.0) -> None:
    """Pack and send one pyigtl message."""
    sock.settimeout(timeout_s)
    sock.sendall(message.pack())


def plane_message(plane: ScanPlane, device_name: str = "PLANE_0"):
    """TRANSFORM of the scan plane in RAS (``ScanPlane.igtl_plane_transform``)."""
    return pyigtl.TransformMessage(plane.igtl_plane_transform(), device_name=device_name)


def ijk_to_ras(plane: ScanPlane) -> np.ndarray:
    """(4, 4) voxel (i = column, j = row, k = 0) -> RAS mm of a slice (spacing in the columns)."""
    dr, dc = plane.pixel_spacing_mm
    p = plane.pcs_from_ics
    cols = [
        frames.ras_from_lps(plane.read) * dc,
        frames.ras_from_lps(plane.phase) * dr,
        frames.ras_from_lps(plane.normal) * max(plane.thickness_mm, 1e-3),
    ]
    return frames.make_transform(np.stack(cols, 1), frames.ras_from_lps(p[:3, 3]))


def image_message(pixels, plane: ScanPlane, device_name: str = "IMAGE_0"):
    """IMAGE of a slice: pixels (rows, cols) as a (k=1, j=rows, i=cols) float32 volume with
    its (i, j, k) -> RAS matrix."""
    pix = np.asarray(pixels, dtype=np.float32)
    if pix.shape != tuple(plane.shape):
        raise IgtlError(f"image_message: pixels {pix.shape} do not match the plane {plane.shape}")
    return pyigtl.ImageMessage(
        pix[None],
        ijk_to_world_matrix=ijk_to_ras(plane),
        world_coordinate_system="ras",
        device_name=device_name,
    )


def plane_from_image(message) -> ScanPlane:
    """The ``ScanPlane`` (PCS) of a single-slice IMAGE message in RAS.

    Raises ``IgtlError`` for a message that is not that: not an IMAGE, not RAS, not one slice,
    a matrix that is not finite, with a zero spacing, or whose axes are not orthogonal (more
    than 0.01 rad off: float32 on the wire is far closer)."""
    name = getattr(message, "device_name", "?")
    if not isinstance(message, pyigtl.ImageMessage) or message.image is None:
        raise IgtlError(f"{name!r}: expected an IMAGE message, got {type(message).__name__}")
    if message.world_coordinate_system != "ras":
        raise IgtlError(f"IMAGE {name!r}: expected RAS, got {message.world_coordinate_system}")
    m = np.asarray(message.ijk_to_world_matrix, dtype=float)
    image = np.asarray(message.image)
    if image.ndim != 3 or image.shape[0] != 1 or min(image.shape) < 1:
        raise IgtlError(f"IMAGE {name!r}: expected one slice, got {image.shape}")
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise IgtlError(f"IMAGE {name!r}: expected a finite (4, 4) ijk -> RAS matrix, got {m}")
    rows, cols = image.shape[1:]
    spacing = np.linalg.norm(m[:3, :3], axis=0)
    if not np.all(spacing > 1e-9):
        raise IgtlError(f"IMAGE {name!r}: expected a non-zero spacing on i, j, k, got {spacing}")
    axes = m[:3, :3] / spacing
    if np.max(np.abs(axes.T @ axes - np.eye(3))) > 0.01:
        raise IgtlError(f"IMAGE {name!r}: the ijk -> RAS axes are not orthogonal: {m[:3, :3]}")
    read, phase, normal = (frames.lps_from_ras(axes[:, i]) for i in range(3))
    p00 = frames.lps_from_ras(m[:3, 3])
    centre = p00 + (cols - 1) / 2 * spacing[0] * read + (rows - 1) / 2 * spacing[1] * phase
    # float32 on the wire: re-orthonormalise before building the plane
    try:
        u, _, vt = np.linalg.svd(np.stack([read, phase, normal], 1))
        r = u @ vt
        return ScanPlane(
            centre, r[:, 0], r[:, 1], r[:, 2], (spacing[1], spacing[0]), (rows, cols), spacing[2]
        )
    except (np.linalg.LinAlgError, FeedbackError, ValueError) as err:
        raise IgtlError(f"IMAGE {name!r}: not a slice geometry: {err}") from err


def calibration_message(rbf_from_pcs, device_name: str = "CALIBRATION"):
    """TRANSFORM ``ras_from_rbf``: robot-frame models placed under it appear in Slicer's RAS."""
    t = frames.check_transform(rbf_from_pcs, "rbf_from_pcs")
    return pyigtl.TransformMessage(frames.RAS_FROM_LPS @ frames.invert(t), device_name=device_name)


def target_message(target_pcs_mm, device_name: str = "TARGET"):
    """POINT of the target (PCS mm in, RAS on the wire)."""
    p = frames.ras_from_lps(frames.check_points(target_pcs_mm).reshape(3))
    return pyigtl.PointMessage(p[None], names=[device_name], device_name=device_name)


def path_message(points_pcs_mm, device_name: str = "PLANNED_PATH"):
    """POINT list of a planned path (PCS mm (n, 3) in, RAS on the wire)."""
    p = frames.ras_from_lps(frames.check_points(points_pcs_mm).reshape(-1, 3))
    names = [f"{device_name}_{i}" for i in range(len(p))]
    return pyigtl.PointMessage(p, names=names, device_name=device_name)


def needle_message(tip_pcs_mm, direction_pcs, device_name: str = "NEEDLE"):
    """TRANSFORM of the needle estimate in RAS: translation the tip, z along the needle."""
    tip = frames.ras_from_lps(np.asarray(tip_pcs_mm, dtype=float))
    z = frames.ras_from_lps(frames.unit(direction_pcs))
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return pyigtl.TransformMessage(
        frames.make_transform(np.stack([x, np.cross(z, x), z], 1), tip), device_name=device_name
    )


class IgtlClient:
    """An OpenIGTLink client on one TCP connection (the session's side).

    Parameters
    ----------
    host, port : the server (the scanner bridge or the twin; 18944 by default).
    timeout_s : connect and send timeout, and the default receive timeout.
    max_body_bytes : the largest body read (checked before allocating).
    max_names : ``latest`` keeps the newest message of at most this many device names (the
        least recently heard dropped first), so a peer cannot grow it without bound.

    ``wait_for(device_name, timeout_s)`` returns the next message of that name, keeping the
    others in ``latest`` (newest per name). Whatever the peer sends, it returns a message or
    raises ``IgtlError``.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 18944,
        timeout_s: float = 2.0,
        max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
        max_names: int = 64,
    ):
        self.host, self.port = host, int(port)
        self.timeout_s = timeout_s
        self.max_body_bytes = max_body_bytes
        self.max_names = max(1, int(max_names))
        self.latest: dict[str, object] = {}
        try:
            self._sock = socket.create_connection((host, self.port), timeout=timeout_s)
        except OSError as err:
            raise IgtlError(f"OpenIGTLink: cannot connect to {host}:{port}: {err}") from err

    def send(self, message) -> None:
        try:
            send_message(self._sock, message, self.timeout_s)
        except (OSError, struct.error, ValueError) as err:
            raise IgtlError(f"OpenIGTLink send {message.device_name!r}: {err}") from err

    def wait_for(self, device_name: str, timeout_s: float | None = None):
        """The next message named ``device_name``; ``IgtlError`` if none within the timeout."""
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            try:
                if left <= 0:
                    raise TimeoutError
                message = read_message(self._sock, left, self.max_body_bytes)
            except TimeoutError as err:
                raise IgtlError(
                    f"OpenIGTLink: no {device_name!r} from {self.host}:{self.port} within "
                    f"{timeout_s} s"
                ) from err
            except OSError as err:  # reset by the peer, say
                raise IgtlError(
                    f"OpenIGTLink: the link to {self.host}:{self.port} failed waiting for "
                    f"{device_name!r}: {err}"
                ) from err
            if message is None:
                continue
            self.latest.pop(message.device_name, None)  # newest last
            self.latest[message.device_name] = message
            while len(self.latest) > self.max_names:
                self.latest.pop(next(iter(self.latest)))
            if message.device_name == device_name:
                return message

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> IgtlClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
