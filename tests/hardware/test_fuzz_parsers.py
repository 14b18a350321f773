"""Every parser of device input gives a valid result or its named error, nothing else (issue 20).

One hypothesis property per parser, over arbitrary input and over valid messages mutated (a
byte flipped, a field replaced by any JSON value, nesting, huge and non-finite numbers):
the controller's wire frames (``FrameReader``), the OpenIGTLink header and body
(``parse_header`` / ``unpack_body`` / ``read_message`` on a socket pair), Access-i REST replies
(``AccessiClient`` against a hostile HTTPS server on loopback) and image messages
(``parse_image_message``), and the segmentation service's reply lines (``decode_reply``).
Derandomized, so CI sees the same examples every run.
"""

from __future__ import annotations

import base64
import json
import socket
import ssl
import struct
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

import numpy as np
import pyigtl
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pyigtl.messages import CRC64

from sunram_lab.errors import (
    DeviceError,
    IgtlError,
    ImageMessageError,
    LinkError,
    ScannerError,
    SegmenterError,
)
from sunram_lab.feedback.needle import NeedleSegment
from sunram_lab.feedback.scanplane import ScanPlane
from sunram_lab.hardware import wire
from sunram_lab.hardware.accessi import AccessiClient, AccessiSettings, parse_image_message
from sunram_lab.hardware.igtl import HEADER_BYTES, parse_header, read_message, unpack_body
from sunram_lab.hardware.segmenter_client import SegmenterClient, decode_reply
from sunram_lab.twin.accessi import make_self_signed_certificate

pytestmark = pytest.mark.usefixtures("nothing_left_behind")

FUZZ = settings(
    derandomize=True,
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

# ---------------------------------------------------------------------------- JSON strategies

numbers = st.one_of(
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 64, 1e400, -1e400, 1e308, 5e-324, 2**63, True, False]),
)
scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=12))
json_values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
#: raw texts no JSON encoder makes: nesting beyond the parser's stack, an integer too long to
#: read, NaN literals, a lone surrogate, cut-off objects
hostile_texts = st.sampled_from(
    [
        "[" * 5_000 + "]" * 5_000,
        '{"a":' * 5_000 + "1" + "}" * 5_000,
        "1" * 5000,
        '{"x": ' + "9" * 5000 + "}",
        "NaN",
        '{"v": Infinity}',
        '"\\ud800"',
        "{",
        "",
        "null",
    ]
)


def _paths(obj, prefix=()):
    """Every (path, value) of a JSON value, the root included."""
    yield prefix, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, (*prefix, i))


def _replace(obj, path, new):
    if not path:
        return new
    out = dict(obj) if isinstance(obj, dict) else list(obj)
    out[path[0]] = _replace(obj[path[0]], path[1:], new)
    return out


@st.composite
def mutated_json(draw, valid):
    """``valid`` (a JSON value) with one field replaced, deleted or nested deep."""
    paths = list(_paths(valid))
    path, old = draw(st.sampled_from(paths))
    how = draw(st.sampled_from(["replace", "delete", "nest"]))
    if how == "delete" and path:
        out = json.loads(json.dumps(valid))
        target = out
        for p in path[:-1]:
            target = target[p]
        del target[path[-1]]
        return out
    if how == "nest":
        return _replace(valid, path, json.loads("[" * 50 + "0" + "]" * 50))
    return _replace(valid, path, draw(json_values))


def _dumps(value) -> str:
    return json.dumps(value)  # NaN and ±inf as JSON's NaN / Infinity literals


@st.composite
def mutated_text(draw, text: str):
    """``text`` with a few characters overwritten, cut short or repeated."""
    chars = list(text)
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(chars) - 1))
        chars[i] = draw(st.sampled_from(list('{}[]",:0123456789eE.-+ \\xA=')))
    out = "".join(chars)
    cut = draw(st.one_of(st.none(), st.integers(0, len(out))))
    return out if cut is None else out[:cut]


# ---------------------------------------------------------------------------- wire frames

valid_frames = st.builds(
    wire.Frame,
    st.sampled_from(list(wire.Kind)),
    st.integers(0, 255),
    st.tuples(*[st.integers(-(2**31), 2**31 - 1)] * 5),
    st.integers(0, 255),
)


