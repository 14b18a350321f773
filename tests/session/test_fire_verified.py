"""The session fires the biopsy gun only on a verified tip (issue 19.1): asked to fire after a
loop that could not measure the needle, it holds, logs the decision with its reason, and says
so; the outcome is in the log and the summary; a safe stop is the outcome "aborted"."""

from __future__ import annotations

import numpy as np
import pytest
from session_support import target_pcs

from sunram_lab.feedback.policy import LoopResult
from sunram_lab.hardware.controller import home_steps
from sunram_lab.session.devices import DeviceFault
from sunram_lab.session.log import EventLog, read_events
from sunram_lab.session.session import PHASES, Session, SessionSettings


def _nothing(frame, hint=None):
    """A segmenter that finds nothing, in every frame."""
    return None


@pytest.mark.usefixtures("nothing_left_behind")
def test_fire_is_refused_when_the_loop_could_not_verify_the_tip(
    lab, session_on, tmp_path, twin_scan
):
    session, _ = session_on(lab, fire=True)
    session.segmenter = _nothing
    summary = session.run(twin_scan, target_pcs_mm=target_pcs())
    session.close()
    assert summary["completed"] == list(PHASES) and summary["stopped"] is None
    assert summary["outcome"] == "unverified" and summary["verified"] is False
    assert summary["measured_stages"] == 0
    assert summary["fired"] is False and "fire refused" in summary["fire_refused"]
    assert "at_target_verified" in summary["fire_refused"]
    # held, retracted and home all the same; the scanner released
    np.testing.assert_array_equal(lab.controller.position_steps, home_steps())
    assert lab.accessi.control is None
    events = read_events(tmp_path / "log")
    loop = next(e for e in events if e["kind"] == "loop")
    assert loop["outcome"] == "unverified" and loop["verified"] is False
    assert loop["estimate_bound_mm"] >= session.settings.policy.verify_tolerance_mm
    assert loop["reason"].startswith("the needle was not found in any frame")  # says why
    assert summary["reason"] == loop["reason"] and loop["reason"] in summary["fire_refused"]
    decision = next(e for e in events if e["kind"] == "decision")
    assert (decision["decision"], decision["requested"]) == ("hold", "fire")
    assert decision["outcome"] == "unverified" and "fire refused" in decision["reason"]
    estimates = [e for e in events if e["kind"] == "estimate"]
    assert estimates[-1]["decision"] == "hold"
    assert all("plane_mismatch" in e for e in estimates)


def _loop(outcome):
    """A loop record with nothing but its outcome."""
    return LoopResult([], [], 0, np.zeros(6), np.zeros(5), [], 0.0, outcome)


def test_fire_refusal_follows_the_outcome_and_a_safe_stop_is_aborted(tmp_path):
    with EventLog(tmp_path / "log") as log:
        # the outcome's rule alone (the needle's calibration rule: test_needle_calibration)
        s = Session(None, None, None, log, SessionSettings(fire_needs_calibrated_needle=False))
        assert s.outcome is None and "no loop ran" in s.fire_refusal(True)
        assert s.fire_refusal(False) is None  # asked to hold: nothing to refuse
        s.loop = _loop("unverified")
        assert "'unverified'" in s.fire_refusal(True)
        s.loop = _loop("at_target_verified")
        assert s.fire_refusal(True) is None and s.outcome_fields()["verified"] is True
        s._safe_stop(None, DeviceFault("scanner", "stalled", "drill: no frames"), "intraop")
        assert s.outcome == "aborted" and "'aborted'" in s.fire_refusal(True)
        assert "drill: no frames" in s.outcome_fields()["reason"]
    abort = next(e for e in read_events(tmp_path / "log") if e["kind"] == "abort")
    assert abort["outcome"] == "aborted"


def test_the_cli_says_the_fire_was_refused(capsys):
    from sunram_lab.cli.session import _print

    out = {
        "final_tip_error_mm": 9.1, "tip_error_source": "twin truth", "reinsertions": 0,
        "phases": {"preop": 1.0}, "log": "log", "events": 3, "status": "done", "message": None,
        "outcome": "unverified", "fire_refused": "fire refused: the loop's outcome is ...",
    }  # fmt: skip
    _print(out, as_json=False)
    text = capsys.readouterr().out
    assert "outcome unverified; fire refused" in text


@pytest.mark.usefixtures("nothing_left_behind")
def test_a_verified_tip_fires(lab, session_on, tmp_path):
    # the post-operative decision alone, over the lab's controller, after a loop that ended
    # verified (whether a wire session verifies depends on the frames the machine's load lets
    # through; the loop's verification is pinned by the in-process tests; the needle's
    # calibration rule: test_needle_calibration)
    session, _ = session_on(lab, fire=True, fire_needs_calibrated_needle=False)
    session.loop = _loop("at_target_verified")
    session.postop()
    session.close()
    assert session.fired is True and session.fire_refused is None
    assert session.summary()["verified"] is True
    decision = next(e for e in read_events(tmp_path / "log") if e["kind"] == "decision")
    assert (decision["decision"], decision["requested"]) == ("fire", "fire")
    assert decision["reason"] is None and decision["outcome"] == "at_target_verified"
    np.testing.assert_array_equal(lab.controller.position_steps, home_steps())
