"""Needle segmentation on the twin's real-time frames, measured against the physical needle."""

import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.errors import FeedbackError
from sunram_lab.feedback import NeedleSegment, plane_through_needle, scan_plane, segment_needle
from sunram_lab.robot import SUNRAM7, forward
from sunram_lab.world.realtime import Needle, RealtimeSettings, render_frame
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import default_scene

PCS_FROM_RBF = nominal_pcs_from_rbf()
RBF_FROM_PCS = frames.invert(PCS_FROM_RBF)
SCENE = default_scene()
III5_STEPS = [70, 7, 20, 52, -59]


def _frame(tip_rbf, d_rbf, rng, snr=None, needle=True, prefer="sagittal"):
    d_rbf = np.asarray(d_rbf, float) / np.linalg.norm(d_rbf)
    plane = plane_through_needle(
        frames.apply(PCS_FROM_RBF, tip_rbf),
        frames.apply_direction(PCS_FROM_RBF, d_rbf),
        prefer=prefer,
    )
    n = Needle.straight(tip_rbf, d_rbf) if needle else None
    return render_frame(SCENE, plane, RBF_FROM_PCS, n, rng, RealtimeSettings(snr=snr))


def _random_needles(rng, count):
    out = []
    while len(out) < count:
        tip = np.array([0.0, 105.0, 40.0]) + rng.uniform([-30, -25, -20], [30, 20, 20])
        d = np.array([0.0, 1.0, 0.0]) + rng.normal(0, 0.25, 3)
        out.append((tip, d / np.linalg.norm(d)))
    return out


def test_true_tip_within_2_mm_on_clean_frames():
    rng = np.random.default_rng(11)
    checked = 0
    for tip, d in _random_needles(rng, 40):
        f = _frame(tip, d, rng, snr=None)
        if not f.truth.needle_in_tissue or np.linalg.norm(tip - f.truth.entry_rbf_mm) < 10:
            continue
        seg = segment_needle(f.pixels, f.plane.pixel_spacing_mm)
        assert seg is not None
        tip_pcs, base_pcs = seg.to_pcs(f.plane)
        assert np.linalg.norm(tip_pcs - frames.apply(PCS_FROM_RBF, tip)) < 2.0
        entry_pcs = frames.apply(PCS_FROM_RBF, f.truth.entry_rbf_mm)
        assert np.linalg.norm(base_pcs - entry_pcs) < 2.5
        checked += 1
    assert checked >= 20


def test_noisy_frames_with_the_plan_as_hint():
    rng = np.random.default_rng(12)
    q = SUNRAM7.q_from_steps(III5_STEPS)
    plane = scan_plane(q, RBF_FROM_PCS)
    tip, d = forward(q)
    errors = []
    for _ in range(10):
        f = render_frame(SCENE, plane, RBF_FROM_PCS, Needle.straight(tip, d), rng)
        hint = (f.truth.tip_px + rng.normal(0, 3, 2), f.truth.entry_px + rng.normal(0, 3, 2))
        seg = segment_needle(f.pixels, plane.pixel_spacing_mm, hint=hint)
        errors.append(np.linalg.norm(seg.to_rbf(plane, RBF_FROM_PCS)[0] - tip))
        assert 0 < seg.confidence <= 1
    assert np.median(errors) < 1.5 and max(errors) < 3.0


def test_none_without_a_needle():
    rng = np.random.default_rng(13)
    for i, (tip, d) in enumerate(_random_needles(rng, 15)):
        for snr in (None, 10.0):
            f = _frame(tip, d, rng, snr=snr, needle=False, prefer=("sagittal", "axial")[i % 2])
            assert segment_needle(f.pixels, f.plane.pixel_spacing_mm) is None


def test_none_when_the_needle_is_outside_tissue():
    rng = np.random.default_rng(14)
    for x in (-20.0, 0.0, 20.0):
        tip = np.array([x, 40.0, 40.0])  # in front of the phantom's dome (y ≈ 50 mm)
        f = _frame(tip, [0.0, 1.0, 0.0], rng, snr=10.0)
        assert not f.truth.needle_in_tissue
        assert segment_needle(f.pixels, f.plane.pixel_spacing_mm) is None


def test_segment_maps_through_plane_and_calibration():
    plane = scan_plane(np.zeros(5), np.eye(4))
    seg = NeedleSegment(np.array([127.5, 127.5]), np.array([127.5, 100.0]), 0.9)
    tip, base = seg.to_rbf(plane, np.eye(4))
    np.testing.assert_allclose(tip, forward(np.zeros(5))[0], atol=1e-9)
    np.testing.assert_allclose(seg.direction_rbf(plane, np.eye(4)), [0, 1, 0], atol=1e-12)


@pytest.mark.parametrize("pixels", [np.zeros((4, 64, 64)), np.zeros(64), np.zeros((3, 3))])
def test_rejects_arrays_that_are_not_a_2d_slice(pixels):
    with pytest.raises(FeedbackError, match="pixels"):
        segment_needle(pixels, 1.0)


def test_rejects_non_finite_pixels():
    img = np.ones((32, 32))
    img[3, 3] = np.nan
    with pytest.raises(FeedbackError, match="finite"):
        segment_needle(img, 1.0)


@pytest.mark.parametrize("spacing", [0.0, -1.0, (1.0, 0.0), (1.0, np.inf), (1.0, 1.0, 1.0)])
def test_rejects_non_positive_spacing(spacing):
    with pytest.raises(FeedbackError, match="spacing_mm"):
        segment_needle(np.ones((32, 32)), spacing)


def test_rejects_a_malformed_hint():
    with pytest.raises(FeedbackError, match="hint"):
        segment_needle(np.ones((32, 32)), 1.0, hint=([1, 2, 3], [1, 2]))
