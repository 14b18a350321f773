"""Failure drills through the real links on the twin (pty, HTTPS, WSS): each ends in a safe stop
(the robot holds or retracts, the scanner is released, the log is complete) with a message that
says what happened and what to do."""

from __future__ import annotations

import time

import numpy as np
import pytest
from session_support import FaultLog, later, nth_command, target_pcs

from sunram_lab.calibration.pipeline import calibrate
from sunram_lab.errors import SessionError
from sunram_lab.hardware.controller import Controller, home_steps
from sunram_lab.imaging.dicom import read_series
from sunram_lab.planning.mesh import breast_mesh_from_scan
from sunram_lab.session.devices import DeviceFault
from sunram_lab.session.lab import controller_settings
from sunram_lab.session.log import read_events
from sunram_lab.session.session import Session
from sunram_lab.widgets.picker import TargetPicker
from sunram_lab.world.scans import ScanRecipe, write_scan

pytestmark = pytest.mark.usefixtures("nothing_left_behind")

FIRST_STAGE = 5  # the plan's poses up to the entry come first (entry pose 4 for seed 1)


def _safe_stop(lab, folder, action: str) -> dict:
    """The log ends in an abort with ``action``; the scanner is released; the robot holds."""
    events = read_events(folder)
    abort = [e for e in events if e["kind"] == "abort"]
    assert len(abort) == 1 and abort[0]["action"] == action
    assert abort[0]["scanner_released"]
    assert lab.accessi.control is None and lab.accessi.running_template is None
    assert not lab.accessi.sessions  # deregistered
    # every command that was acknowledged is in the log, and nothing moves any more
    before = lab.controller.position_steps
    time.sleep(0.1)
    np.testing.assert_array_equal(lab.controller.position_steps, before)
    return abort[0]


def _drill(lab, session_on, tmp_path, when, action, **settings):
    log = FaultLog(tmp_path / "log", when, action)
    session, _ = session_on(lab, log, **settings)
    session.preop(lab_scan(), target_pcs_mm=target_pcs())
    with pytest.raises(DeviceFault) as info:
        session.intraop()
    return session, info.value


_SCAN = {}


def lab_scan():
    return _SCAN["dir"]


@pytest.fixture(autouse=True)
def _scan(twin_scan):
    _SCAN["dir"] = twin_scan


def test_serial_link_unplugged_mid_move_holds_and_resumes_without_repeating(
    lab, session_on, tmp_path
):
    trigger = later(0.02, lab.controller.unplug)
    session, fault = _drill(lab, session_on, tmp_path, nth_command(FIRST_STAGE), trigger)
    trigger.thread.join()
    assert fault.device == "controller" and fault.reason == "unplugged"
    assert "cable" in str(fault) and "--resume" in str(fault)
    abort = _safe_stop(lab, tmp_path / "log", "hold")
    assert abort["reason"] == "unplugged"
    # plug back in and resume from the log: the position is read, nothing acknowledged is sent
    lab.controller.replug()
    session.log.close()
    events = read_events(tmp_path / "log")
    acknowledged = [e["steps"] for e in events if e["kind"] == "done" and e["phase"] == "intraop"]
    resumed = Session.resume(
        tmp_path / "log",
        Controller(lab.endpoints()["serial"], controller_settings("fast")),
        session.scanner.__class__(session.scanner.settings).__enter__(),
        session.segmenter,
        session.settings,
    )
    try:
        resumed.intraop()
    finally:
        resumed.controller.close()
        resumed.release_scanner()
        resumed.close()
    events = read_events(tmp_path / "log")
    sent = [e["steps"] for e in events if e["kind"] == "command" and e["phase"] == "intraop"]
    # the commands before the fault, once each; the interrupted one completed once; then on
    assert sent[: len(acknowledged)] == acknowledged
    assert sent[len(acknowledged)] == sent[len(acknowledged) + 1]  # the interrupted move
    commands = [c.steps.tolist() for c in resumed.loop.commands]
    assert commands == sent[: len(acknowledged) + 1] + sent[len(acknowledged) + 2 :]


def test_nack_storm_holds_and_says_the_board_refuses(lab, session_on, tmp_path):
    session, fault = _drill(
        lab, session_on, tmp_path, nth_command(FIRST_STAGE), lambda: lab.controller.nack_every(1)
    )
    assert fault.reason == "nack_storm" and "BUSY" in str(fault)
    assert "overloaded" in str(fault)
    _safe_stop(lab, tmp_path / "log", "hold")
    events = read_events(tmp_path / "log")
    nacks = [e for e in events if e["kind"] == "wire" and e.get("frame") == "NACK"]
    assert len(nacks) >= 4  # the first try and its three retries, each NACKed on the wire


