"""The needle finder (issue 19.4): bubbles, tracks, shifted blooms, no-needle frames, ambiguity,
accuracy against ``segment_needle`` on frames written independently of the twin and on the
twin's own frames."""

import types

import independent_frames as F
import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.errors import FeedbackError
from sunram_lab.feedback import ScanPlane, plane_through_needle, segment_needle
from sunram_lab.feedback.needle_finder import (
    ArtefactCalibration,
    NeedleFinder,
    calibrate_artefact,
    find_needle,
    flatten_dark_disc,
)
from sunram_lab.world.realtime import Needle, NeedleArtefact, RealtimeSettings, render_frame
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import Lesions, default_scene

PCS_FROM_RBF = nominal_pcs_from_rbf()
RBF_FROM_PCS = frames.invert(PCS_FROM_RBF)
SCENE = default_scene()
#: this needle, as the independent frames draw it when they are told
NEEDLE = {"void_radius_mm": 1.3, "void_signal": 0.15}


def _tip_error(seg, f):
    return np.inf if seg is None else float(np.linalg.norm((seg.tip_px - f.tip_px) * f.spacing_mm))


def _calibration(bloom_mm=3.0, seed=99, snr=14.0):
    """One frame of this needle at a known depth, in tissue with nothing else dark."""
    f = F.make_frame(
        np.random.default_rng(seed), bloom_radius_mm=bloom_mm, bubbles=0, tracks=0, snr=snr,
        depth_mm=30.0, **NEEDLE,
    )  # fmt: skip
    return calibrate_artefact(f.pixels, f.spacing_mm, f.tip_px, f.hint)


def _plane(f):
    """A plane for an independent frame (any fixed one: frames of one sequence share it)."""
    rows, cols = f.pixels.shape
    return ScanPlane([0.0, 0.0, 0.0], [1, 0, 0], [0, 1, 0], [0, 0, 1], f.spacing_mm, (rows, cols))


# ------------------------------------------------------------------------ distractors


def test_a_bubble_beside_the_needles_path_is_not_taken_for_it():
    cal = _calibration()
    rng = np.random.default_rng(31)
    errors = []
    for i in range(12):
        f = F.make_frame(
            rng, bloom_radius_mm=3.0, bubbles=3, tracks=0, snr=(10.0, 14.0)[i % 2],
            bubble_beside_tip=True, spacing_mm=F.SPACINGS_MM[i % 4], **NEEDLE,
        )  # fmt: skip
        seg = find_needle(f.pixels, f.spacing_mm, f.hint, artefact=cal).segment
        errors.append(_tip_error(seg, f))
    errors = np.array(errors)  # inf: nothing reported (allowed once), never a bubble's place
    found = errors[np.isfinite(errors)]
    assert len(found) >= 11 and np.median(found) < 1.0 and found.max() < 2.5, np.round(errors, 2)
    # the bubbles alone, with the needle not yet in: nothing
    for i in range(8):
        f = F.make_frame(rng, kind="not inserted", bubbles=6, tracks=0, bubble_beside_tip=True)
        assert find_needle(f.pixels, f.spacing_mm, f.hint, artefact=cal).status == "none"
        assert find_needle(f.pixels, f.spacing_mm, f.hint).status == "none"


def test_an_old_track_parallel_beside_the_needle_is_not_taken_for_it():
    """A track 4–6 mm beside the needle, 15 mm deeper: the calibrated finder takes the needle
    (it blooms; the track does not)."""
    cal = _calibration()
    rng = np.random.default_rng(32)
    errors = []
    for i in range(12):
        off = (4.0 + 2.0 * rng.random()) * (-1) ** i
        f = F.make_frame(
            rng, bloom_radius_mm=3.0, bubbles=0, tracks=1, track_beside_hint=True,
            track_offset_mm=(off, 40.0), depth_mm=25.0, snr=(10.0, 14.0)[i % 2],
            spacing_mm=F.SPACINGS_MM[i % 4], **NEEDLE,
        )  # fmt: skip
        seg = find_needle(f.pixels, f.spacing_mm, f.hint, artefact=cal).segment
        errors.append(_tip_error(seg, f))
    errors = np.array(errors)  # the track's end is ≥ 15 mm from the tip: taking it errs ≥ 4 mm
    found = errors[np.isfinite(errors)]
    assert len(found) >= 11 and np.median(found) < 1.0 and found.max() < 2.5, np.round(errors, 2)