@st.composite
def noisy_stream(draw):
    """Valid frames with bytes flipped, garbage between them, fed in arbitrary chunks."""
    data = bytearray()
    for frame in draw(st.lists(valid_frames, max_size=6)):
        data += draw(st.binary(max_size=30)) + wire.encode(frame)
    for _ in range(draw(st.integers(0, 6))):
        if data:
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
    cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=8)))
    return [bytes(data[a:b]) for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]


@settings(FUZZ, max_examples=150)
@given(st.one_of(noisy_stream(), st.lists(st.binary(max_size=80), max_size=6)), valid_frames)
def test_wire_reader_returns_frames_or_bad_frames_and_recovers(chunks, last):
    reader = wire.FrameReader()
    for chunk in chunks:
        for item in reader.feed(chunk):
            assert isinstance(item, wire.Frame | wire.BadFrame)
    # after any damage, the next two good frames are found; the second is the last found
    found = reader.feed(wire.encode(last) + wire.encode(last))
    assert [f for f in found if isinstance(f, wire.Frame)][-1] == last


@FUZZ
@given(st.binary(min_size=wire.FRAME_BYTES - 1, max_size=wire.FRAME_BYTES - 1))
def test_wire_decode_of_any_27_bytes_is_a_frame_or_a_bad_frame(rest):
    assert isinstance(wire.decode(bytes([wire.STX]) + rest), wire.Frame | wire.BadFrame)


# ---------------------------------------------------------------------------- OpenIGTLink


def _valid_igtl_messages() -> list[bytes]:
    image = pyigtl.ImageMessage(
        np.arange(16, dtype=np.float32).reshape(1, 4, 4),
        ijk_to_world_matrix=np.diag([1.0, 1.0, 5.0, 1.0]),
        world_coordinate_system="ras",
        device_name="IMAGE_0",
    )
    return [
        pyigtl.TransformMessage(np.eye(4), device_name="PLANE_0").pack(),
        pyigtl.StringMessage("START_SEQUENCE", device_name="CMD_0001").pack(),
        image.pack(),
        pyigtl.ImageMessage(np.zeros((1, 3, 2), np.uint16), device_name="IMAGE_1").pack(),
        pyigtl.PointMessage([[1.0, 2.0, 3.0]], names=["T"], device_name="TARGET").pack(),
    ]


IGTL_VALID = _valid_igtl_messages()


def _with_body(header: bytes, body: bytes) -> bytes:
    """``header`` with its body size and CRC set for ``body``."""
    fields = list(struct.unpack("> H 12s 20s II Q Q", header))
    fields[5], fields[6] = len(body), CRC64(body)
    return struct.pack("> H 12s 20s II Q Q", *fields)


@st.composite
def mutated_igtl(draw):
    """A valid message with bytes of its header or body overwritten, the body cut or grown;
    the CRC (and size) either recomputed, so that pyigtl's unpacking is reached, or not."""
    raw = bytearray(draw(st.sampled_from(IGTL_VALID)))
    for _ in range(draw(st.integers(1, 6))):
        raw[draw(st.integers(0, len(raw) - 1))] = draw(st.integers(0, 255))
    header, body = bytes(raw[:HEADER_BYTES]), bytes(raw[HEADER_BYTES:])
    if draw(st.booleans()):
        body = body[: draw(st.integers(0, len(body)))] + draw(st.binary(max_size=16))
    if draw(st.booleans()):
        header = _with_body(header, body)
    return header, body


def _check_igtl(header: bytes, body: bytes) -> None:
    try:
        fields = parse_header(header)
    except IgtlError:
        return
    assert isinstance(fields["message_type"], str) and isinstance(fields["device_name"], str)
    if fields["body_size"] != len(body):
        with pytest.raises(IgtlError):
            unpack_body(fields, body)
        return
    try:
        message = unpack_body(fields, body)
    except IgtlError:
        return
    assert message is None or isinstance(message, pyigtl.MessageBase)


@FUZZ
@given(st.one_of(mutated_igtl(), st.tuples(st.binary(min_size=58, max_size=58), st.binary())))
def test_igtl_header_and_body_give_a_message_or_an_igtl_error(pair):
    _check_igtl(*pair)


@settings(derandomize=True, max_examples=60, deadline=None)
@given(mutated_igtl())
def test_igtl_read_message_on_a_socket_gives_a_message_or_an_igtl_error(pair):
    header, body = pair
    a, b = socket.socketpair()
    try:
        a.sendall(header + body)
        a.shutdown(socket.SHUT_WR)  # a body shorter than announced ends in a closed link
        try:
            message = read_message(b, 1.0)
        except IgtlError:
            return
        assert message is None or isinstance(message, pyigtl.MessageBase)
    finally:
        a.close()
        b.close()


