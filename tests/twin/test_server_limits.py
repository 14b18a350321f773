"""The twin's servers cannot be stalled or exhausted by a client (issue 20): the OpenIGTLink twin,
the segmentation service and the board on its pty each answer every malformed message with a
named error and go on serving; idle peers are timed out; connections, lines, messages and what
is kept are capped. Real sockets on loopback, a real pty, the real clients (pyigtl, the project's
own segmenter and controller clients)."""

from __future__ import annotations

import json
import os
import select
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pyigtl
import pytest
from pyigtl.messages import CRC64

from sunram_lab import frames
from sunram_lab.feedback.scanplane import scan_plane
from sunram_lab.hardware import wire
from sunram_lab.hardware.controller import Controller, ControllerSettings
from sunram_lab.hardware.igtl import plane_message, read_message
from sunram_lab.hardware.segmenter_client import SegmenterClient, encode_request
from sunram_lab.twin.board import SimControllerSettings, SimulatedController
from sunram_lab.twin.igtl import IgtlTwin, IgtlTwinSettings
from sunram_lab.twin.segmenter_service import SegmenterService
from sunram_lab.world.scans import nominal_pcs_from_rbf

pytestmark = pytest.mark.usefixtures("nothing_left_behind")

SERVED_WITHIN_S = 5.0  # generous: the machine is shared and loaded
MATRIX = 32
SETTINGS = IgtlTwinSettings(port=0, matrix=MATRIX, fov_mm=256.0)
PLANE = scan_plane(
    [0.05, -0.1, 0.3, 0.25, -60.0],
    frames.invert(nominal_pcs_from_rbf()),
    matrix=(MATRIX, MATRIX),
    fov_mm=(256.0, 256.0),
)
_HEADER = struct.Struct("> H 12s 20s II Q Q")


def _render(plane):
    return np.ones(plane.shape, np.float32)


def _igtl(kind: bytes, name: bytes, body: bytes, version: int = 1, crc: int | None = None):
    crc = CRC64(body) if crc is None else crc
    return _HEADER.pack(version, kind, name, 0, 0, len(body), crc) + body


def _recv_exact(sock, n):
    buf = b""
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise EOFError(f"closed after {len(buf)} of {n} bytes")
        buf += chunk
    return buf


def _read_status(sock, timeout_s=SERVED_WITHIN_S):
    """(code, error_name, text) of the next message, which must be a STATUS."""
    sock.settimeout(timeout_s)
    _, kind, _, _, _, size, crc = _HEADER.unpack(_recv_exact(sock, _HEADER.size))
    body = _recv_exact(sock, size)
    assert kind.rstrip(b"\0") == b"STATUS" and CRC64(body) == crc
    code, _, name = struct.unpack("> H q 20s", body[:30])
    return code, name.rstrip(b"\0").decode(), body[30:].rstrip(b"\0").decode()


def _closed(sock, timeout_s=SERVED_WITHIN_S) -> bool:
    sock.settimeout(timeout_s)
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True


def _pyigtl_gets_an_image(port: int) -> float:
    """Seconds for pyigtl's own client to get IMAGE_0 for PLANE_0 (fails past the bound)."""
    t0 = time.monotonic()
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    try:
        client.send_message(plane_message(PLANE), wait=True)
        image = client.wait_for_message("IMAGE_0", timeout=SERVED_WITHIN_S)
    finally:
        client.stop()
    assert image is not None, "pyigtl got no IMAGE_0"
    assert image.image.shape == (1, MATRIX, MATRIX)
    return time.monotonic() - t0


def _nan_plane():
    m = PLANE.igtl_plane_transform()
    m[0, 3] = np.nan
    return pyigtl.TransformMessage(m, device_name="PLANE_0").pack()


def _inf_plane():
    m = PLANE.igtl_plane_transform()
    m[:3, 0] = np.inf
    return pyigtl.TransformMessage(m, device_name="PLANE_0").pack()