def test_a_track_is_static_a_needle_moves_through_the_same_plane():
    """No bloom, no calibration: the needle and a track 4.5 mm beside it, ending where the
    needle's tip will be. The second frame through the same plane, with the needle 10 mm
    deeper and the hint moved with it: the track did not change, the needle did."""
    finder = NeedleFinder()
    results = []
    for depth in (20.0, 30.0, 40.0):
        f = F.make_frame(
            np.random.default_rng(33), bloom_radius_mm=0.0, bubbles=0, tracks=1,
            track_beside_hint=True, track_offset_mm=(4.5, 30.0), track_look=(1.3, 0.15),
            depth_mm=depth, snr=14.0,
            hint_sd_mm=0.0, noise_rng=np.random.default_rng(int(depth)), **NEEDLE,
        )  # fmt: skip
        frame = types.SimpleNamespace(pixels=f.pixels, plane=_plane(f), acquired_s=depth)
        seg = finder(frame, hint=f.hint)
        static = any("static" in c["reason"] for c in finder.last.candidates)
        results.append((finder.last.status, _tip_error(seg, f), static))
    # at 30 mm the needle's tip meets the track's end: one frame alone cannot tell them
    single = F.make_frame(
        np.random.default_rng(33), bloom_radius_mm=0.0, bubbles=0, tracks=1,
        track_beside_hint=True, track_offset_mm=(4.5, 30.0), track_look=(1.3, 0.15),
            depth_mm=30.0, snr=14.0,
        hint_sd_mm=0.0, noise_rng=np.random.default_rng(30), **NEEDLE,
    )  # fmt: skip
    assert find_needle(single.pixels, single.spacing_mm, single.hint).status == "ambiguous"
    # with the previous frame through the plane it can (and after it too)
    for status, err, static in results[1:]:  # the track told apart by not having changed
        assert status == "found" and err < 2.0 and static, results
    assert finder.counts["found"] >= 2


def test_a_needle_retracted_through_the_same_plane_is_not_static():
    """Deep, then retracted to 15 mm (the hint moved back): its shaft lies where it was, but
    its tip's darkness is gone from where it was: it changed, it is the needle."""
    finder = NeedleFinder()
    for depth in (40.0, 15.0):
        f = F.make_frame(
            np.random.default_rng(36), bloom_radius_mm=3.0, bubbles=0, tracks=0, depth_mm=depth,
            snr=14.0, hint_sd_mm=0.0, noise_rng=np.random.default_rng(int(depth)), **NEEDLE,
        )  # fmt: skip
        frame = types.SimpleNamespace(pixels=f.pixels, plane=_plane(f), acquired_s=depth)
        seg = finder(frame, hint=f.hint)
        assert finder.last.found and _tip_error(seg, f) < 1.5, finder.last.reason


def test_an_ambiguous_frame_is_reported_as_such():
    """A bloomless needle and a track as dark, 4.5 mm beside it, ending at the same depth, the
    hint between them: no needle is guessed; the loop's call gives None and counts it."""
    f = F.make_frame(
        np.random.default_rng(34), bloom_radius_mm=0.0, bubbles=0, tracks=1,
        track_beside_hint=True, track_offset_mm=(4.5, 30.0), track_look=(1.3, 0.15),
            depth_mm=30.0, snr=14.0,
        hint_sd_mm=0.0, **NEEDLE,
    )  # fmt: skip
    finding = find_needle(f.pixels, f.spacing_mm, f.hint)
    assert finding.ambiguous and finding.segment is None
    assert "cannot be told" in finding.reason
    finder = NeedleFinder()
    frame = types.SimpleNamespace(pixels=f.pixels, plane=_plane(f), acquired_s=0.0)
    assert finder(frame, hint=f.hint) is None
    assert finder.counts == {"ambiguous": 1} and finder.last.ambiguous


# ------------------------------------------------------------------------ no needle


def test_no_needle_frames_with_a_hint_give_none():
    """The 24 no-needle frames of the independent set (not inserted, in air, out of the slice;
    tracks and bubbles near the hint): the calibrated finder reports no needle in any."""
    cal = _calibration()
    assert cal.blooms
    frames_ = F.no_needle_set()
    assert len(frames_) == 24
    found = [
        i
        for i, f in enumerate(frames_)
        if find_needle(f.pixels, f.spacing_mm, f.hint, artefact=cal).found
    ]
    assert found == []


