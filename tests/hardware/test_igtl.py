"""hardware.igtl and twin.igtl over TCP on loopback; pyigtl's own client in another process."""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pyigtl
import pytest

from sunram_lab import frames
from sunram_lab.errors import IgtlError
from sunram_lab.feedback.scanplane import scan_plane
from sunram_lab.hardware.igtl import (
    IgtlClient,
    calibration_message,
    ijk_to_ras,
    needle_message,
    path_message,
    plane_from_image,
    plane_message,
    read_message,
    target_message,
)
from sunram_lab.twin.igtl import IgtlTwin, IgtlTwinSettings
from sunram_lab.world.realtime import RealtimeSettings, render_frame
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import default_scene

RBF_FROM_PCS = frames.invert(nominal_pcs_from_rbf())
SCENE = default_scene()
SETTINGS = IgtlTwinSettings(port=0, matrix=64, fov_mm=256.0)
PLANE = scan_plane(
    [0.05, -0.1, 0.3, 0.25, -60.0], RBF_FROM_PCS, matrix=(64, 64), fov_mm=(256.0, 256.0)
)
POS_TOL_MM = 1e-3  # float32 on the wire
DIR_TOL = 1e-6


pytestmark = pytest.mark.usefixtures("nothing_left_behind")


def _render(plane):
    rng = np.random.default_rng(3)
    return render_frame(
        SCENE, plane, RBF_FROM_PCS, None, rng, RealtimeSettings(snr=None), with_truth=False
    ).pixels


@pytest.fixture
def twin():
    with IgtlTwin(_render, SETTINGS) as t:
        yield t


PYIGTL_CLIENT = r"""
import json, sys
import numpy as np
import pyigtl
port, matrix = int(sys.argv[1]), np.array(json.loads(sys.argv[2]))
client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
try:
    client.send_message(pyigtl.TransformMessage(matrix, device_name="PLANE_0"), wait=True)
    image = client.wait_for_message("IMAGE_0", timeout=20)
    print(json.dumps({
        "shape": list(image.image.shape),
        "ijk_to_ras": np.asarray(image.ijk_to_world_matrix).tolist(),
        "system": image.world_coordinate_system,
        "mean": float(np.mean(image.image)),
    }))
finally:
    client.stop()
"""