# (what, bytes, STATUS error_name, the connection closes)
MALFORMED_IGTL = [
    (
        "body over the cap",
        _HEADER.pack(1, b"IMAGE", b"HUGE", 0, 0, 2**40, 0),
        "BODY_TOO_LARGE",
        True,
    ),
    ("CRC mismatch", _igtl(b"STRING", b"CMD", b"\0\3\0\1x", crc=1), "CRC_MISMATCH", True),
    ("device name not UTF-8", _igtl(b"STRING", b"\xff\xfe\xfd", b"\0\3\0\1x"), "BAD_HEADER", False),
    (
        "unknown header version",
        _igtl(b"STRING", b"CMD", b"\0\3\0\1x", version=9),
        "BAD_VERSION",
        False,
    ),
    ("pyigtl's bad-encoding path", _igtl(b"STRING", b"CMD", b"\0\x63\0\3abc"), "BAD_BODY", False),
    ("TRANSFORM body too short", _igtl(b"TRANSFORM", b"PLANE_0", b"\0" * 10), "BAD_BODY", False),
    (
        "v2 metadata sizes past the body",
        _igtl(b"STRING", b"CMD", struct.pack("> H H I I", 12, 900, 900, 0) + b"\0" * 8, version=2),
        "BAD_BODY",
        False,
    ),
    ("NaN PLANE_0", _nan_plane(), "BAD_PLANE", False),
    ("infinite PLANE_0", _inf_plane(), "BAD_PLANE", False),
]


@pytest.fixture
def twin():
    with IgtlTwin(_render, SETTINGS) as t:
        yield t


@pytest.mark.parametrize(
    "what, raw, error_name, fatal", MALFORMED_IGTL, ids=[m[0] for m in MALFORMED_IGTL]
)
def test_igtl_each_malformed_message_gets_a_named_status(twin, what, raw, error_name, fatal):
    with socket.create_connection(("127.0.0.1", twin.port), timeout=5) as s:
        s.sendall(raw)
        code, name, text = _read_status(s)
        assert name == error_name and code >= 2 and text
        if fatal:  # framing lost: the twin closes this connection
            assert _closed(s)
        else:  # framing intact: the same connection is still served
            s.sendall(plane_message(PLANE).pack())
            deadline = time.monotonic() + SERVED_WITHIN_S
            while (m := read_message(s, deadline - time.monotonic())) is None or (
                m.device_name != "IMAGE_0"
            ):
                pass
    assert error_name in twin.rejected[-1]


def test_igtl_after_a_burst_of_malformed_messages_pyigtl_is_served(twin, capfd):
    for _ in range(5):
        for _, raw, _, _ in MALFORMED_IGTL:
            with socket.create_connection(("127.0.0.1", twin.port), timeout=5) as s:
                s.sendall(raw)
                _read_status(s)
    assert _pyigtl_gets_an_image(twin.port) < SERVED_WITHIN_S
    assert len(twin.rejected) == 5 * len(MALFORMED_IGTL)
    assert "Traceback" not in capfd.readouterr().err  # no server-side traceback


def test_igtl_idle_peers_are_timed_out_and_the_limit_holds():
    settings = IgtlTwinSettings(
        port=0, matrix=MATRIX, fov_mm=256.0, max_connections=3, idle_timeout_s=1.0
    )
    with IgtlTwin(_render, settings) as twin:
        idle = [socket.create_connection(("127.0.0.1", twin.port), timeout=5) for _ in range(3)]
        try:
            with socket.create_connection(("127.0.0.1", twin.port), timeout=5) as extra:
                assert _read_status(extra)[:2] == (6, "CONNECTION_LIMIT")
                assert _closed(extra)
            for s in idle:  # each idle peer is told and closed after 1 s
                assert _read_status(s)[:2] == (7, "IDLE_TIMEOUT")
                assert _closed(s)
        finally:
            for s in idle:
                s.close()
        assert _pyigtl_gets_an_image(twin.port) < SERVED_WITHIN_S


def test_igtl_idle_peers_below_the_limit_do_not_block_a_good_client(twin):
    idle = [socket.create_connection(("127.0.0.1", twin.port), timeout=5) for _ in range(4)]
    half = socket.create_connection(("127.0.0.1", twin.port), timeout=5)
    half.sendall(plane_message(PLANE).pack()[:20])  # half a header, then nothing
    try:
        assert _pyigtl_gets_an_image(twin.port) < SERVED_WITHIN_S
    finally:
        for s in [*idle, half]:
            s.close()


