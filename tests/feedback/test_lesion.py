"""The lesion in the twin's live frames (issue 19.3): found in one slice, filtered over slices.

Frames are rendered by ``world.realtime.render_frame`` through planes cut through the lesions of
``world.scene.default_scene()`` (Ø10 mm at 1.25 of the PVC, Ø8 mm at 0.7, Ø14 mm at 1.12) at
offsets ``h`` across the plane, and the found in-plane centre is compared with the true
centre's projection into the plane. Measured here (seeded; 20 frames per row, the expected
position 2 mm SD off the truth, needle-free frames; in-plane centre error median / max, mm):

=======================  ============  ============  ============
lesion                   SNR 6         SNR 10        SNR 20
=======================  ============  ============  ============
Ø10 mm, 1.25 (target)    0.45 / 0.7    0.21 / 0.56   0.11 / 0.26
Ø8 mm, 0.70              0.35 / 0.74   0.30 / 0.54   0.10 / 0.29
Ø14 mm, 1.12             found in 1/3  0.37 / 1.2    0.24 / 0.6
=======================  ============  ============  ============

(at SNR 6 the Ø14 mm lesion's 12 % contrast is 0.7 σ per pixel: it is mostly reported
``not_found``, never placed wrong). With the needle's tip 0-2 mm from the Ø10 mm lesion's
centre (its Ø6 mm bloom over the disc's middle, the shaft's void across it), 10 frames per
SNR, found / median / max error:

===============================  ===================  ===================  ===================
                                 SNR 6                SNR 10               SNR 20
===============================  ===================  ===================  ===================
``needle_px`` given              7/10, 0.43 / 0.76    9/10, 0.24 / 0.59    10/10, 0.14 / 0.45
no ``needle_px``                 6/10, 1.25 / 7.1     10/10, 0.51 / 2.0    10/10, 0.22 / 1.4
===============================  ===================  ===================  ===================

so the loop passes the needle it segmented in the same frame (or its hint); the Ø8 mm
lesion with the tip at its centre is hidden by the bloom (``occluded`` / ``not_found``): an
honest None, not a guess.
"""

import dataclasses

import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.errors import FeedbackError
from sunram_lab.feedback import plane_through_needle
from sunram_lab.feedback.lesion import (
    REASONS,
    LesionSettings,
    LesionSighting,
    LesionSpec,
    LesionTracker,
    LesionTrackerSettings,
    LesionWatch,
    aim_target,
    find_lesion,
    search_lesion,
)
from sunram_lab.world.realtime import Needle, RealtimeSettings, render_frame
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import Blob, Lesions, default_scene

PCS_FROM_RBF = nominal_pcs_from_rbf()
RBF_FROM_PCS = frames.invert(PCS_FROM_RBF)
SCENE = default_scene()
TARGET = 0  # the thesis target's lesion, Ø10 mm, 1.25 × the PVC
#: error bounds of the found in-plane centre, mm
MEDIAN_ERROR_MM = {6.0: 0.6, 10.0: 0.4, 20.0: 0.25}
MAX_ERROR_MM = 1.0
#: how far the needle's void over the lesion may move the found centre, mm
NEEDLE_SHIFT_MM = 0.8


def _polarity(i):
    return "bright" if SCENE.lesions.signals[i] > 1 else "dark"


def _plane(centre_rbf, d_rbf, h_mm=0.0, prefer="sagittal"):
    """A slice through a needle along ``d_rbf`` past ``centre_rbf``, moved ``h_mm`` along its
    normal: it cuts the lesion at ``h_mm`` from its centre."""
    d = np.asarray(d_rbf, float) / np.linalg.norm(d_rbf)
    plane = plane_through_needle(
        frames.apply(PCS_FROM_RBF, centre_rbf), frames.apply_direction(PCS_FROM_RBF, d),
        prefer=prefer,
    )  # fmt: skip
    return dataclasses.replace(plane, centre_pcs_mm=plane.centre_pcs_mm + h_mm * plane.normal)


