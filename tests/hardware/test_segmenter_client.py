"""The segmentation client against the reference service and against misbehaving servers, all on
loopback; every server started here is stopped."""

import json
import socket
import threading

import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.errors import SegmenterError
from sunram_lab.feedback import plane_through_needle, segment_needle
from sunram_lab.hardware.segmenter_client import SegmenterClient, decode_reply, encode_request
from sunram_lab.twin.segmenter_service import SegmenterService, handle_request
from sunram_lab.world.realtime import Needle, render_frame
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import default_scene


@pytest.fixture(scope="module")
def frame():
    pcs_from_rbf = nominal_pcs_from_rbf()
    tip, d = np.array([10.0, 100.0, 40.0]), np.array([0.0, 1.0, 0.0])
    plane = plane_through_needle(
        frames.apply(pcs_from_rbf, tip), frames.apply_direction(pcs_from_rbf, d)
    )
    return render_frame(
        default_scene(),
        plane,
        frames.invert(pcs_from_rbf),
        Needle.straight(tip, d),
        np.random.default_rng(0),
    )


@pytest.fixture
def service():
    s = SegmenterService().start()
    yield s
    s.stop()


class FakeServer:
    """A one-connection TCP server that answers the first request line with
    ``behaviour(line)``: bytes to send (possibly without a newline) or None to stall; then it
    closes (``close_after``) or holds the connection until stopped."""

    def __init__(self, behaviour, close_after=False):
        self.behaviour, self.close_after = behaviour, close_after
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.address = self.sock.getsockname()[:2]
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        self.sock.settimeout(5)
        try:
            conn, _ = self.sock.accept()
        except OSError:
            return
        with conn:
            conn.settimeout(5)
            buf = b""
            while b"\n" not in buf:
                chunk = conn.recv(1 << 20)
                if not chunk:
                    return
                buf += chunk
            out = self.behaviour(buf.split(b"\n", 1)[0])
            if out is not None:
                conn.sendall(out)
            if not self.close_after:
                self.stop_event.wait(5)

    def stop(self):
        self.stop_event.set()
        self.sock.close()
        self.thread.join(5)


@pytest.fixture
def fake():
    servers = []

    def make(behaviour, close_after=False):
        servers.append(FakeServer(behaviour, close_after))
        return servers[-1]

    yield make
    for s in servers:
        s.stop()


def test_client_and_reference_service_agree_with_the_library(service, frame):
    with SegmenterClient(*service.address) as client:
        assert client.ping()["status"] == "ok"
        remote = client.segment(frame.pixels, frame.plane.pixel_spacing_mm)
        local = segment_needle(frame.pixels, frame.plane.pixel_spacing_mm)
        np.testing.assert_allclose(remote.tip_px, local.tip_px, atol=1e-4)
        np.testing.assert_allclose(remote.base_px, local.base_px, atol=1e-4)
        assert client.segment(np.ones((64, 64), np.float32), 1.0) is None
        hinted = client.segment(
            frame.pixels,
            frame.plane.pixel_spacing_mm,
            hint=(frame.truth.tip_px, frame.truth.entry_px),
        )
        assert np.linalg.norm(hinted.tip_px - frame.truth.tip_px) < 2


def test_service_refuses_bad_requests():
    assert handle_request({"id": 3, "type": "dance"})["status"] == "error"
    bad = json.loads(encode_request(4, np.ones((8, 8)), 1.0))
    bad["rows"] = 9
    reply = handle_request(bad)
    assert reply["status"] == "error" and reply["id"] == 4


def test_times_out_when_the_server_stalls(fake):
    server = fake(lambda line: None)
    with SegmenterClient(*server.address, read_timeout_s=0.3) as client:
        with pytest.raises(SegmenterError, match="no complete reply within 0.3 s"):
            client.segment(np.ones((16, 16)), 1.0)


def test_times_out_on_half_a_line(fake):
    server = fake(lambda line: b'{"id": 1, "status": "ok", "nee')
    with SegmenterClient(*server.address, read_timeout_s=0.3) as client:
        with pytest.raises(SegmenterError, match="stalled"):
            client.segment(np.ones((16, 16)), 1.0)


def test_fails_cleanly_when_the_server_closes_mid_message(fake):
    server = fake(lambda line: b'{"id": 1, "status": "ok", "nee', close_after=True)
    with SegmenterClient(*server.address, read_timeout_s=2.0) as client:
        with pytest.raises(SegmenterError, match="closed the connection mid-message"):
            client.segment(np.ones((16, 16)), 1.0)


def test_refused_connection_is_a_segmenter_error():
    sock = socket.create_server(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there now
    with pytest.raises(SegmenterError, match="could not connect"):
        SegmenterClient("127.0.0.1", port, connect_timeout_s=0.5).connect()


@pytest.mark.parametrize(
    "reply, match",
    [
        (b"not json\n", "one JSON object per line"),
        (b"[1, 2]\n", "a JSON object"),
        (b'{"id": 99, "status": "ok", "needle": null}\n', "expected id 1"),
        (b'{"id": 1, "status": "fine", "needle": null}\n', "status must be"),
        (b'{"id": 1, "status": "ok"}\n', "missing 'needle'"),
        (
            b'{"id": 1, "status": "ok", "needle": {"tip_px": [1], "base_px": [1, 2], '
            b'"confidence": 0.5}}\n',
            "tip_px",
        ),
        (
            b'{"id": 1, "status": "ok", "needle": {"tip_px": [1, 2], "base_px": [1, 2], '
            b'"confidence": 2}}\n',
            "confidence",
        ),
        (b'{"id": 1, "status": "error", "message": "model not loaded"}\n', "model not loaded"),
    ],
)
def test_refuses_replies_not_in_the_documented_format(fake, reply, match):
    server = fake(lambda line: reply)
    with SegmenterClient(*server.address, read_timeout_s=2.0) as client:
        with pytest.raises(SegmenterError, match=match):
            client.segment(np.ones((16, 16)), 1.0)


def test_refuses_an_oversized_line(fake):
    server = fake(lambda line: b"x" * 5000)
    with SegmenterClient(*server.address, read_timeout_s=2.0, max_line_bytes=1000) as client:
        with pytest.raises(SegmenterError, match="longer than 1000 bytes"):
            client.segment(np.ones((16, 16)), 1.0)


def test_decode_reply_accepts_the_documented_format():
    line = (
        b'{"id": 7, "status": "ok", "needle": '
        b'{"tip_px": [1.5, 2], "base_px": [3, 4], "confidence": 0.25}}'
    )
    seg = decode_reply(line, 7)
    np.testing.assert_allclose(seg.tip_px, [1.5, 2.0])
    assert seg.confidence == 0.25
    assert decode_reply(b'{"id": 7, "status": "ok", "needle": null}', 7) is None


def test_encode_request_rejects_a_non_2d_frame():
    with pytest.raises(SegmenterError, match="2D frame"):
        encode_request(1, np.ones((2, 2, 2)), 1.0)
