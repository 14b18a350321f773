"""Procrustes (eq. 11-16), the Umeyama similarity with its reflection guard, FRE and TRE."""

import numpy as np
import pytest
from calib_synth import random_pose

from sunram_lab import frames
from sunram_lab.calibration import registration as reg
from sunram_lab.errors import CalibrationError
from sunram_lab.robot.model import SUNRAM7

EXACT_MM = 1e-9
MARKERS = np.asarray(SUNRAM7.markers_rbf_mm)


def random_similarity(rng):
    return frames.make_transform(
        rng.uniform(0.8, 1.25) * random_pose(rng), rng.uniform(-200, 200, 3)
    )


# -- rejected inputs -----------------------------------------------------------------------


def test_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="differ in shape"):
        reg.procrustes(np.zeros((4, 3)), np.zeros((5, 3)))


def test_rejects_too_few_points():
    with pytest.raises(CalibrationError, match="at least 3"):
        reg.procrustes(np.eye(3)[:2], np.eye(3)[:2])


def test_rejects_collinear_points():
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(CalibrationError, match="collinear"):
        reg.procrustes(line, line)


def test_rejects_nan():
    bad = MARKERS.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        reg.procrustes(bad, MARKERS)


def test_register_needs_four_markers():
    with pytest.raises(CalibrationError, match="at least 4"):
        reg.register(MARKERS[:3], MARKERS[:3], ["a", "b", "c"], np.eye(4))


# -- analytic cases ------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(20))
def test_random_similarity_recovered_exactly(seed):
    rng = np.random.default_rng(seed)
    truth = random_similarity(rng)
    points = rng.uniform(-100, 100, (int(rng.integers(4, 9)), 3))
    moved = frames.apply(truth, points)
    for estimate in (reg.procrustes(points, moved), reg.procrustes_thesis(points, moved)):
        np.testing.assert_allclose(estimate, truth, atol=1e-9)
        assert reg.fre_mm(estimate, points, moved) < EXACT_MM


def test_thesis_and_umeyama_agree_on_the_constellation():
    rng = np.random.default_rng(7)
    truth = random_similarity(rng)
    moved = frames.apply(truth, MARKERS)
    np.testing.assert_allclose(
        reg.procrustes_thesis(MARKERS, moved), reg.procrustes(MARKERS, moved), atol=1e-9
    )


def test_reflected_points_do_not_give_a_reflection():
    rng = np.random.default_rng(3)
    mirrored = MARKERS * np.array([-1.0, 1.0, 1.0])
    moved = frames.apply(random_similarity(rng), mirrored)
    t = reg.procrustes(MARKERS, moved)
    assert np.linalg.det(t[:3, :3]) > 0
    # the thesis's eq. 15 has no guard: the same data give det < 0
    assert np.linalg.det(reg.procrustes_thesis(MARKERS, moved)[:3, :3]) < 0


def test_least_squares_is_no_worse_than_the_thesis_scale():
    rng = np.random.default_rng(11)
    for _ in range(20):
        truth = random_similarity(rng)
        moved = frames.apply(truth, MARKERS) + rng.normal(0, 1.0, MARKERS.shape)
        ours = reg.fre_mm(reg.procrustes(MARKERS, moved), MARKERS, moved)
        thesis = reg.fre_mm(reg.procrustes_thesis(MARKERS, moved), MARKERS, moved)
        assert ours <= thesis + 1e-12


def test_rigid_option_keeps_unit_scale():
    rng = np.random.default_rng(5)
    moved = frames.apply(random_similarity(rng), MARKERS)
    t = reg.procrustes(MARKERS, moved, scale=False)
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)


def test_register_derives_rbf_from_dcs():
    rng = np.random.default_rng(2)
    rbf_from_pcs = frames.make_transform(random_pose(rng), rng.uniform(-50, 50, 3))
    pcs_from_dcs = frames.make_transform(np.diag([1.0, 1.0, -1.0]) @ random_pose(rng), [1, 2, 3])
    pcs = frames.apply(frames.invert(rbf_from_pcs), MARKERS)
    fit = reg.register(pcs, MARKERS, SUNRAM7.marker_names, pcs_from_dcs)
    np.testing.assert_allclose(fit.rbf_from_pcs, rbf_from_pcs, atol=1e-9)
    np.testing.assert_allclose(fit.rbf_from_dcs, rbf_from_pcs @ pcs_from_dcs, atol=1e-9)
    assert np.linalg.det(fit.rbf_from_dcs[:3, :3]) < 0  # DCS is left-handed (eq. 23)
    assert fit.fre_mm < EXACT_MM and abs(fit.scale - 1) < 1e-12


# -- error model ---------------------------------------------------------------------------


def test_expected_tre_rigid_equals_fitzpatrick():
    rng = np.random.default_rng(0)
    targets = rng.uniform(-150, 150, (50, 3))
    np.testing.assert_allclose(
        reg.expected_tre_mm(MARKERS, targets, 0.7, scale=False),
        reg.expected_tre_fitzpatrick_mm(MARKERS, targets, 0.7),
        rtol=1e-9,
    )


def test_expected_tre_and_fre_match_monte_carlo():
    rng = np.random.default_rng(1)
    fle_mm = 0.5
    targets = np.array([[0.0, 95.0, 55.0], [0.0, 60.0, 40.0], [-120.0, 150.0, 100.0]])
    n_trials = 3000
    tre2 = np.zeros(len(targets))
    fre2 = 0.0
    for _ in range(n_trials):
        noisy = MARKERS + rng.normal(0, fle_mm / np.sqrt(3), MARKERS.shape)
        t = reg.procrustes(noisy, MARKERS)
        tre2 += np.sum((frames.apply(t, targets) - targets) ** 2, axis=1)
        fre2 += np.mean(reg.residuals_mm(t, noisy, MARKERS) ** 2)
    mc_tre = np.sqrt(tre2 / n_trials)
    np.testing.assert_allclose(reg.expected_tre_mm(MARKERS, targets, fle_mm), mc_tre, rtol=0.05)
    fle_est = reg.fle_from_fre_mm(np.sqrt(fre2 / n_trials), len(MARKERS), dof=7)
    assert fle_est == pytest.approx(fle_mm, rel=0.03)


def test_fle_from_fre_rejects_too_few_points():
    with pytest.raises(CalibrationError, match="degrees of freedom"):
        reg.fle_from_fre_mm(0.1, 2, dof=7)