def _truth(plane, centre_rbf):
    """The lesion centre's projection into the plane (PCS) and its distance from it."""
    rc, off = plane.pixel_from_pcs(frames.apply(PCS_FROM_RBF, centre_rbf))
    return plane.pcs_from_pixel(rc), float(off)


def _render(plane, rng, snr, scene=SCENE, needle=None):
    return render_frame(
        scene, plane, RBF_FROM_PCS, needle, rng, RealtimeSettings(snr=snr),
        with_truth=needle is not None,
    )  # fmt: skip


def _random_direction(rng):
    d = np.array([0.0, 1.0, 0.0]) + rng.normal(0, 0.25, 3)
    return d / np.linalg.norm(d)


# -- the lesion in one slice ------------------------------------------------------------------


@pytest.mark.parametrize("snr", [6.0, 10.0, 20.0])
def test_in_plane_centre_at_offsets_and_snrs(snr):
    rng = np.random.default_rng(int(snr) + 100)
    c = SCENE.lesions.centres_rbf_mm[TARGET]
    r = float(SCENE.lesions.radii_mm[TARGET])
    errors, offsets = [], []
    for k in range(12):
        h = r * (-0.5 + k / 11)  # offsets across the slice from -r/2 to +r/2
        plane = _plane(c, _random_direction(rng), h, prefer=("sagittal", "axial")[k % 2])
        f = _render(plane, rng, snr)
        truth, off = _truth(plane, c)
        expected = frames.apply(PCS_FROM_RBF, c) + rng.normal(0, 2.0, 3)
        s = find_lesion(f.pixels, f.plane, expected, r, polarity="bright")
        assert s is not None, f"SNR {snr}, h = {h:.1f} mm"
        errors.append(np.linalg.norm(s.centre_pcs_mm - truth))
        offsets.append((abs(off), s.offset_mm, s.offset_sd_mm))
        assert abs(s.radius_mm - np.sqrt(r * r - off * off)) < 1.0  # the disc's radius
        assert s.contrast == pytest.approx(0.25, abs=0.12)
    assert np.median(errors) < MEDIAN_ERROR_MM[snr], errors
    assert max(errors) < MAX_ERROR_MM, errors
    # |h| from the disc's radius: right within 3 of its SDs (+ 0.5 mm) where the cut is off-centre
    for true_h, h, h_sd in offsets:
        if true_h > 1.5:
            assert abs(h - true_h) < 3 * h_sd + 0.5


@pytest.mark.parametrize("lesion", [1, 2])
def test_the_other_lesions_darker_and_fainter(lesion):
    rng = np.random.default_rng(200 + lesion)
    c, r = SCENE.lesions.centres_rbf_mm[lesion], float(SCENE.lesions.radii_mm[lesion])
    errors = []
    for k in range(8):
        plane = _plane(c, _random_direction(rng), r * (-0.4 + 0.8 * k / 7))
        f = _render(plane, rng, 10.0)
        s = find_lesion(f.pixels, f.plane, frames.apply(PCS_FROM_RBF, c), r,
                        polarity=_polarity(lesion))  # fmt: skip
        assert s is not None
        assert np.sign(s.contrast) == np.sign(SCENE.lesions.signals[lesion] - 1)
        errors.append(np.linalg.norm(s.centre_pcs_mm - _truth(plane, c)[0]))
    assert np.median(errors) < 0.6 and max(errors) < 1.5, errors


