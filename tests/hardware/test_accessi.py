"""hardware.accessi and twin.accessi over HTTPS + WSS on loopback; the public ``accessi``
package drives the same twin."""

from __future__ import annotations

import asyncio
import base64
import re
import time

import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.errors import ImageMessageError, ScannerError
from sunram_lab.feedback.scanplane import scan_plane
from sunram_lab.hardware.accessi import AccessiClient, AccessiSettings, check_plane
from sunram_lab.twin.accessi import PIXEL_SCALE, AccessiTwin, AccessiTwinSettings
from sunram_lab.world.realtime import RealtimeSettings, render_frame
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import default_scene

RBF_FROM_PCS = frames.invert(nominal_pcs_from_rbf())
SCENE = default_scene()
PLANE = scan_plane([0.0, 0.0, 0.3, 0.3, -60.0], RBF_FROM_PCS, matrix=(64, 64))


pytestmark = pytest.mark.usefixtures("nothing_left_behind")


@pytest.fixture(autouse=True)
def no_proxy(monkeypatch):
    """No proxy between the clients and loopback."""
    for var in ("HTTPS_PROXY", "https_proxy", "HTTP_PROXY", "http_proxy", "ALL_PROXY", "all_proxy"):
        monkeypatch.delenv(var, raising=False)


def _renderer():
    rng = np.random.default_rng(7)
    settings = RealtimeSettings(snr=None)

    def render(plane):
        return render_frame(
            SCENE, plane, RBF_FROM_PCS, None, rng, settings, with_truth=False
        ).pixels

    return render


@pytest.fixture
def twin():
    settings = AccessiTwinSettings(port=0, ws_port=0, licence_hash="site-licence")
    with AccessiTwin(_renderer(), settings) as t:
        yield t


def _client(twin, **kw):
    licence = {**AccessiSettings().licence, "Hash": "site-licence"}
    s = AccessiSettings(
        port=twin.port, ws_port=twin.ws_port, verify=twin.cert_path, licence=licence
    )
    return AccessiClient(s.__class__(**{**s.__dict__, **kw}))


def test_our_client_completes_the_procedure(twin):
    with _client(twin) as mr:
        assert twin.control == mr.session_id
        mr.open_interactive()
        mr.set_slice(PLANE)
        mr.connect_images()
        mr.start()
        frame = mr.next_frame(timeout_s=3.0)
        check_plane(frame, PLANE, tol_mm=1e-6, tol_rad=1e-9)
        assert frame.pixels.shape == (64, 64)
        # the pixels are the phantom at that plane (raw 16-bit, scale 1000)
        expected = _renderer()(PLANE)
        np.testing.assert_allclose(frame.pixels, np.rint(expected * PIXEL_SCALE) / PIXEL_SCALE)
    paths = [p.rsplit("/", 2)[-2] + "/" + p.rsplit("/", 1)[-1] for _, p in twin.calls]
    assert paths[:3] == [
        "remote/getIsActive",
        "authorization/register",
        "hostControl/requestControl",
    ]
    assert paths[-3:] == [
        "templateExecution/stop",
        "hostControl/releaseControl",
        "authorization/deregister",
    ]
    assert twin.sessions == {} and twin.control is None and twin.running_template is None


def test_the_newest_frame_only(twin):
    with _client(twin) as mr:
        mr.open_interactive()
        mr.set_slice(PLANE)
        mr.connect_images()
        mr.start()
        first = mr.next_frame(3.0)
        time.sleep(0.3)  # ~9 frames at 30 Hz arrive meanwhile
        newest = mr.next_frame(3.0)
        assert newest.number > first.number + 1
        assert newest.dropped == newest.number - first.number - 1