# ------------------------------------------------------------------------ the artefact offset


def _twin_frame(tip, d, rng, art, snr=10.0):
    d = np.asarray(d, float) / np.linalg.norm(d)
    plane = plane_through_needle(
        frames.apply(PCS_FROM_RBF, tip), frames.apply_direction(PCS_FROM_RBF, d)
    )
    return render_frame(
        SCENE, plane, RBF_FROM_PCS, Needle.straight(tip, d), rng,
        RealtimeSettings(snr=snr, artefact=art),
    )  # fmt: skip


def _twin_needles(rng, count):
    out = []
    while len(out) < count:
        tip = np.array([0.0, 105.0, 40.0]) + rng.uniform([-30, -25, -20], [30, 20, 20])
        d = np.array([0.0, 1.0, 0.0]) + rng.normal(0, 0.25, 3)
        out.append((tip, d / np.linalg.norm(d)))
    return out


def _twin_errors(art, snr, finder, seed=41, count=16):
    rng = np.random.default_rng(seed)
    errors = []
    for tip, d in _twin_needles(rng, count):
        f = _twin_frame(tip, d, rng, art, snr)
        if not f.truth.needle_in_tissue or np.linalg.norm(tip - f.truth.entry_rbf_mm) < 10:
            continue
        hint = (f.truth.tip_px + rng.normal(0, 2, 2), f.truth.entry_px + rng.normal(0, 2, 2))
        seg = finder(f.pixels, f.plane.pixel_spacing_mm, hint)
        errors.append(
            np.inf if seg is None
            else np.linalg.norm(seg.to_pcs(f.plane)[0] - frames.apply(PCS_FROM_RBF, tip))
        )  # fmt: skip
    return np.array(errors)


def test_a_bloom_shifted_2_mm_along_does_not_shift_the_calibrated_tip():
    art = NeedleArtefact(bloom_offset_mm=(2.0, 0.0))
    rng = np.random.default_rng(40)
    cf = _twin_frame(np.array([0.0, 100.0, 40.0]), [0.0, 1.0, 0.0], rng, art)
    cal = calibrate_artefact(
        cf.pixels, cf.plane.pixel_spacing_mm, cf.truth.tip_px, (cf.truth.tip_px, cf.truth.entry_px)
    )
    assert cal.along_mm == pytest.approx(2.0, abs=0.4) and abs(cal.across_mm) < 0.4
    calibrated = _twin_errors(
        art, 10.0, lambda p, s, h: find_needle(p, s, h, artefact=cal).segment
    )
    uncalibrated = _twin_errors(art, 10.0, lambda p, s, h: segment_needle(p, s, hint=h))
    assert np.median(uncalibrated) > 1.5  # the shift is there to be undone
    assert np.median(calibrated) < 0.5 and np.mean(np.isfinite(calibrated)) >= 0.9
    # the session's way: the finder calibrated on the frame and the true tip in PCS
    finder = NeedleFinder()
    tip_pcs = frames.apply(PCS_FROM_RBF, np.array([0.0, 100.0, 40.0]))
    got = finder.calibrate(cf, tip_pcs, hint=(cf.truth.tip_px, cf.truth.entry_px))
    assert got == cal and finder.artefact is got
    # several frames of the still needle: their medians
    more = [
        _twin_frame(np.array([0.0, 100.0, 40.0]), [0.0, 1.0, 0.0], rng, art) for _ in range(3)
    ]
    got = finder.calibrate(more, tip_pcs, hint=(cf.truth.tip_px, cf.truth.entry_px))
    assert got.tip_source == "bloom" and got.along_mm == pytest.approx(2.0, abs=0.3)
    # a frame it cannot read (the needle invisible in it) is left out, not guessed; none: it
    # raises and keeps the calibration it had
    blank = _twin_frame(np.array([0.0, 100.0, 40.0]), [0.0, 1.0, 0.0], rng,
                        NeedleArtefact(contrast=0.0))  # fmt: skip
    h = (cf.truth.tip_px, cf.truth.entry_px)
    assert finder.calibrate([blank, *more], tip_pcs, hint=h) == got
    with pytest.raises(FeedbackError, match="calibration frame"):
        finder.calibrate([blank, blank], tip_pcs, hint=h)
    assert finder.artefact == got