def _igtl(kind: bytes, name: bytes, body: bytes, version: int = 1) -> bytes:
    header = struct.pack("> H 12s 20s II Q Q", version, kind, name, 0, 0, len(body), CRC64(body))
    return header + body


@pytest.mark.parametrize(
    "raw, match",
    [
        # a device name that is not UTF-8: the header was parsed outside any try
        (_igtl(b"STRING", b"\xff\xfe", b""), "unreadable header .*UTF-8 device name"),
        # pyigtl's unknown-encoding path raises a str (a TypeError)
        (_igtl(b"STRING", b"CMD_1", struct.pack(">HH", 999, 2) + b"hi"), "unreadable body"),
        # a NaN scan plane was taken as a plane
        (
            _igtl(b"TRANSFORM", b"PLANE_0", struct.pack(">12f", *([float("nan")] * 12))),
            "TRANSFORM 'PLANE_0': matrix holds non-finite values",
        ),
        (_igtl(b"TRANSFORM", b"PLANE_0", b"\0" * 7), "unreadable body: error"),
        (_igtl(b"TRANS\x01", b"P", b""), "printable ASCII message type"),
        (_igtl(b"STRING", b"CMD_1", b"", version=7), "header version 7, expected 1 or 2"),
    ],
)
def test_a_malformed_igtl_message_on_a_socket_is_named(raw, match):
    a, b = socket.socketpair()
    try:
        a.sendall(raw)
        with pytest.raises(IgtlError, match=match):
            read_message(b, 1.0)
    finally:
        a.close()
        b.close()


def test_an_image_with_a_nan_matrix_is_refused():
    from sunram_lab.hardware.igtl import plane_from_image

    image = pyigtl.ImageMessage(
        np.zeros((1, 4, 4), np.float32), ijk_to_world_matrix=np.eye(4), device_name="IMAGE_0"
    )
    image.world_coordinate_system = "ras"
    image.ijk_to_world_matrix = np.full((4, 4), np.nan)
    with pytest.raises(IgtlError, match="expected a finite"):
        plane_from_image(image)
    image.ijk_to_world_matrix = np.diag([1.0, 0.0, 1.0, 1.0])
    with pytest.raises(IgtlError, match="non-zero spacing"):
        plane_from_image(image)
    with pytest.raises(IgtlError, match="expected an IMAGE message"):
        plane_from_image(pyigtl.StringMessage("x", device_name="S"))


def test_the_igtl_client_keeps_at_most_max_names():
    from sunram_lab.hardware.igtl import IgtlClient

    server = socket.create_server(("127.0.0.1", 0))
    try:
        with IgtlClient("127.0.0.1", server.getsockname()[1], max_names=4) as client:
            conn, _ = server.accept()
            with conn:
                for i in range(10):
                    conn.sendall(pyigtl.StringMessage("x", device_name=f"N{i}").pack())
                conn.sendall(pyigtl.StringMessage("x", device_name="LAST").pack())
                client.wait_for("LAST", 5.0)
                assert list(client.latest) == ["N7", "N8", "N9", "LAST"]
                conn.shutdown(socket.SHUT_RDWR)
            with pytest.raises(IgtlError, match="closed the connection|link .* failed"):
                client.wait_for("NEVER", 2.0)
    finally:
        server.close()


# ---------------------------------------------------------------------------- Access-i images


def _valid_image_message(rows=4, cols=3, number=7) -> dict:
    raw = np.arange(rows * cols, dtype="<u2")
    sct = lambda v: dict(zip(("sag", "cor", "tra"), v, strict=True))  # noqa: E731
    value = {
        "image": {
            "data": base64.b64encode(raw.tobytes()).decode("ascii"),
            "dimensions": {"columns": cols, "rows": rows},
            "format": "raw16bit",
            "scale": 1000.0,
        },
        "slice": {
            "positionPcs": sct([1.0, 2.0, 3.0]),
            "normal": sct([0.0, 0.0, 1.0]),
            "phase": sct([0.0, 1.0, 0.0]),
            "read": sct([1.0, 0.0, 0.0]),
            "pixelSpacing": {"row": 1.5, "column": 1.5},
            "thickness": 5.0,
        },
        "frameNumber": number,
        "acquisitionTime": 1.7e9,
    }
    return {"service": "imageStream", "request": "image", "response": {"value": value}}


IMAGE_VALID = _valid_image_message()


