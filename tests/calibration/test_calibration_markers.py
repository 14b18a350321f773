"""Marker detection (II-C.1): template, Otsu, template matching, sub-voxel refinement."""

import dataclasses

import numpy as np
import pytest
from calib_synth import render

from sunram_lab.calibration import markers as mk

SETTINGS = mk.DetectionSettings()
CLEAN_MM = 0.1  # issue target: clean scans, mean error < 0.1 mm
NOISY_MM = 0.3  # SNR 8 with uneven markers
WORST_MM = 0.6  # no marker further off, even where the phantom touches it


def one_marker(
    offset_vox,
    spacing=(1.5, 1.5, 1.5),
    kind="solid",
    noise=0.0,
    seed=0,
    direction=(0, 0, 1.0),
    boxes=(),
    shape=(24, 24, 24),
):
    spacing = np.asarray(spacing, float)
    centre = (np.asarray(shape) // 2 + np.asarray(offset_vox)) * spacing
    rng = np.random.default_rng(seed)
    vol = render(
        shape, spacing, [(centre, 5.0, 1.0, kind, direction)], noise=noise, rng=rng, boxes=boxes
    )
    return vol, centre


def nearest_error(points, centre):
    return np.linalg.norm(np.asarray(points) - centre, axis=1).min()


# -- template and threshold ----------------------------------------------------------------


@pytest.mark.parametrize("spacing", [(1.5, 1.5, 1.5), (2.5, 1.2, 0.9)])
def test_template_is_odd_centred_and_symmetric(spacing):
    t = mk.sphere_template(spacing)
    assert all(n % 2 == 1 for n in t.shape)
    np.testing.assert_allclose(t, t[::-1, ::-1, ::-1], atol=1e-6)
    assert t[tuple(n // 2 for n in t.shape)] == pytest.approx(1.0)
    assert abs(t.sum()) < 1e-2 * t[t > 0].sum()  # balanced by default


def test_thesis_template_margin_is_minus_one():
    t = mk.sphere_template((1.5, 1.5, 1.5), shell_weight=-1.0)
    assert t[0, 0, 0] == -1.0 and t.max() == 1.0
    # side = diameter + 2 x 3 mm margin, rounded up to whole odd voxels
    assert t.shape == (2 * int(np.ceil(8 / 1.5)) + 1,) * 3


def test_otsu_splits_two_modes():
    rng = np.random.default_rng(0)
    values = np.r_[rng.normal(0.0, 0.1, 5000), rng.normal(1.0, 0.1, 1000)]
    assert 0.3 < mk.otsu_threshold(values) < 0.7


def _bright_and_dim_marker(dim):
    """Background 0, a marker of 1 and one of ``dim``: exactly three grey levels (binary
    spheres sampled at voxel centres, no PSF)."""
    spheres = [
        (np.array([22.5, 22.5, 22.5]), 5.0, 1.0, "solid", (0, 0, 1.0)),
        (np.array([22.5, 22.5, 67.5]), 5.0, dim, "solid", (0, 0, 1.0)),
    ]
    return render((30, 30, 60), (1.5, 1.5, 1.5), spheres, psf_sigma_mm=0, supersample=1)


def _otsu_crossover(n0, na, n1):
    """The dim level a* at which Otsu's split moves, by hand: with level fractions p0, pa, p1
    the between-class variances of {0 | a, 1} and {0, a | 1} are
    σ_A² = p0 (pa a + p1)² / (pa + p1) and σ_B² = p1 (p0 + pa − pa a)² / (p0 + pa).
    Above a* (σ_A² > σ_B²) the dim marker is foreground; below it, it is background — the
    thesis's dim markers that Otsu's threshold missed (III-2)."""
    p0, pa, p1 = np.array([n0, na, n1], float) / (n0 + na + n1)
    a = np.linspace(0.01, 0.99, 98_001)
    diff = p0 * (pa * a + p1) ** 2 / (pa + p1) - p1 * (p0 + pa - pa * a) ** 2 / (p0 + pa)
    return float(a[np.flatnonzero(np.diff(np.sign(diff)))[0]])


def test_detection_follows_otsus_closed_form_split():
    vox = _bright_and_dim_marker(0.5).voxels
    n1, na = int((vox == 1.0).sum()), int((vox == 0.5).sum())
    a_star = _otsu_crossover(vox.size - n1 - na, na, n1)
    assert 0.40 < a_star < 0.43  # equal spheres: (1 + a)² = 2, a* ≈ √2 − 1
    # no smoothing (σ → 0 leaves the levels), Otsu's level only, no refinement
    settings = mk.DetectionSettings(
        gaussian_sigma_mm=1e-9, threshold_factors=(1.0,), refine=False, expected_count=2
    )
    bin_width = 1.0 / 256
    below = mk.detect_markers(_bright_and_dim_marker(a_star - 0.03), settings)
    assert a_star - 0.03 <= below.otsu_threshold <= a_star - 0.03 + bin_width
    assert len(below.candidates) == 1
    np.testing.assert_allclose(below.candidates[0].centroid_dcs_mm, [22.5, 22.5, 22.5], atol=1e-6)
    above = mk.detect_markers(_bright_and_dim_marker(a_star + 0.03), settings)
    assert 0.0 <= above.otsu_threshold <= bin_width  # between background and both markers
    assert len(above.candidates) == 2
    assert above.threshold == above.otsu_threshold and above.threshold_factor == 1.0


# -- no half-voxel bias --------------------------------------------------------------------


def test_marker_between_voxels_is_found_there():
    vol, centre = one_marker((0.5, 0.5, 0.5))
    det = mk.detect_markers(vol)
    assert len(det.candidates) == 1
    # the thesis's centroid (odd, centred template) and the refined centre, both unbiased
    assert nearest_error(det.centroids_dcs_mm, centre) < 0.05
    assert nearest_error(det.centres_dcs_mm, centre) < 0.02


def test_even_template_would_shift_by_half_a_voxel():
    """Why the template is odd-sized: an even-sized one (sphere centred between its two middle
    voxels) moves the match by half a voxel, 0.75 mm at 1.5 mm voxels."""
    vol, centre = one_marker((0.0, 0.0, 0.0))
    spacing = vol.spacing_mm
    mask = mk.smooth(vol.voxels, spacing, 1.0) > 0.5
    odd = mk.sphere_template(spacing)
    x = (np.arange(12) - 5.5) * 1.5
    r2 = x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2
    even = np.where(r2 <= 25.0, 1.0, -(r2 <= 25.0).sum() / (r2 > 25.0).sum())
    for template, expected_mm in ((odd, 0.0), (even, 0.75)):
        score = mk.match_template(mask, template) / template[template > 0].sum()
        found = mk.candidates_from_score(score, spacing, 0.4)[0][0]
        assert np.abs(np.abs(found - centre) - expected_mm).max() < 0.1


@pytest.mark.parametrize("seed", range(4))
def test_random_subvoxel_positions_anisotropic(seed):
    rng = np.random.default_rng(seed)
    vol, centre = one_marker(rng.uniform(-0.5, 0.5, 3), spacing=(2.5, 1.2, 0.9), shape=(14, 30, 40))
    assert nearest_error(mk.detect_markers(vol).centres_dcs_mm, centre) < CLEAN_MM


# -- uneven markers, noise, the phantom ----------------------------------------------------


@pytest.mark.parametrize("kind", ["hollow", "cap", "bubble"])
def test_uneven_marker_at_snr_8_is_centred_on_the_sphere(kind):
    errors_refined, errors_thesis = [], []
    for seed in range(4):
        rng = np.random.default_rng(100 + seed)
        direction = rng.normal(size=3)
        vol, centre = one_marker(
            rng.uniform(-0.5, 0.5, 3), kind=kind, noise=1 / 8, seed=seed, direction=direction
        )
        det = mk.detect_markers(vol)
        errors_refined.append(nearest_error(det.centres_dcs_mm, centre))
        errors_thesis.append(nearest_error(det.centroids_dcs_mm, centre))
    assert np.mean(errors_refined) < NOISY_MM
    assert np.max(errors_refined) < WORST_MM
    if kind == "cap":  # the intensity centroid is pulled away from the cap; the edge fit is not
        assert np.mean(errors_thesis) > 2 * np.mean(errors_refined)


@pytest.mark.parametrize("gap_mm", [0.0, 1.0])
def test_marker_touching_the_phantom_is_still_centred(gap_mm):
    shape = (30, 30, 30)
    vol, centre = one_marker(
        (0.3, -0.2, 0.1), shape=shape, noise=1 / 8, boxes=[((0, 0, 0), (45.0, 45.0, 0.0), 0.0)]
    )
    # a block of phantom (as bright as the marker) whose face touches the sphere
    face = centre[2] + 5.0 + gap_mm
    box = ((0.0, 0.0, face), (45.0, 45.0, 45.0), 0.9)
    vol = render(
        shape,
        vol.spacing_mm,
        [(centre, 5.0, 1.0, "solid", (0, 0, 1.0))],
        noise=1 / 8,
        rng=np.random.default_rng(1),
        boxes=[box],
    )
    det = mk.detect_markers(vol)
    assert nearest_error(det.centres_dcs_mm, centre) < WORST_MM


def test_candidate_order_and_limits():
    vol, _ = one_marker((0, 0, 0))
    det = mk.detect_markers(vol, dataclasses.replace(SETTINGS, max_candidates=0))
    assert det.candidates == ()
    assert det.attempts[0][0] == 1.0


def _gauss_newton_sphere(points, centre0, radius0, f_scale_mm, iterations=12):
    """The hand-written Cauchy-weighted Gauss-Newton fit that ``fit_sphere`` replaced."""
    c, r = np.asarray(centre0, float).copy(), float(radius0)
    for _ in range(iterations):
        d = points - c
        dist = np.linalg.norm(d, axis=1)
        e = dist - r
        w = 1.0 / (1.0 + (e / f_scale_mm) ** 2)
        jac = np.concatenate([-d / np.maximum(dist, 1e-9)[:, None], -np.ones((len(e), 1))], 1)
        jw = jac * w[:, None]
        step = np.linalg.lstsq(jw.T @ jac, -jw.T @ e, rcond=None)[0]
        c = c + step[:3]
        r = float(np.clip(r + step[3], radius0 - 1.5, radius0 + 1.5))
        if np.linalg.norm(step) < 1e-5:
            break
    return c, r


def test_fit_sphere_on_scipy_matches_the_old_gauss_newton():
    """least_squares(loss="cauchy") gives the old fit's centre within 0.01 mm, outliers in."""
    from sunram_lab.directions import fibonacci_directions

    rng = np.random.default_rng(5)
    for _ in range(20):
        centre = rng.uniform(-50, 50, 3)
        pts = centre + 5.0 * fibonacci_directions(200) + rng.normal(0, 0.15, (200, 3))
        pts[:20] += rng.normal(0, 2.0, (20, 3))  # a bubble rim / fill line: off the sphere
        start = centre + rng.normal(0, 0.7, 3)
        new_c, new_r = mk.fit_sphere(pts, start, 5.0, f_scale_mm=0.375)
        old_c, old_r = _gauss_newton_sphere(pts, start, 5.0, f_scale_mm=0.375)
        assert np.linalg.norm(new_c - old_c) < 0.01
        assert abs(new_r - old_r) < 0.01
        assert np.linalg.norm(new_c - centre) < 0.1


def _rfftn_correlation(image, template):
    """The hand-written rfftn product that ``match_template`` (on fftconvolve) replaced."""
    import scipy.fft

    tpl = np.asarray(template, dtype=np.float32)[::-1, ::-1, ::-1]
    h = [(m - 1) // 2 for m in tpl.shape]
    img = np.pad(np.asarray(image, dtype=np.float32), [(a, a) for a in h], mode="edge")
    full = [n + m - 1 for n, m in zip(img.shape, tpl.shape, strict=True)]
    fast = [scipy.fft.next_fast_len(n, real=True) for n in full]
    out = scipy.fft.irfftn(scipy.fft.rfftn(img, fast) * scipy.fft.rfftn(tpl, fast), fast)
    o = [2 * a for a in h]
    k, i, j = image.shape
    return out[o[0] : o[0] + k, o[1] : o[1] + i, o[2] : o[2] + j]


def test_match_template_on_fftconvolve_matches_the_old_rfftn_product():
    rng = np.random.default_rng(3)
    image = rng.normal(0, 1, (30, 41, 37)).astype(np.float32)
    template = mk.sphere_template((1.5, 1.5, 1.5))
    new = mk.match_template(image, template)
    old = _rfftn_correlation(image, template)
    assert new.shape == image.shape
    np.testing.assert_allclose(new, old, atol=1e-3 * np.abs(old).max())