def test_one_corrupted_frame_is_retried_and_a_damaging_line_stops(lab, session_on, tmp_path):
    # one damaged frame: the board NACKs it (CRC), the host re-sends, the move completes; a
    # line that damages every frame: the retries run out
    def damage():
        lab.controller.corrupt_next(1)
        log.when, log.fired = nth_command(FIRST_STAGE + 1), False
        log.action = lambda: lab.controller.corrupt_next(1000)

    log = FaultLog(tmp_path / "log", nth_command(FIRST_STAGE), damage)
    session, _ = session_on(lab, log)
    session.preop(lab_scan(), target_pcs_mm=target_pcs())
    with pytest.raises(DeviceFault) as info:
        session.intraop()
    assert info.value.reason == "nack_storm" and "CHECKSUM" in str(info.value)
    assert "cable" in str(info.value)
    events = read_events(tmp_path / "log")
    done = [e for e in events if e["kind"] == "done" and e["command"] == FIRST_STAGE]
    assert done and done[0]["retries"] == 1  # the single damaged frame cost one retry
    _safe_stop(lab, tmp_path / "log", "hold")


@pytest.mark.parametrize(
    ("fault", "reason", "advice"),
    [
        (lambda lab: lab.accessi.stall_stream(), "stalled", "template"),
        (lambda lab: lab.accessi.backdate_frames(5.0), "stale", "clock"),
        (lambda lab: lab.accessi.misplace_frames(20.0), "wrong_plane", "slice"),
    ],
    ids=["stream-stalls", "stale-frames", "wrong-plane"],
)
def test_scanner_faults_retract_the_needle_and_release_the_scanner(
    lab, session_on, tmp_path, fault, reason, advice
):
    session, err = _drill(lab, session_on, tmp_path, nth_command(FIRST_STAGE), lambda: fault(lab))
    assert err.device == "scanner" and err.reason == reason
    assert advice in str(err) and "resume" in str(err)
    _safe_stop(lab, tmp_path / "log", "retract")
    assert lab.controller.position_steps[4] == home_steps()[4]  # J5 back to the home stroke
    events = read_events(tmp_path / "log")
    rejected = [e for e in events if e["kind"] == "frame_rejected"]
    assert len(rejected) >= session.settings.max_bad_frames
    assert {e["reason"] for e in rejected[-session.settings.max_bad_frames :]} == {reason}


def test_one_corrupted_image_message_is_discarded_and_the_procedure_ends_at_the_target(
    lab, session_on, tmp_path
):
    # from the first stage on, the twin damages its next image message each time the session
    # sets a slice, until the session has read one (the client keeps only the newest message,
    # so one sent while it is busy may be overtaken by the next, as at the scanner)
    seen = {"armed": False, "unreadable": 0}

    def when(e):
        if e["kind"] == "frame_rejected" and e["reason"] == "unreadable":
            seen["unreadable"] += 1
        seen["armed"] |= nth_command(FIRST_STAGE)(e)
        return seen["armed"] and e["kind"] == "slice" and not seen["unreadable"]

    def damage():
        log.fired = False  # armed again until one damaged message has been read
        lab.accessi.corrupt_images(1)

    log = FaultLog(tmp_path / "log", when, damage)
    session, _ = session_on(lab, log)
    plan = session.preop(lab_scan(), target_pcs_mm=target_pcs())
    loop = session.intraop()
    tip_error_mm = float(np.linalg.norm(lab.needle().tip_rbf_mm - plan.target_rbf_mm))
    session.postop()
    assert session.completed == ["preop", "intraop", "postop"] and session.stopped is None
    events = read_events(tmp_path / "log")
    rejected = [e for e in events if e["kind"] == "frame_rejected"]
    unreadable = [e for e in rejected if e["reason"] == "unreadable"]
    assert 1 <= len(unreadable) <= lab.accessi.images_corrupted
    assert len(unreadable) < session.settings.max_bad_frames
    # logged with the reason, and discarded: the request returned no frame, none was kept
    for e in unreadable:
        assert "image stream:" in e["message"] and "discarded" in e["message"]
        following = events[events.index(e) + 1]
        assert following["kind"] == "frame_missing"
    kept = {e["number"] for e in events if e["kind"] == "frame"}
    assert not kept & {e["number"] for e in unreadable if e["number"] is not None}
    assert sum(st.frames_missing for st in loop.stages) >= len(unreadable)
    assert not [e for e in events if e["kind"] == "abort"]
    # the procedure goes on to its end with an estimate it measured. How close that estimate
    # gets is not this drill's question: over the wire the frames the loop sees depend on the
    # machine's load (on a loaded 2-core machine it ended at 1.15 mm estimated after its
    # corrections ran out, where a quiet one reaches the 0.6 mm tolerance); the loop's accuracy
    # is pinned deterministically by the in-process tests (tests/studies/test_closed_loop.py)
    assert np.isfinite(session.estimated_tip_error_mm)
    assert any(st.measured for st in loop.stages)
    # at the target: verified ("stop"), or holding unverified once its looks and corrections
    # are spent (issue 19: a spent correction no longer ends on "adjust")
    assert loop.stages[-1].decision in ("stop", "hold")
    assert tip_error_mm < 2.0, tip_error_mm
    np.testing.assert_array_equal(lab.controller.position_steps, home_steps())
    assert lab.accessi.control is None and not lab.accessi.sessions