def _check_image(text) -> None:
    try:
        parsed = parse_image_message(text)
    except ImageMessageError as err:
        assert str(err).startswith("image stream:")
        assert err.number is None or isinstance(err.number, int)
        return
    if parsed is None:
        return
    raw, scale, plane, number = parsed
    assert raw.dtype == np.uint16 and raw.ndim == 2 and min(raw.shape) >= 1
    assert np.isfinite(scale) and scale > 0 and isinstance(number, int) and number >= 0
    assert plane is None or isinstance(plane, ScanPlane)
    assert np.all(np.isfinite(raw.astype(np.float32) / np.float32(scale)))


@FUZZ
@given(
    st.one_of(
        mutated_json(IMAGE_VALID).map(_dumps),
        mutated_text(_dumps(IMAGE_VALID)),
        json_values.map(_dumps),
        hostile_texts,
        st.text(max_size=60),
        st.binary(max_size=60),
    )
)
def test_image_message_gives_a_frame_or_an_image_message_error(text):
    _check_image(text)


def test_the_valid_image_message_is_a_frame():
    raw, scale, plane, number = parse_image_message(_dumps(IMAGE_VALID))
    assert raw.shape == (4, 3) and scale == 1000.0 and number == 7 and plane.shape == (4, 3)


def _image_with(path, new) -> str:
    return _dumps(_replace(IMAGE_VALID, ("response", "value", *path), new))


@pytest.mark.parametrize(
    "text, match",
    [
        # the three: ValueError, OverflowError, RecursionError escaped
        (_image_with(("frameNumber",), "x"), r"frameNumber: expected a number, got 'x'"),
        (_image_with(("image", "dimensions", "rows"), 1e400), r"rows: expected a finite number"),
        (
            '{"service": "imageStream", "response": ' + "[" * 100_000 + "]" * 100_000 + "}",
            "RecursionError",
        ),
        # and the others found on the way
        (_image_with((), [1, 2]), "response.value: expected an object, got list"),
        (_image_with(("image",), "x"), "image: expected an object, got str"),
        (_image_with(("image", "scale"), 0), r"image.scale: expected a value in \[1e-30"),
        (_image_with(("slice", "positionPcs", "sag"), float("nan")), "positionPcs.sag: .*finite"),
        (_image_with(("slice", "normal", "tra"), 1e300), "slice.normal: expected a unit vector"),
        (_image_with(("slice", "pixelSpacing", "row"), -1), r"pixelSpacing.row: expected .* in"),
        (_image_with(("frameNumber",), -3), r"frameNumber: expected an integer in \[0"),
        (_image_with(("image", "dimensions", "rows"), 2**70), r"rows: expected an integer in"),
        (_image_with(("image", "data"), 5), "image.data: expected a base64 string"),
        (_image_with(("acquisitionTime",), float("inf")), "acquisitionTime: expected a finite"),
        ('{"service": "imageStream", "frameNumber": ' + "9" * 5000 + "}", "do not parse"),
    ],
)
def test_a_malformed_image_message_is_named(text, match):
    with pytest.raises(ImageMessageError, match=match):
        parse_image_message(text)


# ---------------------------------------------------------------------------- Access-i REST


class _HostileScanner:
    """An HTTPS server on loopback that answers every request with ``body`` (bytes), status 200:
    a scanner whose replies the test chooses."""

    def __init__(self, folder):
        self.cert_path, key_path = make_self_signed_certificate(folder, "127.0.0.1")
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        ctx.load_cert_chain(self.cert_path, key_path)
        outer = self
        self.body = b"{}"
        self.chunked = False

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"  # keep-alive: one TLS handshake for many calls
            disable_nagle_algorithm = True  # headers and body go in two writes
            timeout = 5

            def log_message(self, *args):
                pass

            def _serve(self):
                length = int(self.headers.get("Content-Length") or 0)
                self.rfile.read(length)
                body = outer.body
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                if outer.chunked:  # no Content-Length: the client learns the size by reading
                    self.send_header("Transfer-Encoding", "chunked")
                    body = b"%x\r\n%s\r\n0\r\n\r\n" % (len(body), body)
                else:
                    self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            do_GET = do_POST = _serve  # noqa: N815

        self._server = HTTPServer(("127.0.0.1", 0), Handler)
        self._server.socket = ctx.wrap_socket(self._server.socket, server_side=True)
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, args=(0.05,))
        self._thread.start()

    def client(self, **kw) -> AccessiClient:
        return AccessiClient(
            AccessiSettings(port=self.port, verify=self.cert_path, timeout_s=2.0, **kw)
        )

    def close(self):
        self._server.shutdown()
        self._thread.join(5)
        self._server.server_close()