def test_a_bloom_beside_the_needle_does_not_move_the_tip_across():
    """The tip lies on the shaft's axis: a bloom 1.5 mm across (in the slice) leaves it."""
    art = NeedleArtefact(bloom_offset_mm=(0.0, 1.5))
    new = _twin_errors(art, None, lambda p, s, h: find_needle(p, s, h).segment)
    old = _twin_errors(art, None, lambda p, s, h: segment_needle(p, s, hint=h))
    assert np.median(new) < 0.25 < np.median(old)


def test_without_a_bloom_the_tip_is_still_found():
    art = NeedleArtefact(bloom_radius_mm=0.0)
    new = _twin_errors(art, 10.0, lambda p, s, h: find_needle(p, s, h).segment)
    assert np.median(new) < 0.6 and np.mean(new < 1.5) >= 0.9


def test_artefact_offset_applies_to_its_own_source_only():
    cal = ArtefactCalibration(along_mm=2.0, tip_source="bloom", bloom_radius_mm=0.0)
    f = F.make_frame(
        np.random.default_rng(35), bloom_radius_mm=0.0, bubbles=0, tracks=0, snr=20.0, **NEEDLE
    )
    plain = find_needle(f.pixels, f.spacing_mm, f.hint)
    with_cal = find_needle(f.pixels, f.spacing_mm, f.hint, artefact=cal)
    assert plain.tip_source == with_cal.tip_source == "shaft end" and not with_cal.calibrated
    np.testing.assert_allclose(plain.segment.tip_px, with_cal.segment.tip_px)


# ------------------------------------------------------------------------ accuracy


def test_accuracy_on_independent_frames_no_worse_than_segment_needle():
    errs_new, errs_old = [], []
    for f in F.needle_set():
        errs_new.append(_tip_error(find_needle(f.pixels, f.spacing_mm, f.hint).segment, f))
        errs_old.append(_tip_error(segment_needle(f.pixels, f.spacing_mm, hint=f.hint), f))
    new, old = np.array(errs_new), np.array(errs_old)
    assert np.mean(new < 2.0) >= np.mean(old < 2.0)
    assert np.median(new) <= np.median(old) + 0.2


def test_accuracy_on_the_twins_frames_no_worse_than_segment_needle():
    """Clean frames without a hint (test_needle's case) and noisy ones with the hint."""
    rng = np.random.default_rng(11)
    for tip, d in _twin_needles(rng, 20):
        f = _twin_frame(tip, d, rng, NeedleArtefact(), snr=None)
        if not f.truth.needle_in_tissue or np.linalg.norm(tip - f.truth.entry_rbf_mm) < 10:
            continue
        seg = find_needle(f.pixels, f.plane.pixel_spacing_mm).segment
        assert np.linalg.norm(seg.to_pcs(f.plane)[0] - frames.apply(PCS_FROM_RBF, tip)) < 2.0
    new = _twin_errors(NeedleArtefact(), 10.0, lambda p, s, h: find_needle(p, s, h).segment)
    old = _twin_errors(NeedleArtefact(), 10.0, lambda p, s, h: segment_needle(p, s, hint=h))
    assert np.median(new) < 0.5 and np.mean(new < 1.5) >= np.mean(old < 1.5) - 0.07


# ------------------------------------------------------------------------ inputs


def test_rejects_bad_inputs_like_segment_needle():
    with pytest.raises(FeedbackError, match="pixels"):
        find_needle(np.zeros((4, 64, 64)), 1.0)
    with pytest.raises(FeedbackError, match="spacing_mm"):
        find_needle(np.ones((32, 32)), 0.0)
    with pytest.raises(FeedbackError, match="hint"):
        find_needle(np.ones((32, 32)), 1.0, hint=([1, 2, 3], [1, 2]))
    with pytest.raises(FeedbackError, match="calibration frame"):
        calibrate_artefact(np.ones((64, 64)), 1.0, (32, 32))