def test_a_stream_of_corrupted_image_messages_retracts_and_names_them(lab, session_on, tmp_path):
    # every image message damaged, the three corruptions in turn: each is refused as it
    # arrives, so the run of rejections fills up within max_bad_frames requests, none of which
    # waited out the stall timeout: the stop comes within the stall bound
    session, err = _drill(
        lab, session_on, tmp_path, nth_command(FIRST_STAGE), lambda: lab.accessi.corrupt_images()
    )
    assert err.device == "scanner" and err.reason == "unreadable"
    message = str(err)
    assert "corrupted image messages" in message and "frames " in message
    assert "raw 16-bit" in message and "resume" in message
    _safe_stop(lab, tmp_path / "log", "retract")
    assert lab.controller.position_steps[4] == home_steps()[4]
    events = read_events(tmp_path / "log")
    n_bad = session.settings.max_bad_frames
    rejected = [e for e in events if e["kind"] == "frame_rejected"]
    run = rejected[-n_bad:]
    assert {e["reason"] for e in run} == {"unreadable"}
    assert not [e for e in rejected if e["reason"] == "stalled"]
    named = [str(e["number"]) for e in run if e["number"] is not None]
    assert named and all(n in message for n in named)  # the message names the images
    # nothing from the corrupted stream was kept as a frame after the fault began
    first_bad = events.index(run[0])
    assert not [e for e in events[first_bad:] if e["kind"] == "frame"]
    assert lab.accessi.images_corrupted >= n_bad


def test_unreachable_target_from_the_picker_is_refused_before_anything_moves(
    lab, session_on, tmp_path
):
    session, _ = session_on(lab)
    with pytest.raises(SessionError):  # a target must be given
        session.preop(lab_scan())
    # the picker on the scan and its calibration: a pick in a marker, outside the breast
    volume = read_series(lab_scan())
    cal = calibrate(volume, workers=1)
    mesh = breast_mesh_from_scan(volume, cal.rbf_from_pcs @ volume.pcs_from_dcs)
    picker = TargetPicker(volume, cal.rbf_from_dcs, mesh)
    marker_pcs = cal.markers_pcs_mm[0]
    assert not picker.set_target_pcs(marker_pcs)
    assert picker.error is not None  # the picker refuses it and says why
    with pytest.raises(SessionError, match="refused") as info:
        session.preop(lab_scan(), target_pcs_mm=marker_pcs)
    assert "breast" in str(info.value) or "reach" in str(info.value)
    events = read_events(session.log.folder)
    assert not [e for e in events if e["kind"] == "command"]
    assert [e for e in events if e["kind"] == "refused"]
    np.testing.assert_array_equal(lab.controller.position_steps, home_steps())


def test_calibration_with_too_large_a_residual_is_refused(lab, session_on, tmp_path):
    # a marker holder built 0.7 mm (SD) off its drawing: the largest residual exceeds 1.5 mm
    folder, _ = write_scan(
        ScanRecipe(name="off", seed=1, tilt_max_deg=0.0, shift_max_mm=0.0, asbuilt_sd_mm=0.7),
        tmp_path / "off",
    )
    session, _ = session_on(lab)
    with pytest.raises(SessionError, match="residual") as info:
        session.preop(folder / "dicom", target_pcs_mm=target_pcs())
    assert "scan again" in str(info.value)
    events = read_events(session.log.folder)
    cal = [e for e in events if e["kind"] == "calibration"]
    assert cal and not cal[0]["ok"] and cal[0]["max_residual_mm"] > 1.5
    assert not [e for e in events if e["kind"] == "plan"]
    with pytest.raises(SessionError, match="no plan"):
        session.intraop()
    np.testing.assert_array_equal(lab.controller.position_steps, home_steps())