@pytest.mark.filterwarnings("ignore::urllib3.exceptions.InsecureRequestWarning")
def test_the_accessi_package_drives_the_twin(twin):
    accessi = pytest.importorskip("accessi")  # the public package (test extra)
    cfg = accessi.config
    saved = (cfg.ip_address, cfg.port, cfg.websocket_port, cfg.session_id)
    cfg.ip_address, cfg.port, cfg.websocket_port = "127.0.0.1", twin.port, twin.ws_port
    try:
        assert accessi.Remote.get_is_active().value is True
        reply = accessi.Authorization.register(hash="site-licence")
        assert reply.result.success and cfg.session_id == reply.sessionId
        assert accessi.HostControl.request_host_control().result.success
        templates = accessi.TemplateExecution.get_templates().value
        tid = next(t.id for t in templates if t.isInteractive)
        assert accessi.TemplateModification.open(tid).result.success
        r = accessi.ParameterStandard.set_slice_orientation_pcs(
            PLANE.normal, PLANE.phase, PLANE.read
        )
        assert r.result.success
        # the package sets positions in the scanner's device frame (identity here)
        r = accessi.ParameterStandard.set_slice_position_dcs(*PLANE.centre_pcs_mm.tolist())
        assert r.result.success
        assert accessi.ParameterStandard.set_base_resolution(64).result.success
        assert accessi.ParameterStandard.set_field_of_view_read(300.0).result.success
        assert accessi.Image.set_image_format("raw16bit").result.success
        assert accessi.Image.connect_to_default_web_socket().result.success
        assert accessi.TemplateExecution.start(tid).result.success

        async def one_image():
            async with await accessi.connect_websocket() as ws:
                while True:
                    parts = accessi.handle_websocket_message(await asyncio.wait_for(ws.recv(), 5))
                    if "imageStream" in parts:
                        return parts

        service, request, response, message = asyncio.run(one_image())
        image = response["value"]["image"]
        raw = np.frombuffer(base64.b64decode(image["data"]), dtype=np.uint16)
        raw = raw.reshape(image["dimensions"]["columns"], image["dimensions"]["rows"])
        assert raw.shape == (64, 64) and raw.max() > 0
        normal = response["value"]["slice"]["normal"]
        np.testing.assert_allclose([normal["sag"], normal["cor"], normal["tra"]], PLANE.normal)
        assert accessi.TemplateExecution.stop().result.success
        assert accessi.HostControl.release_host_control().result.success
        assert accessi.Authorization.deregister().result.success
    finally:
        cfg.ip_address, cfg.port, cfg.websocket_port, cfg.session_id = saved
    assert twin.sessions == {} and twin.control is None


def test_a_stalled_stream_times_out(twin):
    with _client(twin) as mr:
        mr.open_interactive()
        mr.set_slice(PLANE)
        mr.connect_images()
        mr.start()
        mr.next_frame(3.0)
        twin.stall_stream()
        time.sleep(0.1)
        try:
            mr.next_frame(0.05)  # a frame may have been in flight
        except ScannerError:
            pass
        with pytest.raises(ScannerError, match="no frame within 0.3 s"):
            mr.next_frame(timeout_s=0.3)


def test_a_frame_from_the_wrong_plane_is_detected(twin):
    with _client(twin) as mr:
        mr.open_interactive()
        mr.set_slice(PLANE)
        mr.connect_images()
        mr.start()
        good = mr.next_frame(3.0)
        check_plane(good, PLANE)
        # a stale frame checked against the next plane
        moved = scan_plane([0.0, 0.0, 0.3, 0.3, -50.0], RBF_FROM_PCS, matrix=(64, 64))
        with pytest.raises(ScannerError, match="wrong plane: 10.00 mm"):
            check_plane(good, moved)
        # the scanner imaging 5 mm off the plane commanded
        twin.misplace_frames(5.0)
        time.sleep(0.1)
        frame = mr.next_frame(3.0)
        while abs(frame.plane.centre_pcs_mm - PLANE.centre_pcs_mm).max() < 1e-9:
            frame = mr.next_frame(3.0)
        with pytest.raises(ScannerError, match="wrong plane: 5.00 mm"):
            check_plane(frame, PLANE)


@pytest.mark.parametrize(
    ("kind", "reason"),
    [
        ("truncated", r"do not parse .*frame number lost"),
        ("length", r"holds 6144 bytes, rows × columns = 64 × 64 16-bit values need 8192"),
        ("base64", r"pixel data is not base64"),
    ],
)
def test_a_corrupted_image_message_is_refused_never_a_frame(twin, kind, reason):
    with _client(twin) as mr:
        mr.open_interactive()
        mr.set_slice(PLANE)
        mr.connect_images()
        mr.start()
        good = mr.next_frame(3.0)
        twin.corrupt_images(None, kinds=(kind,))
        refused = None
        for _ in range(10):  # a good frame or two may have been in flight
            try:
                mr.next_frame(3.0)
            except ImageMessageError as err:
                refused = err
                break
        assert refused is not None, "a corrupted message was handed out as a frame"
        assert isinstance(refused, ScannerError)
        assert refused.args[0].startswith("image stream:") and "discarded" in str(refused)
        assert re.search(reason, str(refused)), str(refused)
        if kind == "truncated":
            assert refused.number is None  # cut off with the rest of the message
        else:
            assert refused.number > good.number  # named: it survives the damage
        # the stream goes on: the scanner's next good message is a frame again
        twin.corrupt_images(0)
        frame = None
        for _ in range(10):
            try:
                frame = mr.next_frame(3.0)
                break
            except ImageMessageError:
                continue
        assert frame is not None and frame.pixels.shape == (64, 64)
        check_plane(frame, PLANE)
    assert twin.images_corrupted >= 1