def test_igtl_400_idle_connections_do_not_make_400_threads(twin):
    before = threading.active_count()
    socks = []
    try:
        for _ in range(400):
            socks.append(socket.create_connection(("127.0.0.1", twin.port), timeout=5))
        time.sleep(0.3)
        assert threading.active_count() <= before + SETTINGS.max_connections + 2
        assert twin.connections <= SETTINGS.max_connections
    finally:
        for s in socks:
            s.close()
    deadline = time.monotonic() + SERVED_WITHIN_S
    while twin.connections and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _pyigtl_gets_an_image(twin.port) < SERVED_WITHIN_S


def test_igtl_retention_is_bounded_by_names_and_bytes(twin):
    img = np.zeros((1, 64, 64), np.float32)  # 16 KiB bodies
    with socket.create_connection(("127.0.0.1", twin.port), timeout=5) as s:
        for i in range(100):
            s.sendall(pyigtl.ImageMessage(img, device_name=f"IMG_{i:03d}").pack())
        s.sendall(plane_message(PLANE).pack())
        while (m := read_message(s, SERVED_WITHIN_S)) is None or m.device_name != "IMAGE_0":
            pass
    kept = twin.received
    assert len(kept) == SETTINGS.max_kept_names
    assert list(kept)[-2:] == ["IMG_099", "PLANE_0"]  # the newest kept, the oldest dropped
    assert twin.dropped == 101 - SETTINGS.max_kept_names