def test_none_when_the_slice_misses_the_lesion():
    rng = np.random.default_rng(3)
    c = SCENE.lesions.centres_rbf_mm[TARGET]
    r = float(SCENE.lesions.radii_mm[TARGET])
    reasons = []
    for k in range(12):
        h = (r + 1.0 + k) * (1 if k % 2 else -1)  # the slice passes 6-17 mm from the centre
        for snr in (6.0, 20.0):
            plane = _plane(c, _random_direction(rng), h)
            f = _render(plane, rng, snr)
            res = search_lesion(f.pixels, f.plane, frames.apply(PCS_FROM_RBF, c), r)
            assert res.sighting is None, (h, snr, res.detail)
            assert res.reason in REASONS and res.detail
            assert abs(abs(res.expected_offset_mm) - abs(h)) < 1e-6
            reasons.append(res.reason)
    assert "not_found" in reasons


def test_none_when_the_slice_grazes_the_lesion():
    rng = np.random.default_rng(4)
    c = SCENE.lesions.centres_rbf_mm[TARGET]
    plane = _plane(c, [0, 1, 0.2], 4.8)  # a disc of radius 1.4 mm of a 5 mm lesion
    res = search_lesion(_render(plane, rng, 20.0).pixels, plane, frames.apply(PCS_FROM_RBF, c), 5.0)
    assert res.sighting is None and res.reason in ("too_small", "not_found")


def test_none_outside_the_frame_and_outside_tissue():
    rng = np.random.default_rng(5)
    c = SCENE.lesions.centres_rbf_mm[TARGET]
    plane = _plane(c, [0, 1, 0.2])
    f = _render(plane, rng, 10.0)
    far = plane.pcs_from_pixel([128.0, 600.0])
    assert search_lesion(f.pixels, plane, far, 5.0).reason == "outside_frame"
    air = plane.pcs_from_pixel([128.0, 250.0])  # beyond the breast, in air
    assert search_lesion(f.pixels, plane, air, 5.0).reason == "no_tissue"


def test_a_lesion_moved_2_mm_is_found_moved_2_mm_in_plane():
    rng = np.random.default_rng(6)
    les = SCENE.lesions
    c = les.centres_rbf_mm[TARGET]
    r = float(les.radii_mm[TARGET])
    plane = _plane(c, [0.1, 1.0, 0.15])
    # a shift of 2 mm in the plane (along read and phase), through the calibration into RBF
    for axis in (plane.read, plane.phase, (plane.read + plane.phase) / np.sqrt(2)):
        shift = 2.0 * frames.apply_direction(RBF_FROM_PCS, axis)
        moved = les.centres_rbf_mm.copy()
        moved[TARGET] = c + shift
        scene = SCENE.replace(lesions=Lesions(moved, les.radii_mm, les.signals))
        found = []
        for _ in range(4):
            for sc in (SCENE, scene):
                f = _render(plane, rng, 20.0, scene=sc)
                e = frames.apply(PCS_FROM_RBF, c)
                s = find_lesion(f.pixels, plane, e, r, polarity="bright")
                found.append(s.centre_pcs_mm)
        found = np.array(found)
        moved_by = np.mean(found[1::2], axis=0) - np.mean(found[0::2], axis=0)
        assert np.linalg.norm(moved_by - 2.0 * axis) < 0.3, moved_by
        assert abs(moved_by @ plane.normal) < 1e-9  # nothing measured across the slice