def test_refusals_name_the_call_and_the_reason(twin):
    with _client(twin) as mr:
        with pytest.raises(ScannerError, match="setSliceOrientationPcs refused: no template open"):
            mr.set_slice(PLANE)
        mr.open_interactive()
        with pytest.raises(ScannerError, match="setImageFormat refused: .* raw16bit only"):
            mr.call("image/setImageFormat", {"value": "dicom"})
        bad = {"sag": 1.0, "cor": 0.0, "tra": 0.0}
        with pytest.raises(ScannerError, match="orthonormal"):
            mr.call(
                "parameter/standard/setSliceOrientationPcs",
                {"normal": bad, "phase": bad, "read": bad},
            )
    with pytest.raises(ScannerError, match="register refused: register: invalid license"):
        with _client(twin, licence={**AccessiSettings().licence, "Hash": "wrong"}):
            pass
    assert twin.sessions == {}


def test_an_exception_still_releases_and_deregisters(twin):
    with pytest.raises(RuntimeError, match="planner failed"):
        with _client(twin) as mr:
            mr.open_interactive()
            mr.set_slice(PLANE)
            mr.connect_images()
            mr.start()
            raise RuntimeError("planner failed")
    assert twin.sessions == {} and twin.control is None and twin.running_template is None


def test_the_certificate_is_checked(twin):
    with pytest.raises(ScannerError, match="remote/getIsActive: .*CERTIFICATE_VERIFY_FAILED"):
        with _client(twin, verify=True):
            pass


def test_a_scanner_that_does_not_answer_times_out():
    import socket

    with socket.socket() as silent:  # accepts the connection, never answers TLS
        silent.bind(("127.0.0.1", 0))
        silent.listen(1)
        s = AccessiSettings(port=silent.getsockname()[1], timeout_s=0.2)
        with pytest.raises(ScannerError, match="remote/getIsActive: no answer within 0.2 s"):
            AccessiClient(s).is_active()


class _SlowFirstHandshakes:
    """A loopback TCP relay to the twin's websocket port whose first ``hold`` connections are
    accepted and never answered: the handshake of a loaded machine, timed out by the client."""

    def __init__(self, target_port: int, hold: int, cut: bool = False):
        import socket
        import threading

        self.target_port, self.hold, self.cut, self.accepted = target_port, hold, cut, 0
        self._held: list = []
        self._threads: list = []
        self._server = socket.create_server(("127.0.0.1", 0))
        self._server.settimeout(0.1)
        self.port = self._server.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def _accept(self):
        import socket
        import threading

        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except (TimeoutError, OSError):
                continue
            self.accepted += 1
            if self.accepted <= self.hold:
                if self.cut:  # a peer that gives up on the handshake: closed at once
                    conn.close()
                else:
                    self._held.append(conn)
                continue
            upstream = socket.create_connection(("127.0.0.1", self.target_port))
            self._held += [conn, upstream]
            for a, b in ((conn, upstream), (upstream, conn)):
                t = threading.Thread(target=self._pipe, args=(a, b), daemon=True)
                t.start()
                self._threads.append(t)

    def _pipe(self, a, b):
        import socket

        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        try:
            b.shutdown(socket.SHUT_WR)
        except OSError:
            pass

    def close(self):
        self._stop.set()
        self._thread.join(2)
        for c in self._held:
            c.close()
        self._server.close()
        for t in self._threads:
            t.join(2)


def test_a_slow_handshake_is_retried_before_the_stream_counts_as_unreachable(twin):
    relay = _SlowFirstHandshakes(twin.ws_port, hold=1)
    try:
        with _client(twin, ws_port=relay.port, timeout_s=0.5) as mr:
            mr.open_interactive()
            mr.set_slice(PLANE)
            mr.connect_images()  # the first handshake times out, the second goes through
            mr.start()
            frame = mr.next_frame(3.0)
            assert frame.raw.shape == (64, 64)
        assert relay.accepted == 2
    finally:
        relay.close()


def test_a_handshake_that_never_completes_names_the_attempts(twin):
    relay = _SlowFirstHandshakes(twin.ws_port, hold=10)
    try:
        with _client(twin, ws_port=relay.port, timeout_s=0.2, handshake_attempts=3) as mr:
            mr.open_interactive()
            with pytest.raises(ScannerError, match="handshake timed out or was cut off 3 times"):
                mr.connect_images()
        assert relay.accepted == 3
    finally:
        relay.close()


def test_a_handshake_cut_off_by_the_scanner_is_retried(twin):
    relay = _SlowFirstHandshakes(twin.ws_port, hold=2, cut=True)
    try:
        with _client(twin, ws_port=relay.port, timeout_s=2.0) as mr:
            mr.open_interactive()
            mr.set_slice(PLANE)
            mr.connect_images()  # two handshakes cut off, the third goes through
            mr.start()
            assert mr.next_frame(3.0).raw.shape == (64, 64)
        assert relay.accepted == 3
    finally:
        relay.close()
