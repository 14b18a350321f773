"""The session on the twin through the real protocols: the whole procedure, its log, the replay
that rebuilds the estimates, phases refused for missing inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from session_support import SEED, target_pcs

from sunram_lab.errors import SessionError
from sunram_lab.feedback.needle_finder import NeedleFinder
from sunram_lab.hardware.controller import home_steps
from sunram_lab.session.log import LOG_NAME, EventLog, read_events
from sunram_lab.session.session import PHASES, Session, phase_times
from sunram_lab.twin.lab import twin_needle_calibration, twin_truth

pytestmark = pytest.mark.usefixtures("nothing_left_behind")


def test_the_whole_procedure_is_logged_and_replays_to_the_same_estimates(
    lab, session_on, tmp_path, twin_scan
):
    # the needle finder, calibrated to the twin's needle between the plan and the loop (issue
    # 19.4), and asked to fire: it fires exactly when the loop verified the tip (whether a wire
    # session verifies depends on the frames the machine's load lets through; the rule itself:
    # test_needle_calibration)
    session, _ = session_on(lab, fire=True)
    session.segmenter = NeedleFinder()

    def image_the_needle(plan):
        return twin_needle_calibration(SEED, plan, slice_settings=session.settings.slice)

    summary = session.run(twin_scan, needle_calibration=image_the_needle,
                          target_pcs_mm=target_pcs())  # fmt: skip
    assert summary["completed"] == list(PHASES) and summary["stopped"] is None
    assert summary["artefact_calibrated"] is True
    assert summary["fired"] is summary["verified"]
    assert (summary["fire_refused"] is None) is summary["verified"]
    np.testing.assert_array_equal(lab.controller.position_steps, home_steps())  # home again
    assert lab.accessi.control is None and not lab.accessi.sessions  # scanner released
    session.close()
    events = read_events(tmp_path / "log")
    kinds = {e["kind"] for e in events}
    assert {"calibration", "plan", "command", "done", "wire", "slice", "frame", "segment"} <= kinds
    assert {"clock", "estimate", "loop", "decision", "phase"} <= kinds
    order = [e["kind"] for e in events]  # calibrated after the plan, before the loop's frames
    assert order.index("plan") < order.index("artefact_calibration") < order.index("frame")
    assert order.count("artefact_frame") == 6
    # every command and its acknowledgement, the board's ACK and DONE on the wire in between
    wire_kinds = {e["frame"] for e in events if e["kind"] == "wire"}
    assert {"MOVE", "ACK", "DONE", "QUERY", "REPORT"} <= wire_kinds
    commands = [e for e in events if e["kind"] == "command"]
    dones = [e for e in events if e["kind"] == "done"]
    assert [e["steps"] for e in commands] == [e["steps"] for e in dones]
    # both clocks on every line; frames with their geometry, timestamps and pixels
    assert all("t_mono_s" in e and "t_wall" in e for e in events)
    frame = next(e for e in events if e["kind"] == "frame")
    assert {"acquired_s", "received_s", "centre_pcs_mm", "normal", "pixels_file"} <= set(frame)
    assert (tmp_path / "log" / frame["pixels_file"]).is_file()
    assert frame["acquired_s"] <= frame["received_s"]
    # the replay plays the log back through the loop: the same estimates, bit for bit
    replay = Session.replay(tmp_path / "log", session.settings)
    assert len(replay.estimates) == len(session.loop.stages) > 0
    np.testing.assert_array_equal(replay.estimates, replay.logged_estimates)
    assert replay.loop.reinsertions == session.loop.reinsertions
    # the twin's physical needle rebuilt from the wire's DONE frames is the twin's own
    np.testing.assert_allclose(
        twin_truth(events, seed=1, preset="thesis"), lab.needle().tip_rbf_mm, atol=1e-9
    )
    times = phase_times(events)
    assert set(times) == set(PHASES) and all(t > 0 for t in times.values())
    # a log cut mid-procedure cannot be replayed to its end: resume it
    lines = (tmp_path / "log" / LOG_NAME).read_text().splitlines(keepends=True)
    cut = next(i for i, line in enumerate(lines) if '"kind": "estimate"' in line)
    half = tmp_path / "half"
    half.mkdir()
    (half / "frames").symlink_to(tmp_path / "log" / "frames")
    # the process died mid-loop: a third of the intra-operative lines, the last one half written
    keep = lines[: cut // 3]
    (half / LOG_NAME).write_text("".join(keep) + lines[cut // 3][:25])
    with pytest.raises(SessionError, match="resume it first"):
        Session.replay(half, session.settings)


def test_a_phase_without_its_inputs_is_refused_naming_them(tmp_path, twin_scan):
    with EventLog(tmp_path / "log") as log:
        bare = Session(None, None, None, log)
        with pytest.raises(SessionError, match="no plan"):
            bare.intraop()
        with pytest.raises(SessionError, match="the calibration scan and a target"):
            bare.preop()
    events = read_events(tmp_path / "log")
    assert [e["kind"] for e in events] == ["refused", "refused"]


def test_links_missing_are_named_before_anything_moves(tmp_path, twin_scan, workspace):
    with EventLog(tmp_path / "log") as log:
        s = Session(None, None, None, log, workspace=workspace)
        s.preop(twin_scan, target_pcs_mm=target_pcs())
        with pytest.raises(SessionError) as info:
            s.intraop()
    text = str(info.value)
    assert "the controller" in text and "the scanner" in text and "segmenter" in text


def test_a_twin_started_with_stop_at_exit_dies_with_its_process(tmp_path):
    """A notebook kernel that ends (after a failed cell, say) leaves no twin listening."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from sunram_lab.twin.process import TwinProcess\n"
        f"t = TwinProcess({str(tmp_path)!r}, stop_at_exit=True)\n"
        "t.start()\n"
        "print(t.pid, flush=True)\n"
        "raise SystemExit(0)\n"  # no stop(): the exit hook must do it
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    pid = int(done.stdout.split()[-1])
    stat = Path(f"/proc/{pid}/stat")
    assert not stat.exists() or stat.read_text().rsplit(")", 1)[1].split()[0] == "Z"
