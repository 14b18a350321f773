"""Safety drills in this process on the twin's real links (pty, HTTPS, WSS): whatever goes wrong
inside a phase ends in a safe stop with the log complete, never a traceback to the user; the
set-point guard sees what the loop asked for; a lab config without a certificate must say
``insecure`` explicitly."""

from __future__ import annotations

import json

import numpy as np
import pytest
from session_support import SEED, FaultLog, config_of, nth_command, target_pcs

from sunram_lab.cli import main
from sunram_lab.cli import session as cli_session
from sunram_lab.errors import SessionError
from sunram_lab.hardware.controller import Controller, home_steps
from sunram_lab.session import lab as lab_module
from sunram_lab.session.devices import ControllerRobot, DeviceFault, tapped_serial
from sunram_lab.session.lab import LabConfig, controller_settings, open_devices
from sunram_lab.session.log import EventLog, read_events
from sunram_lab.twin import accessi as accessi_twin
from sunram_lab.world.scene import default_scene

pytestmark = pytest.mark.usefixtures("nothing_left_behind")

FIRST_STAGE = 5  # as in test_drills: the first command after the path to the entry


def _released(lab) -> None:
    assert lab.accessi.control is None and lab.accessi.running_template is None
    assert not lab.accessi.sessions


def _overflowing(value: dict, kind: str) -> str:
    """An image message whose ``rows`` is 1e400 (inf once parsed): ``int()`` of it raises
    OverflowError, which the parser does not name."""
    text = json.dumps(
        {"service": "imageStream", "request": "image", "response": {"value": value}}
    )
    rows = value["image"]["dimensions"]["rows"]
    return text.replace(f'"rows": {rows}', '"rows": 1e400', 1)


def test_malformed_image_messages_mid_procedure_stop_safely_exit_4_without_traceback(
    lab, tmp_path, twin_scan, monkeypatch, capsys
):
    # the twin damages every image message from the first stage on in a way the parser lets
    # through as OverflowError; the CLI (over the lab's config) ends in a safe stop, exit 4
    monkeypatch.setattr(accessi_twin, "corrupt_message", _overflowing)
    folder = tmp_path / "log"
    monkeypatch.setattr(
        cli_session,
        "EventLog",
        lambda f: FaultLog(f, nth_command(FIRST_STAGE), lambda: lab.accessi.corrupt_images()),
    )
    real_open = cli_session.open_devices
    # the lab runs at realtime pace only; the twin here steps at the fast pace's rate
    monkeypatch.setattr(
        cli_session, "open_devices", lambda c, log, pace, prev: real_open(c, log, "fast", prev)
    )
    cfg = tmp_path / "lab.json"
    cfg.write_text(json.dumps(config_of(lab).to_dict()))
    lesions = np.asarray(default_scene().lesions.centres_rbf_mm, float)
    k = int(np.random.default_rng([SEED, 7]).integers(len(lesions)))
    target = [str(v) for v in lesions[k]]
    argv = ["session", "--config", str(cfg), "--scan", str(twin_scan), "--log", str(folder)]
    code = main(argv + ["--target", *target, "--json"])
    out, err = capsys.readouterr()
    assert code == 4, err
    assert "Traceback" not in err and "Traceback" not in out
    result = json.loads(out)
    assert result["status"] == "stopped safely" and "unreadable" in result["message"]
    events = read_events(folder)
    abort = [e for e in events if e["kind"] == "abort"]
    assert len(abort) == 1 and abort[0]["action"] == "retract" and abort[0]["scanner_released"]
    rejected = [e for e in events if e["kind"] == "frame_rejected"]
    # the parser names the damage (it once escaped as a bare OverflowError)
    assert "rows: expected a finite number" in rejected[-1]["message"]
    assert lab.controller.position_steps[4] == home_steps()[4]  # the needle out
    _released(lab)
    assert events[-1]["kind"] == "result"