@pytest.fixture
def scanner(tmp_path):
    s = _HostileScanner(tmp_path)
    try:
        yield s
    finally:
        s.close()


OK = {"result": {"success": True, "reason": "", "time": "20240101_120000.000"}}
REST_VALID = {
    **OK,
    "value": [{"id": "t1", "isInteractive": True, "label": "rt"}],
    "sessionId": "S-1",
}


def test_access_i_replies_give_a_result_or_a_scanner_error(scanner):
    client = scanner.client()
    few = settings(FUZZ, max_examples=100)  # 4 calls over TLS each
    calls = (
        lambda: client.call("templateExecution/stop"),
        client.is_active,
        client.register,
        client.templates,
    )

    @few
    @given(
        st.one_of(
            mutated_json(REST_VALID).map(_dumps),
            json_values.map(_dumps),
            mutated_text(_dumps(REST_VALID)),
            hostile_texts,
        ).map(lambda t: t.encode("utf-8", "surrogatepass"))
        | st.binary(max_size=40)
    )
    def check(body):
        scanner.body = body
        for call in calls:
            try:
                call()
            except ScannerError as err:
                assert str(err).startswith("Access-i ")

    try:
        check()
    finally:
        client.session_id = None  # a hostile "register" reply: nothing to deregister
        client.close()


@pytest.mark.parametrize(
    "reply, call, match",
    [
        # the issue's: AttributeError on a non-dict result, KeyError without a session id
        ({"result": [True]}, "call", r"expected result \{success, reason\} in the reply"),
        (OK, "register", "expected a sessionId .* got None; the scanner did not register us"),
        ({**OK, "sessionId": ["a"]}, "register", r"expected a sessionId .* got \['a'\]"),
        ({**OK, "value": 3}, "templates", "expected value to be a list of templates, got 3"),
        ({**OK, "value": [1]}, "templates", "expected templates as objects with a string id"),
        ({**OK, "value": "yes"}, "is_active", "expected value to be true or false"),
        ({"result": {"success": 1}}, "call", "refused: no reason given"),
        ([1, 2], "call", "expected a JSON object as the reply, got list"),
    ],
)
def test_a_malformed_rest_reply_is_named(scanner, reply, call, match):
    scanner.body = _dumps(reply).encode()
    client = scanner.client()
    try:
        with pytest.raises(ScannerError, match=match):
            (lambda: client.call("x"))() if call == "call" else getattr(client, call)()
    finally:
        client.close()


def test_a_deeply_nested_or_oversized_reply_is_named(scanner):
    client = scanner.client(max_reply_bytes=100_000)
    try:
        scanner.body = b"[" * 40_000 + b"]" * 40_000
        with pytest.raises(ScannerError, match="x: expected a JSON reply, got 80000 .*Recursion"):
            client.call("x")
        scanner.body = b'{"a": "' + b"x" * 200_000 + b'"}'
        with pytest.raises(ScannerError, match="a reply of 200009 bytes is over the cap of 100000"):
            client.call("x")
        scanner.chunked = True
        with pytest.raises(ScannerError, match="the reply is over the cap of 100000 bytes"):
            client.call("x")
    finally:
        client.close()


def test_a_missing_certificate_names_the_path_and_the_remedy(tmp_path):
    missing = tmp_path / "scanner.pem"
    client = AccessiClient(AccessiSettings(port=1, verify=str(missing)))
    try:
        with pytest.raises(ScannerError, match=f"certificate {missing} is missing .* copy the"):
            client.is_active()
        with pytest.raises(ScannerError, match=f"certificate {missing} is missing"):
            client._ssl_context()  # the websocket's side
        missing.write_text("not a certificate")
        with pytest.raises(ScannerError, match="cannot be loaded .*expected a PEM file"):
            client._ssl_context()
    finally:
        client.close()