RSS_TWIN = r"""
import sys
import numpy as np
from sunram_lab.twin.igtl import IgtlTwin, IgtlTwinSettings
twin = IgtlTwin(lambda p: np.ones(p.shape, np.float32), IgtlTwinSettings(port=0, matrix=32))
twin.start()
print(twin.port, flush=True)
sys.stdin.read()  # until the test closes our stdin
twin.close()
"""


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_igtl_rss_after_300_distinct_1_mib_messages_grows_less_than_50_mib():
    proc = subprocess.Popen(
        [sys.executable, "-c", RSS_TWIN], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        port = int(proc.stdout.readline())
        image = np.zeros((1, 512, 512), np.float32)  # a 1 MiB body
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.sendall(plane_message(PLANE).pack())  # warm up: one image rendered and sent
            while (m := read_message(s, SERVED_WITHIN_S)) is None or m.device_name != "IMAGE_0":
                pass
            before = _rss_mib(proc.pid)
            packed = pyigtl.ImageMessage(image, device_name="IMG_000").pack()
            for i in range(300):  # the device name is in the header, outside the CRC
                s.sendall(packed[:14] + f"IMG_{i:03d}".encode().ljust(20, b"\0") + packed[34:])
            s.sendall(plane_message(PLANE).pack())  # in order: all 300 were read before this
            deadline = time.monotonic() + 30
            while (m := read_message(s, deadline - time.monotonic())) is None or (
                m.device_name != "IMAGE_0"
            ):
                pass
            during = _rss_mib(proc.pid)
        time.sleep(0.3)
        after = _rss_mib(proc.pid)
        assert during - before < 50, (before, during)
        assert after - before < 50, (before, after)
    finally:
        proc.stdin.close()
        proc.wait(timeout=10)
        proc.stdout.close()


# ---------------------------------------------------------------------- segmentation service

_GOOD = json.loads(encode_request(7, np.ones((16, 16), np.float32), 1.0))


def _bad(**fields):
    return (json.dumps({**_GOOD, **fields}) + "\n").encode()


# (what, line, words the error message must hold)
MALFORMED_SEGMENT = [
    ("not JSON", b"{nope\n", "JSON"),
    ("not UTF-8", b'{"id": 1, "type": "\xff\xfe"}\n', "UTF-8"),
    ("nested 100 000 deep", b"[" * 100_000 + b"]" * 100_000 + b"\n", "RecursionError"),
    ("digits beyond int's limit", b'{"id": ' + b"9" * 5000 + b"}\n", "JSON"),
    ("a list", b"[1, 2]\n", "JSON object"),
    ("id a list", _bad(id=[1]), "id"),
    ("id a bool", _bad(id=True), "id"),
    ("version 2", _bad(version=2), "version"),
    ("rows 1e400", _bad(rows=1e400), "rows"),
    ("rows a string", _bad(rows="x"), "rows"),
    ("rows negative", _bad(rows=-16), "rows"),
    ("dtype float64", _bad(dtype="float64"), "dtype"),
    ("pixels not base64", _bad(pixels="@@@@"), "base64"),
    ("pixels a number", _bad(pixels=3), "pixels"),
    ("pixels too few", _bad(rows=17), "bytes for 17 x 16"),
    ("spacing 1e-9 mm", _bad(spacing_mm=[1e-9, 1e-9]), "spacing_mm"),
    ("spacing NaN, rest good", _bad(spacing_mm=[float("nan"), 1.0]), "spacing_mm"),
    ("hint a string", _bad(hint="here"), "hint"),
    ("hint tip NaN", _bad(hint={"tip_px": [float("nan"), 1], "base_px": [1, 1]}), "hint.tip_px"),
    ("unknown type", _bad(type="dance"), "unknown type"),
]


@pytest.fixture
def service():
    with SegmenterService() as s:
        yield s


def _reply(f) -> dict:
    line = f.readline()
    assert line.endswith(b"\n"), line
    return json.loads(line)


def test_segmenter_each_malformed_request_gets_a_named_error_and_the_connection_goes_on(service):
    with socket.create_connection(service.address, timeout=5) as s, s.makefile("rb") as f:
        for what, line, words in MALFORMED_SEGMENT:
            s.sendall(line)
            reply = _reply(f)
            assert reply["status"] == "error", what
            assert words in reply["message"], (what, reply["message"])
        s.sendall(b'{"version": 1, "id": 99, "type": "ping"}\n')
        assert _reply(f)["id"] == 99


def test_segmenter_after_a_burst_of_malformed_requests_the_client_is_served(service, capfd):
    for _ in range(5):
        with socket.create_connection(service.address, timeout=5) as s, s.makefile("rb") as f:
            for _, line, _ in MALFORMED_SEGMENT:
                s.sendall(line)
                _reply(f)
    t0 = time.monotonic()
    with SegmenterClient(*service.address, read_timeout_s=SERVED_WITHIN_S) as client:
        assert client.segment(np.ones((32, 32), np.float32), 1.0) is None
    assert time.monotonic() - t0 < SERVED_WITHIN_S
    assert "Traceback" not in capfd.readouterr().err


def test_segmenter_a_line_over_the_cap_is_refused_and_closed():
    with SegmenterService(max_line_bytes=4096) as service:
        with socket.create_connection(service.address, timeout=5) as s, s.makefile("rb") as f:
            s.sendall(b"x" * 10_000)
            reply = _reply(f)
            assert reply["status"] == "error" and "over 4096 bytes" in reply["message"]
            assert f.readline() == b""  # closed
        with SegmenterClient(*service.address) as client:
            assert client.ping()["status"] == "ok"


def test_segmenter_idle_peers_are_timed_out_and_the_limit_holds():
    with SegmenterService(max_connections=3, idle_timeout_s=1.0) as service:
        idle = [socket.create_connection(service.address, timeout=5) for _ in range(3)]
        try:
            with socket.create_connection(service.address, timeout=5) as extra:
                reply = _reply(extra.makefile("rb"))
                assert "connection limit of 3" in reply["message"]
            for s in idle:
                with s.makefile("rb") as f:
                    assert "nothing received for 1 s" in _reply(f)["message"]
                    assert f.readline() == b""
        finally:
            for s in idle:
                s.close()
        with SegmenterClient(*service.address, read_timeout_s=SERVED_WITHIN_S) as client:
            assert client.ping()["status"] == "ok"


def test_segmenter_400_idle_connections_do_not_make_400_threads(service):
    before = threading.active_count()
    socks = []
    try:
        for _ in range(400):
            socks.append(socket.create_connection(service.address, timeout=5))
        time.sleep(0.3)
        assert threading.active_count() <= before + 8 + 2
        assert service.connections <= 8
    finally:
        for s in socks:
            s.close()
    deadline = time.monotonic() + SERVED_WITHIN_S
    while service.connections and time.monotonic() < deadline:
        time.sleep(0.05)
    with SegmenterClient(*service.address, read_timeout_s=SERVED_WITHIN_S) as client:
        assert client.ping()["status"] == "ok"


# ---------------------------------------------------------------------- the board on its pty


def _malformed_frames(rng) -> list[bytes]:
    good = wire.encode(wire.Frame(wire.Kind.MOVE, 5, (0, 0, 0, 0, 166)))
    crc_bad = bytearray(good)
    crc_bad[10] ^= 0x5A
    no_etx = bytearray(good)
    no_etx[-1] = 0x7F
    body = struct.pack(">cBB5i", b"Z", 9, 0, 0, 0, 0, 0, 0)
    unknown_kind = bytes([wire.STX]) + body + struct.pack(">H", wire.crc16_ccitt(body)) + b"\3"
    host_sent_ack = wire.encode(wire.Frame(wire.Kind.ACK, 11, (0, 0, 0, 0, 0)))
    far = wire.encode(wire.Frame(wire.Kind.MOVE, 12, (2**31 - 1,) * 5))
    noise = rng.integers(0, 256, 200, dtype=np.uint8).tobytes()
    return [bytes(crc_bad), bytes(no_etx), unknown_kind, host_sent_ack, far, noise]


def _nacks(sim) -> list:
    return [
        e.frame for e in list(sim.log) if e.direction == "tx" and e.frame.kind == wire.Kind.NACK
    ]


def test_board_refuses_a_burst_of_malformed_frames_and_the_controller_is_served(tmp_path):
    rng = np.random.default_rng(20)
    settings = SimControllerSettings(stepper_hz=2000.0, ack_delay_s=0.0, max_log_entries=500)
    with SimulatedController(tmp_path / "tty", settings) as sim:
        fd = os.open(sim.link_path, os.O_RDWR | os.O_NOCTTY)
        try:
            bad = _malformed_frames(rng)
            for _ in range(200):  # 1 000 refusals, 40 kB of noise
                os.write(fd, b"".join(bad))
                while select.select([fd], [], [], 0)[0]:
                    os.read(fd, 65536)  # a host that reads its NACKs
            deadline = time.monotonic() + SERVED_WITHIN_S
            while len(_nacks(sim)) < 100 and time.monotonic() < deadline:
                time.sleep(0.02)
            reasons = {wire.NackReason(f.code) for f in _nacks(sim)}
            assert reasons >= {
                wire.NackReason.CHECKSUM,
                wire.NackReason.MALFORMED,
                wire.NackReason.OUT_OF_RANGE,
            }
            assert len(sim.log) <= 500 + 50 + 1  # the log keeps the newest, bounded
        finally:
            os.close(fd)
        fast = ControllerSettings(cycle_s=0.002, stepper_hz=2000.0, max_steps_per_cycle=20)
        t0 = time.monotonic()
        with Controller(sim.link_path, fast) as robot:
            robot.move_to([0, 0, 1, 1, -165])
        assert time.monotonic() - t0 < SERVED_WITHIN_S
        np.testing.assert_array_equal(sim.position_steps, [0, 0, 1, 1, -165])
    assert not (tmp_path / "tty").is_symlink()


def test_board_close_removes_the_symlink_whatever_the_host_holds(tmp_path):
    sim = SimulatedController(tmp_path / "tty").start()
    fd = os.open(sim.link_path, os.O_RDWR | os.O_NOCTTY)  # a host that keeps the tty open
    try:
        sim.unplug()
        sim.replug()
        fd2 = os.open(sim.link_path, os.O_RDWR | os.O_NOCTTY)  # and the new one
        os.write(fd2, b"\2" * 13)  # half a frame, never finished
        t0 = time.monotonic()
        sim.close()
        assert time.monotonic() - t0 < 2.0
        assert not os.path.lexists(tmp_path / "tty")
        assert not (tmp_path / "tty.new").exists()
        os.close(fd2)
    finally:
        os.close(fd)