def test_the_needle_void_over_the_lesion_moves_the_centre_little():
    """The tip at the lesion's centre: the shaft's void crosses the disc and the bloom covers its
    middle. With the needle's segment given (the loop has the segmented needle of the same
    frame) the centre moves by less than NEEDLE_SHIFT_MM from the needle-free frame's."""
    rng = np.random.default_rng(7)
    c = SCENE.lesions.centres_rbf_mm[TARGET]
    r = float(SCENE.lesions.radii_mm[TARGET])
    shifts, found = [], 0
    for k in range(10):
        d = _random_direction(rng)
        # the tip 0-2 mm from the centre, the needle in the slice
        tip = c + rng.uniform(-2.0, 2.0) * d
        plane = _plane(tip, d, 0.0, prefer=("sagittal", "axial")[k % 2])
        needle = Needle.straight(tip, d)
        f = _render(plane, rng, 20.0, needle=needle)
        clean = _render(plane, rng, 20.0)
        expected = frames.apply(PCS_FROM_RBF, c) + rng.normal(0, 1.0, 3)
        hint = (f.truth.tip_px, f.truth.entry_px)
        s = find_lesion(f.pixels, plane, expected, r, polarity="bright", needle_px=hint)
        s0 = find_lesion(clean.pixels, plane, expected, r, polarity="bright")
        assert s0 is not None
        if s is None:
            continue
        found += 1
        shifts.append(np.linalg.norm(s.centre_pcs_mm - s0.centre_pcs_mm))
        assert s.visible < 0.95  # the void did cover part of it
    assert found >= 7
    assert max(shifts) < NEEDLE_SHIFT_MM, shifts


def test_a_bubble_beside_the_lesion_is_not_taken_for_it():
    rng = np.random.default_rng(8)
    c = SCENE.lesions.centres_rbf_mm[TARGET]
    r = float(SCENE.lesions.radii_mm[TARGET])
    plane = _plane(c, [0.0, 1.0, 0.2])
    read_rbf = frames.apply_direction(RBF_FROM_PCS, plane.read)
    phase_rbf = frames.apply_direction(RBF_FROM_PCS, plane.phase)
    errors = []
    for k, (where, size) in enumerate([(6.5, 2.0), (7.0, 1.5), (-6.5, 2.0), (5.5, 1.0)]):
        axis = read_rbf if k % 2 else phase_rbf
        bubble = Blob(tuple(c + where * axis), (size,) * 3, 0.0)  # air in the phantom
        scene = SCENE.replace(debris=(bubble,))
        for snr in (6.0, 20.0):
            f = _render(plane, rng, snr, scene=scene)
            expected = frames.apply(PCS_FROM_RBF, c) + rng.normal(0, 1.5, 3)
            s = find_lesion(f.pixels, plane, expected, r)  # polarity "either": the bubble is dark
            assert s is not None and s.contrast > 0
            errors.append(np.linalg.norm(s.centre_pcs_mm - _truth(plane, c)[0]))
    assert max(errors) < MAX_ERROR_MM, errors


def test_sighting_measurement_selects_the_plane():
    rng = np.random.default_rng(9)
    c = SCENE.lesions.centres_rbf_mm[TARGET]
    plane = _plane(c, [0.0, 1.0, 0.3], 1.5)
    s = find_lesion(_render(plane, rng, 20.0).pixels, plane, frames.apply(PCS_FROM_RBF, c), 5.0)
    z, H, R = s.measurement(RBF_FROM_PCS)
    assert H.shape == (2, 3) and R.shape == (2, 2) and z.shape == (2,)
    np.testing.assert_allclose(H @ H.T, np.eye(2), atol=1e-12)
    n_rbf = frames.apply_direction(RBF_FROM_PCS, plane.normal)
    np.testing.assert_allclose(H @ n_rbf, 0.0, atol=1e-12)
    assert np.linalg.norm(z - H @ c) < 0.5  # the true centre's in-plane coordinates
    assert np.all(np.linalg.eigvalsh(R) > 0) and np.all(s.sd_mm < 0.5)


# -- rejected inputs --------------------------------------------------------------------------


