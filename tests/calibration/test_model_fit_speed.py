"""The marker model fit made fast: an analytic Jacobian, bounded evaluations, no refit.

``calibrate`` took 4.5-15 s per scan once ``fit_marker_model`` was its last step (finite
differences over 14 parameters, cut models wandering to ~1400 evaluations). These check the
three things that brought it to ~0.5 s CPU without moving a centre.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from calib_synth import render
from scipy.optimize._numdiff import approx_derivative

from sunram_lab.calibration import markers as mk


def _params(kind, rng):
    q = np.r_[rng.normal(size=3), 0.1, 1.0, 0.3 * rng.normal(size=3), -0.5]
    if kind == "surface":
        q = np.r_[q, rng.normal(size=3), 1.2, 0.3]
    elif kind == "bubble":
        q = np.r_[q, 2.0 * rng.normal(size=3), 2.5, 0.2]
    return q


@pytest.mark.parametrize("kind", ["plain", "surface", "bubble"])
def test_analytic_jacobian_matches_finite_differences(kind):
    rng = np.random.default_rng(7)
    xs = rng.normal(size=(400, 3)) * 4.0
    model = mk._MarkerModel(xs, rng.normal(size=400), 5.0, kind)
    for _ in range(3):
        q = _params(kind, rng)  # a negative blur included: the fit may cross zero
        jac = model.jacobian(q)
        num = approx_derivative(model.residual, q, method="3-point")
        np.testing.assert_allclose(jac, num, atol=1e-5 * max(1.0, np.abs(num).max()))


def _marker(kind, seed):
    rng = np.random.default_rng(seed)
    spacing = np.full(3, 1.5)
    centre = (np.array([12, 12, 12]) + rng.uniform(-0.5, 0.5, 3)) * spacing
    vol = render((24, 24, 24), spacing, [(centre, 5.0, 1.0, kind, rng.normal(size=3))],
                 noise=1 / 8, rng=rng)  # fmt: skip
    return vol, centre, centre + rng.normal(size=3) * 0.3  # a start good to ~0.5 mm


@pytest.mark.parametrize("kind", ["solid", "cap", "bubble"])
def test_bounded_evaluations_leave_the_centre_where_the_unbounded_fit_puts_it(kind):
    """At most ``model_max_nfev`` (40) evaluations per model: the centre moves < 0.02 mm."""
    bound = mk.DetectionSettings().model_max_nfev
    assert bound == 40
    for seed in range(3):
        vol, centre, start = _marker(kind, seed)
        bounded = mk.fit_marker_model(vol.voxels, vol.spacing_mm, start, max_nfev=bound)
        free = mk.fit_marker_model(vol.voxels, vol.spacing_mm, start, max_nfev=None)
        assert np.linalg.norm(bounded - free) < 0.02, (kind, seed)
        assert np.linalg.norm(bounded - centre) < 0.3, (kind, seed)


def test_a_candidate_found_again_is_not_refined_again():
    """``refine_detection``'s cache: the same peak (the next threshold's pass) reuses its fit."""
    vol, centre, _ = _marker("cap", 3)
    settings = dataclasses.replace(mk.DetectionSettings(), refine=False, expected_count=1)
    detection = mk.detect_markers(vol, settings)
    assert len(detection.candidates) >= 1
    cache = {}
    first = mk.refine_detection(vol, detection, [0], cache=cache)
    assert len(cache) == 1
    (key,) = cache
    # a stale entry stands in for the fit: it is what comes back, so nothing was refitted
    marked = (cache[key][0] + 100.0,) + cache[key][1:]
    cache[key] = marked
    again = mk.refine_detection(vol, detection, [0], cache=cache)
    np.testing.assert_array_equal(again.candidates[0].centre_dcs_mm, marked[0])
    assert np.linalg.norm(first.candidates[0].centre_dcs_mm - centre) < 0.3
    # without a cache (or another peak) it is refined
    plain = mk.refine_detection(vol, detection, [0])
    np.testing.assert_allclose(plain.candidates[0].centre_dcs_mm, first.candidates[0].centre_dcs_mm)


@pytest.mark.parametrize("kind", ["solid", "cap", "bubble"])
def test_our_robust_solver_reaches_scipys_soft_l1_optimum(kind):
    """``_fit_robust`` (LM on the reweighted normal equations) against
    ``scipy.optimize.least_squares(loss="soft_l1")`` on the same model, both to convergence:
    the same cost to 1e-6 and the same centre to 0.01 mm."""
    import scipy.optimize

    vol, centre, start = _marker(kind, 4)
    x = (np.indices(vol.voxels.shape).reshape(3, -1).T) * vol.spacing_mm
    d0 = np.linalg.norm(x - start, axis=1) - 5.0
    sel = np.abs(d0) <= 2.5
    model = mk._MarkerModel(x[sel], vol.voxels.ravel()[sel].astype(float), 5.0, "plain")
    q0 = np.r_[start, 0.0, 1.0, 0.0, 0.0, 0.0, 0.4]
    ours = mk._fit_robust(model.residual, model.jacobian, q0, f_scale=0.1)
    ref = scipy.optimize.least_squares(
        model.residual, q0, jac=model.jacobian, loss="soft_l1", f_scale=0.1, x_scale="jac",
        ftol=1e-12, xtol=1e-12,
    )  # fmt: skip
    assert ours.status == 1
    assert ours.cost == pytest.approx(ref.cost, rel=1e-6)
    assert np.linalg.norm(ours.x[:3] - ref.x[:3]) < 0.01
    lo = np.r_[np.full(8, -np.inf), 2.0]  # a bound that binds: the blur at least 2 mm
    held = mk._fit_robust(model.residual, model.jacobian, q0, lo, np.full(9, np.inf), 0.1)
    assert held.x[8] == 2.0 and held.cost > ours.cost