def test_a_tip_found_another_way_than_the_calibration_takes_the_void_ends_offset():
    """Calibrated where the needle showed no bloom ("shaft end"), a frame that shows one (deeper
    in) still gets this needle's offset: its void's end less the end offset measured then."""
    f = F.make_frame(
        np.random.default_rng(7), bloom_radius_mm=3.0, bubbles=0, tracks=0, snr=14.0,
        depth_mm=30.0, **NEEDLE,
    )  # fmt: skip
    assert find_needle(f.pixels, f.spacing_mm, f.hint).tip_source == "bloom"
    tips = []
    for end_along in (0.0, 1.0):
        cal = ArtefactCalibration(tip_source="shaft end", end_along_mm=end_along, end_across_mm=0.0)
        got = find_needle(f.pixels, f.spacing_mm, f.hint, artefact=cal)
        assert got.found and got.tip_source == "bloom" and got.calibrated
        tips.append(got.segment.tip_px * f.spacing_mm)
    needle = f.hint[0] * f.spacing_mm - f.hint[1] * f.spacing_mm
    needle = needle / np.linalg.norm(needle)
    shift = tips[0] - tips[1]  # 1 mm more offset: 1 mm further back along the needle
    assert float(shift @ needle) == pytest.approx(1.0, abs=0.05)
    assert abs(float(shift[0] * needle[1] - shift[1] * needle[0])) < 0.05