def test_rejected_inputs():
    plane = _plane(SCENE.lesions.centres_rbf_mm[0], [0, 1, 0])
    img = np.ones(plane.shape, np.float32)
    e = plane.centre_pcs_mm
    with pytest.raises(FeedbackError, match="2D slice"):
        find_lesion(img[None], plane, e, 5.0)
    with pytest.raises(FeedbackError, match="differs from the plane"):
        find_lesion(img[:100], plane, e, 5.0)
    with pytest.raises(FeedbackError, match="radius_mm"):
        find_lesion(img, plane, e, -1.0)
    with pytest.raises(FeedbackError, match="polarity"):
        find_lesion(img, plane, e, 5.0, polarity="up")
    with pytest.raises(FeedbackError, match="expected_pcs_mm"):
        find_lesion(img, plane, [1.0, 2.0], 5.0)
    with pytest.raises(FeedbackError, match="needle_px"):
        find_lesion(img, plane, e, 5.0, needle_px=([1.0, 2.0], None))
    with pytest.raises(FeedbackError, match="search_radius_mm"):
        LesionSettings(search_radius_mm=0)
    with pytest.raises(FeedbackError, match="min_visible.*fraction"):
        LesionSettings(min_visible=1.5)
    with pytest.raises(FeedbackError, match="prior_sd_mm"):
        LesionTrackerSettings(prior_sd_mm=0)
    with pytest.raises(FeedbackError, match="gate_probability"):
        LesionTrackerSettings(gate_probability=2.0)
    with pytest.raises(FeedbackError, match="planned_target_rbf_mm"):
        LesionTracker([1.0, 2.0])
    with pytest.raises(FeedbackError, match="LesionSighting"):
        LesionTracker([0.0, 0.0, 0.0]).update("x", RBF_FROM_PCS)


def test_a_uniform_frame_has_no_lesion():
    plane = _plane(SCENE.lesions.centres_rbf_mm[0], [0, 1, 0])
    rng = np.random.default_rng(10)
    img = np.hypot(1.0 + rng.normal(0, 0.1, plane.shape), rng.normal(0, 0.1, plane.shape))
    res = search_lesion(img, plane, plane.centre_pcs_mm, 5.0)
    assert res.sighting is None and res.reason == "not_found"


# -- the tracker ------------------------------------------------------------------------------


def _sightings(scene, centre_plan, rng, n, prefer, snr=10.0):
    """``n`` sightings of the target lesion of ``scene`` in slices through the planned line."""
    r = float(scene.lesions.radii_mm[TARGET])
    out = []
    for _ in range(n):
        plane = _plane(centre_plan, [0.05, 1.0, 0.1], rng.normal(0, 0.5), prefer=prefer)
        f = _render(plane, rng, snr, scene=scene)
        s = find_lesion(f.pixels, plane, frames.apply(PCS_FROM_RBF, centre_plan), r,
                        polarity="bright")  # fmt: skip
        assert s is not None
        out.append(s)
    return out


def _moved_scene(shift_rbf):
    les = SCENE.lesions
    moved = les.centres_rbf_mm.copy()
    moved[TARGET] = moved[TARGET] + shift_rbf
    return SCENE.replace(lesions=Lesions(moved, les.radii_mm, les.signals))


SHIFT_RBF = np.array([1.6, 0.8, -1.2])  # 2.15 mm


def test_tracker_converges_from_two_perpendicular_slices():
    rng = np.random.default_rng(11)
    plan = SCENE.lesions.centres_rbf_mm[TARGET]
    scene = _moved_scene(SHIFT_RBF)
    tracker = LesionTracker(plan)
    for sag, ax in zip(*(_sightings(scene, plan, rng, 4, p) for p in ("sagittal", "axial")),
                       strict=True):  # fmt: skip
        for s in (sag, ax):
            _, _, action = tracker.track(s, RBF_FROM_PCS, advance_mm=0.0)
            assert action == "accepted"
    truth = plan + SHIFT_RBF
    assert np.linalg.norm(tracker.estimate - truth) < 0.5
    assert tracker.displacement_mm == pytest.approx(np.linalg.norm(SHIFT_RBF), abs=0.5)
    assert np.all(np.linalg.eigvalsh(tracker.P) < 0.2)
    assert tracker.sightings == 8
    tracker.history.to_array()
    assert tracker.history.x.shape == (16, 3)  # a predict and an update per sighting


