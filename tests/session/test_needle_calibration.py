"""The needle's artefact calibration before the procedure (issue 19.4,
``Session.calibrate_needle``): the acquisition saved and loaded, the segmenter calibrated on it
and the calibration logged (its frames apart from the loop's), a frame with no needle refused,
the gun held on an uncalibrated needle, a resumed session's finder given the logged calibration
back and shown the replayed frames (a whole session with the calibrated finder:
``test_session.py``)."""

from __future__ import annotations

import numpy as np
import pytest
from session_support import SEED, settings, target_pcs

from sunram_lab.errors import SessionError
from sunram_lab.feedback.needle import classical_segmenter
from sunram_lab.feedback.needle_finder import NeedleFinder
from sunram_lab.feedback.policy import LoopResult
from sunram_lab.procedure.needle_calibration import (
    NeedleCalibration,
    StillFrame,
    calibrate_segmenter,
)
from sunram_lab.session.log import EventLog, read_events
from sunram_lab.session.session import Session
from sunram_lab.twin.lab import twin_needle_calibration


@pytest.fixture(scope="module")
def planned(tmp_path_factory, twin_scan, workspace):
    """A pre-operative phase on the twin's scan (no devices): its plan."""
    log = EventLog(tmp_path_factory.mktemp("preop"))
    s = Session(None, None, None, log, settings(), workspace=workspace)
    s.preop(twin_scan, target_pcs_mm=target_pcs())
    log.close()
    return s.plan


@pytest.fixture(scope="module")
def acquisition(planned):
    return twin_needle_calibration(SEED, planned, slice_settings=settings().slice)


def _blank(acq: NeedleCalibration) -> NeedleCalibration:
    """The same planes with no needle in them: even tissue and noise."""
    rng = np.random.default_rng(3)
    shots = [
        StillFrame(np.abs(0.8 + 0.1 * rng.standard_normal(f.pixels.shape)).astype(np.float32),
                   f.plane)  # fmt: skip
        for f in acq.frames
    ]
    return NeedleCalibration(tuple(shots), acq.tip_pcs_mm, acq.hint)


def _session(tmp_path, segmenter, **kw):
    return Session(None, None, segmenter, EventLog(tmp_path / "log"), settings(**kw))


def test_the_acquisition_is_saved_and_loaded_as_it_was(acquisition, tmp_path):
    path = acquisition.save(tmp_path / "needle.npz")
    back = NeedleCalibration.load(path)
    assert len(back.frames) == len(acquisition.frames) == 6
    np.testing.assert_array_equal(back.tip_pcs_mm, acquisition.tip_pcs_mm)
    for a, b in zip(acquisition.frames, back.frames, strict=True):
        np.testing.assert_array_equal(a.pixels, b.pixels)
        np.testing.assert_allclose(b.plane.pcs_from_ics, a.plane.pcs_from_ics, atol=1e-12)
        assert b.plane.shape == a.plane.shape and b.plane.thickness_mm == a.plane.thickness_mm
    np.testing.assert_array_equal(back.hint[0], acquisition.hint[0])
    none = NeedleCalibration(acquisition.frames, acquisition.tip_pcs_mm, None)
    assert NeedleCalibration.load(none.save(tmp_path / "no_hint.npz")).hint is None


def test_a_bad_acquisition_file_is_named(tmp_path, acquisition):
    def acquisition_file(folder):
        return acquisition.save(folder / "good.npz")

    np.savez(tmp_path / "partial.npz", pixels=np.zeros((1, 4, 4)))
    with pytest.raises(SessionError, match=r"missing \['centre_pcs_mm'"):
        NeedleCalibration.load(tmp_path / "partial.npz")
    good = dict(np.load(acquisition_file(tmp_path)))
    for name, value, match in (
        ("hint", np.zeros(3), r"hint: expected \(2, 2\)"),
        ("centre_pcs_mm", good["centre_pcs_mm"][:2], "a frame's plane"),
        ("pixels", good["pixels"][0], r"expected \(frames, rows, cols\)"),
    ):
        np.savez(tmp_path / "bad.npz", **{**good, name: value})
        with pytest.raises(SessionError, match=match):
            NeedleCalibration.load(tmp_path / "bad.npz")
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(SessionError, match="not readable"):
        NeedleCalibration.load(tmp_path / "empty.npz")
    (tmp_path / "text.npz").write_text("not numpy")
    with pytest.raises(SessionError, match="not readable"):
        NeedleCalibration.load(tmp_path / "text.npz")
    with pytest.raises(SessionError, match="no frames"):
        NeedleCalibration((), np.zeros(3))


def test_only_a_segmenter_that_calibrates_can_be_calibrated(acquisition):
    with pytest.raises(SessionError, match="cannot be calibrated"):
        calibrate_segmenter(classical_segmenter, acquisition)
    finder = NeedleFinder()
    cal = calibrate_segmenter(finder, acquisition)
    assert finder.artefact is cal and cal.tip_source in ("bloom", "shaft end")
    # the twin's thesis world draws the tip at the bloom's centre: a small offset
    assert abs(cal.along_mm) < 1.0 and abs(cal.across_mm) < 1.0


