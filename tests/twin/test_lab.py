"""twin.lab: the digital lab — the robot moved over the pty shows up in both scanners' images."""

from __future__ import annotations

import numpy as np
import pytest

from sunram_lab.errors import ControllerError
from sunram_lab.feedback.scanplane import scan_plane
from sunram_lab.hardware.accessi import AccessiClient, AccessiSettings, check_plane
from sunram_lab.hardware.controller import Controller, ControllerSettings
from sunram_lab.hardware.igtl import IgtlClient, plane_from_image, plane_message
from sunram_lab.twin.lab import DigitalLab, LabSettings
from sunram_lab.world.realtime import RealtimeSettings

pytestmark = pytest.mark.usefixtures("nothing_left_behind")


@pytest.fixture(autouse=True)
def no_proxy(monkeypatch):
    """No proxy between the clients and loopback."""
    for var in ("HTTPS_PROXY", "https_proxy", "HTTP_PROXY", "http_proxy", "ALL_PROXY", "all_proxy"):
        monkeypatch.delenv(var, raising=False)


def _settings(tmp_path, preset="ideal"):
    return LabSettings(
        serial_link=tmp_path / "tty",
        accessi_port=0,
        accessi_ws_port=0,
        igtl_port=0,
        preset=preset,
        stepper_hz=2000.0,
        realtime=RealtimeSettings(snr=None),
        matrix=96,
        fov_mm=192.0,
    )


def test_the_lab_end_to_end(tmp_path):
    target = np.array([0, 0, 0, 0, -58])  # the needle 20 mm and more into the phantom
    with DigitalLab(_settings(tmp_path)) as lab:
        ends = lab.endpoints()
        assert ends["serial"] == str(tmp_path / "tty") and (tmp_path / "tty").is_symlink()
        fast = ControllerSettings(cycle_s=0.002, stepper_hz=2000.0, max_steps_per_cycle=20)
        with Controller(ends["serial"], fast) as robot:
            robot.move_to(target)
        q = lab.controller.true_q()
        plane = scan_plane(q, lab.rbf_from_pcs, matrix=(96, 96), fov_mm=(192.0, 192.0))
        tip_px, _ = plane.pixel_from_rbf(lab.needle().tip_rbf_mm, lab.rbf_from_pcs)
        licence = {**AccessiSettings().licence, "Hash": ends["accessi_licence"]}
        s = AccessiSettings(
            port=lab.accessi.port,
            ws_port=lab.accessi.ws_port,
            verify=lab.accessi.cert_path,
            licence=licence,
        )
        with AccessiClient(s) as mr:
            mr.open_interactive()
            mr.set_slice(plane)
            mr.connect_images()
            mr.start()
            frame = mr.next_frame(3.0)
            check_plane(frame, plane)
        with IgtlClient("127.0.0.1", lab.igtl.port) as slicer:
            slicer.send(plane_message(plane))
            image = slicer.wait_for("IMAGE_0", 5.0)
        assert plane_from_image(image).shape == (96, 96)
        # the needle's void: dark along the shaft behind the tip, where the phantom is bright
        r, c = np.rint(tip_px).astype(int)
        shaft = frame.pixels[r, c - 12 : c - 4]
        beside = frame.pixels[r + 5, c - 12 : c - 4]
        assert shaft.mean() < 0.7 * beside.mean()  # 1.5 mm void over 2 mm pixels: ~0.58
        np.testing.assert_allclose(image.image[0], frame.pixels, atol=1e-3)
    assert not (tmp_path / "tty").exists()


def test_thesis_preset_moves_the_real_needle_away_from_the_plan(tmp_path):
    with DigitalLab(_settings(tmp_path, "thesis")) as lab:
        fast = ControllerSettings(cycle_s=0.002, stepper_hz=2000.0, max_steps_per_cycle=20)
        with Controller(lab.endpoints()["serial"], fast) as robot:
            robot.move_to([0, 0, 40, 40, -40])
        planned = lab.controller.model.q_from_steps(np.array([0, 0, 40, 40, -40]))
        # J4 sags by 3 steps (0.577° each) in the thesis preset
        assert abs(lab.controller.true_q()[3] - planned[3]) > np.radians(1.0)


def test_unknown_preset():
    with pytest.raises(ControllerError, match="preset"):
        DigitalLab(LabSettings(preset="perfect"))  # the CLI's deprecated alias only