def test_one_slice_orientation_leaves_the_across_variance():
    rng = np.random.default_rng(12)
    plan = SCENE.lesions.centres_rbf_mm[TARGET]
    scene = _moved_scene(SHIFT_RBF)
    settings = LesionTrackerSettings(drift_variance_mm2=0.0)
    tracker = LesionTracker(plan, settings)
    sightings = _sightings(scene, plan, rng, 6, "sagittal")
    normal = frames.apply_direction(RBF_FROM_PCS, sightings[0].plane.normal)
    before = tracker.variance_along(normal)
    for s in sightings:
        tracker.track(s, RBF_FROM_PCS)
    # across the slice: the prior's variance, and the prior's mean, untouched
    assert tracker.variance_along(normal) == pytest.approx(before, rel=1e-3)
    assert abs((tracker.estimate - plan) @ normal) < 0.05
    # in the slice: the shift measured
    for axis in (sightings[0].plane.read, sightings[0].plane.phase):
        a = frames.apply_direction(RBF_FROM_PCS, axis)
        assert tracker.variance_along(a) < 0.1 * before
        assert abs((tracker.estimate - plan - SHIFT_RBF) @ a) < 0.4


def test_the_gate_rejects_an_outlier_and_reacquires_a_real_jump():
    rng = np.random.default_rng(13)
    plan = SCENE.lesions.centres_rbf_mm[TARGET]
    tracker = LesionTracker(plan, LesionTrackerSettings(prior_sd_mm=1.0))
    for s in _sightings(SCENE, plan, rng, 3, "sagittal", snr=20.0):
        assert tracker.track(s, RBF_FROM_PCS)[2] == "accepted"
    settled = tracker.estimate
    # one sighting 6 mm off in-plane (a mis-detection): rejected, the estimate kept
    far = _sightings(_moved_scene(6.0 * frames.apply_direction(RBF_FROM_PCS, [0, 0, 1.0])),
                     plan, rng, 3, "sagittal", snr=20.0)  # fmt: skip
    assert tracker.track(far[0], RBF_FROM_PCS)[2] == "rejected"
    np.testing.assert_allclose(tracker.estimate, settled)
    # ... and the next sighting near the plan is accepted again
    near = _sightings(SCENE, plan, rng, 1, "sagittal", snr=20.0)[0]
    assert tracker.track(near, RBF_FROM_PCS)[2] == "accepted"
    # three in a row that agree with one another: the lesion did move, the filter re-opens
    actions = [tracker.track(s, RBF_FROM_PCS)[2] for s in far]
    assert actions == ["rejected", "rejected", "reacquired"]
    assert tracker.updates[-1].used and tracker.displacement_mm > 3.0


def test_the_advance_grows_the_variance():
    t = LesionTracker([0.0, 0.0, 0.0], LesionTrackerSettings(prior_sd_mm=1.0))
    t.predict(advance_mm=10.0)
    assert t.P[0, 0] == pytest.approx(1.0 + 0.01 + 1.0)
    assert t.track(None, RBF_FROM_PCS)[2] == "no sighting"


def test_the_evidence_is_what_the_sightings_left_not_the_prediction_since():
    plan = SCENE.lesions.centres_rbf_mm[TARGET]
    tracker = LesionTracker(plan)
    np.testing.assert_allclose(tracker.evidence_P, tracker.prior_covariance)  # none yet
    rng = np.random.default_rng(15)
    for p in ("sagittal", "axial"):
        for s in _sightings(_moved_scene(SHIFT_RBF), plan, rng, 2, p):
            tracker.track(s, RBF_FROM_PCS)
    seen = tracker.P.copy()
    tracker.predict(advance_mm=30.0)  # the needle advances, the lesion unseen
    assert np.all(np.diag(tracker.P) > np.diag(seen) + 2.9)
    np.testing.assert_allclose(tracker.evidence_P, seen)  # what the sightings established