def test_the_calibration_is_logged_apart_from_the_loops_frames(acquisition, tmp_path):
    finder = NeedleFinder()
    s = _session(tmp_path, finder)
    cal = s.calibrate_needle(acquisition)
    s.close()
    assert s.artefact is cal and finder.artefact is cal
    assert s.outcome_fields()["artefact_calibrated"] is True
    events = read_events(tmp_path / "log")
    shots = [e for e in events if e["kind"] == "artefact_frame"]
    assert len(shots) == 6 and all((tmp_path / "log" / e["pixels_file"]).exists() for e in shots)
    assert not [e for e in events if e["kind"] == "frame"]  # the loop's replay never sees them
    logged = next(e for e in events if e["kind"] == "artefact_calibration")
    assert logged["frames"] == 6 and logged["along_mm"] == pytest.approx(cal.along_mm)
    assert logged["tip_source"] == cal.tip_source


def test_frames_without_the_needle_are_refused_and_nothing_is_kept(acquisition, tmp_path):
    finder = NeedleFinder()
    s = _session(tmp_path, finder)
    with pytest.raises(SessionError, match="no frame of the 6 could be read"):
        s.calibrate_needle(_blank(acquisition))
    s.close()
    assert s.artefact is None and finder.artefact is None
    events = read_events(tmp_path / "log")
    refused = next(e for e in events if e["kind"] == "refused")
    assert refused["phase"] == "needle calibration" and "air-free tissue" in refused["message"]
    assert not [e for e in events if e["kind"] == "artefact_calibration"]


def test_the_classical_segmenter_and_a_begun_loop_are_refused(acquisition, tmp_path):
    s = _session(tmp_path, classical_segmenter)
    with pytest.raises(SessionError, match="cannot be calibrated"):
        s.calibrate_needle(acquisition)
    s.completed.append("intraop")
    with pytest.raises(SessionError, match="has begun"):
        s.calibrate_needle(acquisition)
    s.close()


def _verified():
    return LoopResult([], [], 0, np.zeros(6), np.zeros(5), [], 0.0, "at_target_verified")


def test_a_verified_tip_fires_only_with_a_calibrated_needle(acquisition, tmp_path):
    s = _session(tmp_path, NeedleFinder())
    s.loop = _verified()
    why = s.fire_refusal(True)
    assert "logged no calibration of the needle" in why and "calibrate_needle" in why
    s.calibrate_needle(acquisition)
    assert s.fire_refusal(True) is None
    s.close()
    with EventLog(tmp_path / "other") as log:
        unchecked = Session(None, None, None, log, settings(fire_needs_calibrated_needle=False))
        unchecked.loop = _verified()
        assert unchecked.fire_refusal(True) is None


def test_a_resumed_session_gives_the_finder_its_calibration_back(acquisition, planned, tmp_path):
    s = _session(tmp_path, NeedleFinder())
    s.plan = planned
    s.log.append("plan", **planned.fields())
    cal = s.calibrate_needle(acquisition)
    s.close()
    finder = NeedleFinder()
    resumed = Session.resume(tmp_path / "log", None, None, finder, settings())
    assert finder.artefact == cal and resumed.artefact == cal
    resume = next(e for e in read_events(tmp_path / "log") if e["kind"] == "resume")
    assert resume["artefact_calibrated"] is True
    resumed.close()
    with pytest.raises(SessionError, match="takes no calibration"):
        Session.resume(tmp_path / "log", None, None, classical_segmenter, settings())


def test_a_session_resumed_before_its_loop_can_still_calibrate(acquisition, planned, tmp_path):
    # it died after the plan, before the needle was calibrated: the loop has not begun
    s = _session(tmp_path, NeedleFinder())
    s.log.append("plan", **planned.fields())
    s._phase("preop", "end")
    s.close()
    resumed = Session.resume(tmp_path / "log", None, None, NeedleFinder(), settings())
    assert resumed.completed == ["preop"] and not resumed.loop_begun
    assert resumed.artefact is None and resumed.calibrate_needle(acquisition) is resumed.artefact
    resumed.close()
    # once the log holds the loop's start, it is too late
    with EventLog(tmp_path / "log") as log:
        log.append("phase", phase="intraop", state="start", resumed=False)
    late = Session.resume(tmp_path / "log", None, None, NeedleFinder(), settings())
    assert late.loop_begun and late.artefact is not None  # the first calibration came back
    late.close()


def test_a_resumed_finder_is_shown_the_replayed_frames(acquisition):
    # the finder's answers depend on the frames it saw (its per-plane history): a resumed
    # session's finder must go live in the state it had, so the replay shows it each frame
    from sunram_lab.session.devices import LoggedSegmenter, Replayer

    class Recorder:
        def __init__(self, remembers):
            self.remembers_frames, self.seen = remembers, []

        def __call__(self, frame, hint=None):
            self.seen.append((frame, hint))
            return None

    logged = {"kind": "segment", "found": True, "tip_px": [5.0, 6.0], "base_px": [1.0, 2.0],
              "confidence": 0.9}  # fmt: skip
    frame, hint = acquisition.frames[0], acquisition.hint
    for remembers in (True, False):
        raw = Recorder(remembers)
        feed = Replayer([logged], ".", live=(None, None, LoggedSegmenter(raw, None), None))
        seg = feed.segment(frame, hint=hint)
        np.testing.assert_array_equal(seg.tip_px, [5.0, 6.0])  # the logged answer, not its own
        assert raw.seen == ([(frame, hint)] if remembers else [])
    assert NeedleFinder().remembers_frames