def test_an_internal_error_mid_loop_retracts_and_logs_its_traceback(lab, session_on, tmp_path):
    session, _ = session_on(lab)
    session.preop(twin_scan_dir(), target_pcs_mm=target_pcs())
    real = session.segmenter

    def segmenter(frame, hint=None):
        # a bug in the segmenter (not a SegmenterError) once the needle is in the breast
        if session.controller.position_steps[4] > home_steps()[4]:
            raise ZeroDivisionError("a bug in the segmenter")
        return real(frame, hint=hint)

    session.segmenter = segmenter
    with pytest.raises(DeviceFault) as info:
        session.intraop()
    assert info.value.device == "session" and info.value.reason == "internal"
    assert "ZeroDivisionError" in str(info.value) and "report" in str(info.value)
    abort = [e for e in read_events(tmp_path / "log") if e["kind"] == "abort"]
    assert len(abort) == 1 and abort[0]["action"] == "retract"
    trace = abort[0]["traceback"]
    assert "Traceback" in trace and "a bug in the segmenter" in trace
    assert lab.controller.position_steps[4] == home_steps()[4]
    _released(lab)


@pytest.mark.parametrize(
    "bad", [np.nan, -0.7, 1e30], ids=["nan", "a-fraction-of-a-step", "overflowing"]
)
def test_a_set_point_the_guard_refuses_is_a_fault_and_nothing_is_sent(lab, tmp_path, bad):
    log = EventLog(tmp_path / "log")
    controller = Controller(
        lab.endpoints()["serial"], controller_settings("fast"), serial_factory=tapped_serial(log)
    )
    try:
        robot = ControllerRobot(controller, log)
        home = robot.connect()
        target = home.astype(float)
        target[4] += bad  # -165.7 was cast to -165 and sent
        with pytest.raises(DeviceFault) as info:
            robot.move_to(target)
    finally:
        controller.close()
        log.close()
    assert info.value.device == "controller" and info.value.reason == "guard"
    # the set-point as the loop asked for it, not cast
    assert str(target.tolist()) in str(info.value) and "nothing was sent" in str(info.value)
    events = read_events(tmp_path / "log")
    assert [e["kind"] for e in events].count("guard_refused") == 1
    assert not [e for e in events if e["kind"] == "command"]
    assert not [e for e in events if e["kind"] == "wire" and e.get("frame") == "MOVE"]
    np.testing.assert_array_equal(lab.controller.position_steps, home)


def test_a_config_without_a_certificate_must_say_insecure_and_the_log_says_it(lab, tmp_path):
    e = lab.endpoints()
    plain = {"serial": e["serial"], "accessi": e["accessi"], "accessi_ws": e["accessi_ws"]}
    plain["accessi_licence"] = e["accessi_licence"]
    with pytest.raises(SessionError, match='"insecure": true') as info:
        LabConfig.from_dict(plain)
    assert "accessi_certificate" in str(info.value)
    with pytest.raises(SessionError, match="expected true or false"):
        LabConfig.from_dict({**plain, "insecure": "yes"})
    config = LabConfig.from_dict({**plain, "insecure": True})
    log = EventLog(tmp_path / "log")
    devices = open_devices(config, log, "fast")
    try:
        assert devices.scanner.settings.verify is False and devices.scanner.settings.insecure
    finally:
        devices.close()
        log.close()
    scanner = [ev for ev in read_events(tmp_path / "log") if ev["kind"] == "scanner"]
    assert scanner and all("insecure" in ev["tls"] for ev in scanner)
    # with the certificate: verified, and said so
    pinned = lab_module.LabConfig.from_dict(
        {**plain, "accessi_certificate": e["accessi_certificate"]}
    )
    assert "verified against" in pinned.tls and not pinned.insecure


_SCAN = {}


def twin_scan_dir():
    return _SCAN["dir"]


@pytest.fixture(autouse=True)
def _scan(twin_scan):
    _SCAN["dir"] = twin_scan