@dataclasses.dataclass(frozen=True)
class _Setup:
    target_tip: np.ndarray


def test_a_move_seen_stays_a_move_while_the_needle_advances_unseen():
    plan = SCENE.lesions.centres_rbf_mm[TARGET]
    watch = LesionWatch(LesionSpec(float(SCENE.lesions.radii_mm[TARGET])), plan, RBF_FROM_PCS)
    setup = _Setup(plan.copy())
    rng = np.random.default_rng(16)
    for p in ("sagittal", "axial"):
        for s in _sightings(_moved_scene(SHIFT_RBF), plan, rng, 2, p):
            watch.tracker.track(s, RBF_FROM_PCS)
    moved, _ = watch.aimed(setup)
    assert np.linalg.norm(moved.target_tip - (plan + SHIFT_RBF)) < 0.5  # the 2.15 mm seen
    for _ in range(3):  # 30 mm more of advance with the lesion hidden (the needle's artefact)
        watch.tracker.predict(advance_mm=10.0)
    shift = watch.tracker.displacement_rbf_mm
    assert shift @ np.linalg.solve(watch.tracker.P, shift) < 11.34  # no longer "significant"
    still_moved, cov = watch.aimed(setup)  # ... under the grown P; the aim stays at the lesion
    np.testing.assert_allclose(still_moved.target_tip, moved.target_tip)
    np.testing.assert_allclose(cov, watch.tracker.P)


def test_aim_target():
    plan = SCENE.lesions.centres_rbf_mm[TARGET]
    setup_tip = plan + [0.1, -0.2, 0.05]  # the planned needle's tip (FK of q_target)
    tracker = LesionTracker(plan)
    target, cov = aim_target(setup_tip, tracker)
    np.testing.assert_allclose(target, setup_tip)  # nothing seen: the plan
    assert not cov.any()
    np.testing.assert_allclose(aim_target(setup_tip, None)[0], setup_tip)
    rng = np.random.default_rng(14)
    scene = _moved_scene(SHIFT_RBF)
    for p in ("sagittal", "axial"):
        for s in _sightings(scene, plan, rng, 2, p):
            tracker.track(s, RBF_FROM_PCS)
    target, cov = aim_target(setup_tip, tracker)
    assert np.linalg.norm(target - (setup_tip + SHIFT_RBF)) < 0.5
    np.testing.assert_allclose(cov, tracker.P)
    clipped, _ = aim_target(setup_tip, tracker, max_shift_mm=1.0)
    assert np.linalg.norm(clipped - setup_tip) == pytest.approx(1.0)


def test_sighting_is_a_frozen_record():
    assert dataclasses.is_dataclass(LesionSighting)