@pytest.mark.filterwarnings("ignore::urllib3.exceptions.InsecureRequestWarning")
def test_certificates_are_verified_unless_insecure_is_explicit(scanner):
    assert AccessiSettings().verify is True and AccessiSettings().insecure is False
    for verify in (False, None, ""):
        with pytest.raises(ScannerError, match="set insecure=True explicitly"):
            AccessiSettings(verify=verify)
    with pytest.raises(ScannerError, match="contradiction"):
        AccessiSettings(verify=str(scanner.cert_path), insecure=True)
    with pytest.raises(ScannerError, match="insecure: expected True or False"):
        AccessiSettings(insecure="yes")
    scanner.body = _dumps({**OK, "value": True}).encode()
    # the self-signed certificate fails the system's CAs; pinned or insecure, it is accepted
    client = AccessiClient(AccessiSettings(port=scanner.port, timeout_s=2.0))
    try:
        with pytest.raises(ScannerError, match="CERTIFICATE_VERIFY_FAILED"):
            client.is_active()
    finally:
        client.close()
    for settings_ in (
        AccessiSettings(port=scanner.port, verify=str(scanner.cert_path)),
        AccessiSettings(port=scanner.port, insecure=True),
    ):
        client = AccessiClient(settings_)
        try:
            assert client.is_active() is True
        finally:
            client.close()


# ---------------------------------------------------------------------------- segmenter

SEG_VALID = {
    "version": 1,
    "id": 1,
    "status": "ok",
    "needle": {"tip_px": [10.5, 20.0], "base_px": [30.0, 40.0], "confidence": 0.9},
}


def _check_reply(line: bytes) -> None:
    try:
        out = decode_reply(line, 1)
    except SegmenterError:
        return
    assert out is None or isinstance(out, NeedleSegment)
    if out is not None:
        assert np.all(np.isfinite(out.tip_px)) and np.all(np.isfinite(out.base_px))
        assert 0.0 <= out.confidence <= 1.0


@FUZZ
@given(
    st.one_of(
        mutated_json(SEG_VALID).map(_dumps),
        mutated_text(_dumps(SEG_VALID)),
        json_values.map(_dumps),
        hostile_texts,
    ).map(lambda t: t.encode("utf-8", "surrogatepass"))
    | st.binary(max_size=60)
)
def test_segmenter_reply_gives_a_segment_or_a_segmenter_error(line):
    _check_reply(line)


@pytest.mark.parametrize(
    "line, match",
    [
        (b"[" * 100_000 + b"]" * 100_000, "RecursionError"),
        (b'{"id": 1, "status": "ok", "x": ' + b"9" * 5000 + b"}", "expected one JSON object"),
        (
            _dumps({**SEG_VALID, "needle": {**SEG_VALID["needle"], "tip_px": [10**400, 1]}}),
            r"needle.tip_px must be \[row, col\] with two finite numbers",
        ),
        (
            _dumps({**SEG_VALID, "needle": {**SEG_VALID["needle"], "confidence": 10**400}}),
            r"confidence must be a number in \[0, 1\], got an integer too long|got 1000",
        ),
        (_dumps({**SEG_VALID, "id": True}), "expected id 1, got True"),
    ],
)
def test_a_malformed_segmenter_reply_is_named(line, match):
    line = line.encode() if isinstance(line, str) else line
    with pytest.raises(SegmenterError, match=match):
        decode_reply(line, 1)


def test_a_ping_reply_that_is_not_utf8_is_named():
    server = socket.create_server(("127.0.0.1", 0))
    done = threading.Event()

    def serve():
        conn, _ = server.accept()
        with conn:
            conn.recv(1024)
            conn.sendall(b'{"id": 1, "status": "\xff"}\n')
            done.wait(5)

    t = threading.Thread(target=serve)
    t.start()
    try:
        with SegmenterClient("127.0.0.1", server.getsockname()[1]) as seg:
            with pytest.raises(SegmenterError, match="ping reply: expected one JSON object"):
                seg.ping()
    finally:
        done.set()
        t.join(5)
        server.close()


# ---------------------------------------------------------------------------- the family


def test_one_family_of_device_errors():
    from sunram_lab.errors import ControllerError, GuardError
    from sunram_lab.hardware.controller import LinkError as ControllerLinkError

    assert ControllerError is LinkError is ControllerLinkError
    for cls in (LinkError, ScannerError, ImageMessageError, IgtlError, SegmenterError):
        assert issubclass(cls, DeviceError) and issubclass(cls, RuntimeError)
    assert not issubclass(GuardError, DeviceError) and issubclass(GuardError, ValueError)
    err = LinkError("lost", "no_ack", np.zeros(5, np.int64))
    assert err.reason == "no_ack" and err.last_acknowledged_steps.shape == (5,)
    assert LinkError("plain").reason == "" and LinkError("plain").last_acknowledged_steps is None