def test_the_running_count_is_the_running_median_above_a_threshold_exactly():
    """``_hint_lines`` thresholds the darkness's running median by counting the samples above
    the threshold (w − w//2 of w): the same lines, sample for sample, as the median itself
    (each window sorted; scipy's median filter for an odd window), for odd and even windows,
    ties at the threshold, a threshold below the zero padding, float64 and float32 ones."""
    from scipy import ndimage

    from sunram_lab.feedback.needle_finder import _running_count_at_least

    rng = np.random.default_rng(11)
    for w in (1, 2, 3, 4, 5, 6, 7):
        v = np.round(rng.random((3, 4, 40)), 1).astype(np.float32)  # ties at 0.1 steps
        padded = np.pad(v, [(0, 0), (0, 0), (w // 2, w - 1 - w // 2)])
        median = np.sort(np.lib.stride_tricks.sliding_window_view(padded, w, axis=-1))[
            ..., w // 2
        ]
        if w % 2:
            want = ndimage.median_filter(v, size=(1, 1, w), mode="constant")
            assert np.array_equal(median, want), w
        for thr in (0.5, np.float64(0.3), -0.1, np.float32(0.7)):
            pad = int(bool((np.zeros(1, np.float32) > thr)[0]))
            got = _running_count_at_least(v > thr, w, w - w // 2, pad)
            assert np.array_equal(got, median > thr), (w, thr)


def test_a_calibration_that_finds_a_tip_far_from_the_held_needle_is_refused():
    f = F.make_frame(
        np.random.default_rng(99), bloom_radius_mm=3.0, bubbles=0, tracks=0, snr=14.0,
        depth_mm=30.0, **NEEDLE,
    )  # fmt: skip
    assert calibrate_artefact(f.pixels, f.spacing_mm, f.tip_px, f.hint).along_mm < 2.0
    away = f.tip_px + np.array([6.0, 0.0]) / f.spacing_mm  # "held" 6 mm from the needle's tip
    with pytest.raises(FeedbackError, match="max_artefact_offset_mm"):
        calibrate_artefact(f.pixels, f.spacing_mm, away, f.hint)


# ------------------------------------------------------------------------ a dark lesion


#: the lab's needle at sin θ ≈ 0.47 to B0 (``world.artefacts.b0_scaled``): the void at the
#: needle's own Ø 2.1 mm, the bloom 1.4 mm, about as dark in a 1 mm pixel as a 0.7 lesion
SMALL_BLOOM = NeedleArtefact(void_radius_mm=1.05, bloom_radius_mm=1.4)


def _dark_lesion_errors(ahead_mm, seed=7, count=14):
    """Tip errors (mm, PCS) of ``find_needle`` on twin frames of a small-bloom needle with a dark
    lesion (0.7, radius 3.5-6 mm, its centre ~1 mm off the needle's line) whose surface is
    ``ahead_mm`` beyond the tip (negative: the tip inside it): (without the lesion's disc, with
    it, the same frame with no lesion at all)."""
    rng = np.random.default_rng(seed)
    out = []
    no_lesions = SCENE.replace(lesions=Lesions(np.zeros((0, 3)), [], []))
    while len(out) < count:
        tip = np.array([0.0, 105.0, 40.0]) + rng.uniform([-25, -20, -15], [25, 10, 15])
        d = np.array([0.0, 1.0, 0.0]) + rng.normal(0, 0.25, 3)
        d /= np.linalg.norm(d)
        r = rng.uniform(3.5, 6.0)
        c = tip + d * (r + ahead_mm) + rng.normal(0, 1.0, 3)
        plane = plane_through_needle(frames.apply(PCS_FROM_RBF, tip),
                                     frames.apply_direction(PCS_FROM_RBF, d))  # fmt: skip
        settings = RealtimeSettings(snr=14.0, artefact=SMALL_BLOOM)
        needle = Needle.straight(tip, d)
        scene = SCENE.replace(lesions=Lesions(np.array([c]), [r], [0.7]))
        f = render_frame(scene, plane, RBF_FROM_PCS, needle, rng, settings)
        if not f.truth.needle_in_tissue or np.linalg.norm(tip - f.truth.entry_rbf_mm) < 10:
            continue
        bare = render_frame(no_lesions, plane, RBF_FROM_PCS, needle, rng, settings)
        hint = (f.truth.tip_px + rng.normal(0, 2, 2), f.truth.entry_px + rng.normal(0, 2, 2))
        rc, off = plane.pixel_from_pcs(frames.apply(PCS_FROM_RBF, c))
        disc = (rc, float(np.sqrt(max(r * r - off * off, 0.01))), 0.7)
        sp = plane.pixel_spacing_mm

        def err(found, plane=plane, tip=tip):
            if not found.found:
                return np.inf
            return float(np.linalg.norm(found.segment.to_pcs(plane)[0]
                                        - frames.apply(PCS_FROM_RBF, tip)))  # fmt: skip

        out.append((err(find_needle(f.pixels, sp, hint)),
                    err(find_needle(f.pixels, sp, hint, dark_disc=disc)),
                    err(find_needle(bare.pixels, sp, hint))))  # fmt: skip
    return np.array(out).T


def test_a_dark_lesion_ahead_of_a_small_bloom_is_not_taken_for_it():
    """The lesion's disc, flattened, leaves the tip where it is without the lesion; without it
    the lesion is the "bloom" and the tip lands at its far side (measured: medians 6.9 mm
    without the disc, 1.6 mm with it, 1.55 mm with no lesion: the uncalibrated finder's own
    offset for this artefact)."""
    without, with_disc, bare = _dark_lesion_errors(ahead_mm=2.0)
    assert np.median(without) > 4.0
    assert np.median(with_disc) < np.median(bare) + 0.3
    assert np.mean(with_disc < np.median(bare) + 1.0) >= 0.85


def test_a_tip_inside_a_dark_lesion_is_found_as_without_it():
    without, with_disc, bare = _dark_lesion_errors(ahead_mm=-4.0, seed=8)
    assert np.median(with_disc) < np.median(bare) + 0.3
    assert np.mean(with_disc < np.median(bare) + 1.5) >= 0.85


def test_flattening_brings_a_dark_disc_to_the_tissue_and_leaves_the_rest():
    rng = np.random.default_rng(3)
    img = np.ones((80, 80), np.float32) + rng.normal(0, 0.03, (80, 80)).astype(np.float32)
    rr, cc = np.mgrid[:80, :80]
    d = np.hypot(rr - 40.0, cc - 40.0)
    dark = np.where(d <= 5.0, 0.7 * img, img)
    dark[39:42, 10:41] *= 0.1  # a 14 G needle's void (3 px of 1 mm) into it, to its centre
    out = flatten_dark_disc(dark, np.array([1.0, 1.0]), (np.array([40.0, 40.0]), 5.0, 0.7))
    disc = d <= 4.0
    void = (rr[disc] >= 39) & (rr[disc] < 42) & (cc[disc] < 41)
    np.testing.assert_allclose(out[disc], img[disc] * np.where(void, 0.1, 1.0), rtol=1e-5)
    np.testing.assert_array_equal(out[d > 7.0], dark[d > 7.0])
    assert out.dtype == dark.dtype
    for faint in (0.9, 1.25):  # not darker than 0.9 (or bright): the frame as it is
        same = flatten_dark_disc(dark, np.array([1.0, 1.0]), (np.array([40.0, 40.0]), 5.0, faint))
        assert same is dark
    c = np.array([40.0, 40.0])
    for bad in ((np.array([40.0]), 5.0, 0.7), (c, 5.0), (c, np.nan, 0.7), (c, 5.0, 0.0)):
        with pytest.raises(FeedbackError, match="dark_disc"):
            flatten_dark_disc(dark, np.array([1.0, 1.0]), bad)