def test_a_pushed_lesion_is_followed_through_an_insertion():
    """The twin's own tissue (``world.tissue.Tissue``: 1 mm push per 10 mm of advance within
    15 mm, a 2 mm lateral shift) and air (``world.artefacts``: bubbles on the path): the needle
    advances on the planned line from 10 mm past the skin in 5 mm stages towards the lesion's
    rest centre; each stage's
    slice through the needle and its cross slice are searched, the tracker follows."""
    from sunram_lab.world.artefacts import Air, draw_bubbles
    from sunram_lab.world.realtime import tissue_entry_rbf
    from sunram_lab.world.tissue import Tissue

    rng = np.random.default_rng(15)
    plan = SCENE.lesions.centres_rbf_mm[TARGET]
    r = float(SCENE.lesions.radii_mm[TARGET])
    d = np.array([0.05, 1.0, 0.15]) / np.linalg.norm([0.05, 1.0, 0.15])
    entry = tissue_entry_rbf(SCENE, Needle.straight(plan, d))  # the skin, on the planned line
    length = float(np.linalg.norm(plan - entry))
    bubbles = draw_bubbles(rng, SCENE, 4, path_rbf=(entry, plan))
    tissue = Tissue(push_mm_per_10mm=1.0, lateral_shift_mm=2.0, bubbles=bubbles, seed=3)
    air = Air(bubbles=bubbles)
    tracker = LesionTracker(plan)
    last_depth, errors = 0.0, []
    for depth in np.arange(10.0, length + 0.1, 5.0):
        tip = entry + depth * d
        needle = Needle.straight(tip, d)
        true_centre = tissue.lesion_centres(SCENE, needle)[TARGET]
        scene = tissue.scene_with_lesions(SCENE, tissue.lesion_centres(SCENE, needle))
        plane = _plane(tip, d)
        cross = dataclasses.replace(plane, phase=-plane.normal, normal=plane.phase)
        for i, p in enumerate((plane, cross)):
            f = render_frame(scene, p, RBF_FROM_PCS, needle, rng, RealtimeSettings(snr=10.0),
                             air=air)  # fmt: skip
            expected = frames.apply(PCS_FROM_RBF, tracker.estimate)
            assert f.truth.needle_in_tissue, depth
            s = find_lesion(f.pixels, p, expected, r, polarity="bright",
                            needle_px=(f.truth.tip_px, f.truth.entry_px))  # fmt: skip
            tracker.track(s, RBF_FROM_PCS, advance_mm=depth - last_depth if i == 0 else 0.0)
        last_depth = depth
        errors.append(np.linalg.norm(tracker.estimate - true_centre))
    moved = np.linalg.norm(true_centre - plan)
    assert moved > 1.5  # the lesion did move (1.8 mm)
    assert tracker.sightings >= 6, [u.action for u in tracker.updates]
    assert errors[-1] < 0.7, errors  # where it is now, not where it was planned
    assert abs(tracker.displacement_mm - moved) < 0.7


def test_the_watch_gives_the_finder_a_dark_lesions_disc_only():
    """``LesionWatch.dark_disc``: the disc a dark lesion cuts in the slice, at the tracker's
    estimate, with the chord's radius and the signal its sightings measured; none before a
    sighting, for a bright lesion or for a slice that misses it."""
    dark = 1  # the phantom's Ø8 mm lesion, 0.7 × the PVC
    centre, r = SCENE.lesions.centres_rbf_mm[dark], float(SCENE.lesions.radii_mm[dark])
    watch = LesionWatch(LesionSpec(r, polarity="dark"), centre, RBF_FROM_PCS)
    plane = _plane(centre, [0.0, 1.0, 0.0])
    assert watch.dark_disc(plane) is None  # nothing seen of it yet
    rng = np.random.default_rng(5)
    seen = [watch.see(_render(plane, rng, 20.0), None, None, 0.0) for _ in range(3)]
    assert all(s is not None for s in seen)
    for h in (0.0, 2.5):
        moved = _plane(centre, [0.0, 1.0, 0.0], h)
        rc, radius, signal = watch.dark_disc(moved)
        expected, off = moved.pixel_from_pcs(frames.apply(PCS_FROM_RBF, watch.tracker.estimate))
        np.testing.assert_allclose(rc, expected, atol=1e-9)
        assert radius == pytest.approx(np.sqrt(r * r - float(off) ** 2))
        assert signal == pytest.approx(1.0 + np.median([s.contrast for s in seen]))
        assert signal == pytest.approx(0.7, abs=0.05)
    assert watch.dark_disc(_plane(centre, [0.0, 1.0, 0.0], r + 1.5)) is None
    c0, r0 = SCENE.lesions.centres_rbf_mm[TARGET], float(SCENE.lesions.radii_mm[TARGET])
    bright = LesionWatch(LesionSpec(r0, polarity="bright"), c0, RBF_FROM_PCS)
    p0 = _plane(c0, [0.0, 1.0, 0.0])
    assert bright.see(_render(p0, rng, 20.0), None, None, 0.0) is not None
    assert bright.dark_disc(p0) is None