def test_pyigtl_in_another_process_gets_the_image_of_its_plane(twin):
    sent = PLANE.igtl_plane_transform()
    out = subprocess.run(
        [sys.executable, "-c", PYIGTL_CLIENT, str(twin.port), json.dumps(sent.tolist())],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["system"] == "ras" and got["shape"] == [1, 64, 64]
    m = np.array(got["ijk_to_ras"])
    # the geometry of that plane in RAS: i along read × Δcol, j along phase × Δrow, origin p00
    np.testing.assert_allclose(m, ijk_to_ras(PLANE), atol=POS_TOL_MM)
    dr, dc = PLANE.pixel_spacing_mm
    np.testing.assert_allclose(m[:3, 0] / dc, frames.ras_from_lps(PLANE.read), atol=DIR_TOL)
    centre_ras = m @ [31.5, 31.5, 0, 1]
    np.testing.assert_allclose(centre_ras[:3], sent[:3, 3], atol=POS_TOL_MM)
    assert got["mean"] == pytest.approx(float(_render(PLANE).mean()), rel=1e-5)


def test_our_client_round_trips_the_plane(twin):
    with IgtlClient("127.0.0.1", twin.port) as client:
        client.send(plane_message(PLANE))
        image = client.wait_for("IMAGE_0", timeout_s=5)
    back = plane_from_image(image)
    np.testing.assert_allclose(back.centre_pcs_mm, PLANE.centre_pcs_mm, atol=POS_TOL_MM)
    for a in ("read", "phase", "normal"):
        np.testing.assert_allclose(getattr(back, a), getattr(PLANE, a), atol=DIR_TOL)
    np.testing.assert_allclose(back.pixel_spacing_mm, PLANE.pixel_spacing_mm, atol=1e-6)
    np.testing.assert_allclose(image.image[0], _render(PLANE), rtol=1e-6)


def test_start_and_stop_sequence(twin):
    with IgtlClient("127.0.0.1", twin.port) as client:
        client.send(plane_message(PLANE))
        client.wait_for("IMAGE_0", timeout_s=5)
        client.send(pyigtl.StringMessage("START_SEQUENCE", device_name="CMD_0001"))
        ack = client.wait_for("ACK_CMD_0001", timeout_s=1)
        assert ack.string == "START_SEQUENCE"
        for _ in range(3):
            client.wait_for("IMAGE_0", timeout_s=2)
        client.send(pyigtl.StringMessage("STOP_SEQUENCE", device_name="CMD_0002"))
        client.wait_for("ACK_CMD_0002", timeout_s=1)
        sent = twin.images_sent
        time.sleep(0.2)
        assert twin.images_sent == sent


def test_session_objects_reach_slicer_in_ras(twin):
    target = np.array([10.0, -20.0, 30.0])
    with IgtlClient("127.0.0.1", twin.port) as client:
        client.send(calibration_message(RBF_FROM_PCS))
        client.send(target_message(target))
        client.send(path_message(np.stack([target, target + 5])))
        client.send(needle_message(target, [0, 0, 1]))
        client.send(plane_message(PLANE))
        client.wait_for("IMAGE_0", timeout_s=5)
    got = twin.received
    np.testing.assert_allclose(got["TARGET"].positions[0], [-10, 20, 30], atol=1e-5)
    assert np.asarray(got["PLANNED_PATH"].positions).shape == (2, 3)
    ras_from_rbf = np.asarray(got["CALIBRATION"].matrix, float)
    np.testing.assert_allclose(
        ras_from_rbf, frames.RAS_FROM_LPS @ frames.invert(RBF_FROM_PCS), atol=1e-4
    )
    np.testing.assert_allclose(np.asarray(got["NEEDLE"].matrix)[:3, 2], [0, 0, 1], atol=1e-6)


def _header(kind: bytes, name: bytes, body_size: int, crc: int = 0) -> bytes:
    return struct.pack("> H 12s 20s II Q Q", 1, kind, name, 0, 0, body_size, crc)


def test_an_oversized_body_is_refused_before_it_is_read(twin):
    with socket.create_connection(("127.0.0.1", twin.port), timeout=5) as s:
        s.sendall(_header(b"IMAGE", b"HUGE", 2**40))
        got = b"".join(iter(lambda: s.recv(4096), b""))  # a STATUS, then the twin closes
        assert got[2:8] == b"STATUS" and b"BODY_TOO_LARGE" in got
    assert "over the cap" in twin.rejected[-1]
    a, b = socket.socketpair()
    with a, b:
        a.sendall(_header(b"IMAGE", b"HUGE", 10**9))
        with pytest.raises(IgtlError, match="1000000000 bytes over the cap of 1024"):
            read_message(b, 1.0, max_body_bytes=1024)


def test_a_crc_mismatch_is_caught():
    raw = bytearray(pyigtl.StringMessage("START_SEQUENCE", device_name="CMD").pack())
    raw[-1] ^= 0xFF
    a, b = socket.socketpair()
    with a, b:
        a.sendall(bytes(raw))
        with pytest.raises(IgtlError, match="CRC mismatch"):
            read_message(b, 1.0)


def test_loopback_only_unless_told():
    with pytest.raises(IgtlError, match="not loopback"):
        IgtlTwin(_render, IgtlTwinSettings(host="0.0.0.0", port=0))


def test_a_silent_server_times_out(twin):
    with IgtlClient("127.0.0.1", twin.port, timeout_s=0.2) as client:
        with pytest.raises(IgtlError, match="no 'IMAGE_0' .* within 0.2 s"):
            client.wait_for("IMAGE_0")
