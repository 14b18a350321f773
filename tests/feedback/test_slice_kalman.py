"""The loop's slice filter (issue 19.2) against a hand-written numpy version, what a slice measures
and what it does not, the bias state, and the coverage of its 95 % bound."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sunram_lab.errors import FeedbackError
from sunram_lab.feedback.policy import CHI2_3D_95, tip_bound_mm
from sunram_lab.feedback.slice_kalman import (
    SliceKalmanSettings,
    SliceMeasurement,
    SliceTracker,
)

TOL = 1e-9
NO_GATE = SliceKalmanSettings(gating=False)


# -- the same equations, written out in plain numpy ---------------------------------------------


def hand_predict(x, P, mode, s, x_planned=None, advance=0.0, control=None):
    I3, Z3 = np.eye(3), np.zeros((3, 3))
    if mode == "still":
        still = [s.still_position_variance_mm2] * 3 + [s.still_direction_variance] * 3
        Q = np.diag(still + [0.0] * 3)
    else:
        Q = np.diag(
            [s.process_position_variance_mm2] * 3
            + [s.process_direction_variance] * 3
            + [s.bias_walk_variance_mm2 if mode == "reorientation" else 0.0] * 3
        )
    if mode == "reorientation":
        F = np.block([[Z3, Z3, Z3], [Z3, Z3, Z3], [Z3, Z3, I3]])
        x = F @ x + np.r_[x_planned, np.zeros(3)]
    else:
        F = np.eye(9)
        if mode == "insertion":
            F[:3, 3:6] = advance * I3
        if control is not None and mode == "insertion":
            x = x + np.r_[control, np.zeros(3)]
        x = F @ x
    P = F @ P @ F.T + Q
    return hand_unit(x, P)


def hand_unit(x, P):
    n = np.linalg.norm(x[3:6])
    u = x[3:6] / n
    G = np.eye(9)
    G[3:6, 3:6] = (np.eye(3) - np.outer(u, u)) / n
    x = x.copy()
    x[3:6] = u
    P = G @ P @ G.T
    return x, (P + P.T) / 2


def hand_update(x, P, z, H, R):
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x = x + K @ (z - H @ x)
    A = np.eye(9) - K @ H
    return hand_unit(x, A @ P @ A.T + K @ R @ K.T)


def hand_slice(m):
    """The tip's read and phase coordinates and the base's phase coordinate, ``H`` of each."""
    lam = np.linalg.norm(m.tip - m.base)
    z = np.array([m.read @ m.tip, m.phase @ m.tip, m.phase @ m.base])
    H = np.zeros((3, 9))
    H[0, :3], H[1, :3], H[2, :3], H[2, 3:6] = m.read, m.phase, m.phase, -lam * m.phase
    return z, H


# -- a needle and its slices --------------------------------------------------------------------


def frame_about(d, rng):
    """Two unit axes across the unit direction ``d`` (the first slice's phase and normal)."""
    a = np.cross(d, rng.normal(size=3))
    a /= np.linalg.norm(a)
    return a, np.cross(d, a)


def measure(tip, d, phase, rng, sd=0.5, length=30.0, bias=np.zeros(3)):
    """A slice with read ``d`` and ``phase``: the true tip and base seen in it (with noise in
    the slice; across the slice, the slice's own position: here the true point moved by 3 mm)."""
    normal = np.cross(d, phase)
    tip_m = tip + bias + rng.normal(0, sd) * d + rng.normal(0, sd) * phase + 3.0 * normal
    base_true = tip - length * d
    base_m = base_true + bias + rng.normal(0, 2.0) * d + rng.normal(0, sd) * phase + 3.0 * normal
    return SliceMeasurement(tip_m, base_m, d.copy(), phase.copy())


def test_filterpy_steps_equal_the_hand_written_equations_on_a_random_sequence():
    rng = np.random.default_rng(19)
    for _ in range(20):
        s = SliceKalmanSettings(
            segmentation_sd_mm=float(rng.uniform(0.2, 1.5)),
            bias_walk_variance_mm2=float(rng.uniform(0.0, 2.0)),
            bias_pose_variance_mm2=float(rng.uniform(0.05, 1.0)),
            gating=False,
        )
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        tip = rng.normal(0, 30, 3)
        plan = np.r_[tip + rng.normal(0, 2, 3), d + rng.normal(0, 0.03, 3)]
        plan[3:] /= np.linalg.norm(plan[3:])
        a, n = frame_about(d, rng)
        t = SliceTracker(s)
        x = np.r_[np.zeros(6), np.zeros(3)]
        P = np.zeros((9, 9))
        P[6:, 6:] = s.bias_prior_variance_mm2 * np.eye(3)
        x, P = hand_predict(x, P, "reorientation", s, x_planned=plan)
        t.predict(mode="reorientation", x_planned=plan)
        for k in range(12):
            kind = rng.choice(["insertion", "still", "couple", "reorientation"], p=[.3, .5, .1, .1])
            if kind == "couple":
                nominal = tip + rng.normal(0, 3, 3)
                H = np.hstack([np.eye(3), np.zeros((3, 3)), -np.eye(3)])
                x, P = hand_update(x, P, nominal, H, s.bias_pose_variance_mm2 * np.eye(3))
                t.coupled = False
                t.couple(nominal)
            else:
                kw = {"mode": kind}
                if kind == "insertion":
                    kw.update(advance_mm=float(rng.uniform(0, 10)), control=rng.normal(0, .1, 6))
                    tip = tip + kw["advance_mm"] * d
                    x, P = hand_predict(x, P, kind, s, advance=kw["advance_mm"],
                                        control=kw["control"])  # fmt: skip
                elif kind == "reorientation":
                    kw["x_planned"] = plan
                    x, P = hand_predict(x, P, kind, s, x_planned=plan)
                else:
                    x, P = hand_predict(x, P, kind, s)
                m = measure(tip, d, a if k % 2 else n, rng, sd=s.segmentation_sd_mm)
                z, H = hand_slice(m)
                x, P = hand_update(x, P, z, H, s.segmentation_sd_mm**2 * np.eye(3))
                t.step(m, **kw)
            np.testing.assert_allclose(t.x, x, atol=TOL, rtol=0)
            np.testing.assert_allclose(t.P, P, atol=TOL, rtol=0)
    t.history.to_array()
    assert t.history.x.shape[1:] == (9,) and t.history.P.shape[1:] == (9, 9)


def test_the_direction_stays_on_the_unit_sphere_and_P_has_no_variance_along_it():
    rng = np.random.default_rng(3)
    d = np.array([0.0, 0.0, 1.0])
    a, n = frame_about(d, rng)
    t = SliceTracker()
    t.predict(mode="reorientation", x_planned=np.r_[0, 0, 0, 0.05, 0, 1])
    for k in range(6):
        x, P, _ = t.step(measure(np.zeros(3), d, a if k % 2 else n, rng), mode="still")
        assert np.linalg.norm(x[3:6]) == pytest.approx(1.0, abs=1e-12)
        assert abs(x[3:6] @ P[3:6, 3:6] @ x[3:6]) < 1e-12


def _variance_across(t, normal):
    return float(normal @ t.P[:3, :3] @ normal)


def test_the_across_slice_variance_does_not_shrink_in_plane_and_does_once_the_cross_slice_is_seen():
    rng = np.random.default_rng(5)
    d = np.array([0.0, 0.6, 0.8])
    a, n = frame_about(d, rng)  # the first slice: read d, phase a, normal n
    t = SliceTracker()
    t.predict(mode="reorientation", x_planned=np.r_[0, 0, 0, d])
    prior_n, prior_a = _variance_across(t, n), _variance_across(t, a)
    for _ in range(10):
        t.step(measure(np.zeros(3), d, a, rng), mode="still", settings=SliceKalmanSettings(
            still_position_variance_mm2=0.0, still_direction_variance=0.0))  # fmt: skip
        # the in-plane measurements leave the across-slice variance where it was
        assert _variance_across(t, n) == pytest.approx(prior_n, rel=1e-9)
    assert _variance_across(t, a) < 0.05 * prior_a  # in the slice: measured
    # the slice's own position (3 mm off the needle here) was not taken as a measurement
    assert abs(t.x[:3] @ n) < 1e-9
    t.step(measure(np.zeros(3), d, n, rng), mode="still")  # the cross slice: phase = n
    assert _variance_across(t, n) < 0.1 * prior_n
    assert abs(t.x[:3] @ n) < 2.0  # and it moved the estimate to the needle, not the slice


def test_the_bias_converges_to_a_constant_offset_in_the_measurements():
    rng = np.random.default_rng(7)
    b_true = np.array([2.5, -1.5, 4.0])
    d = np.array([0.0, 0.0, 1.0])
    a, n = frame_about(d, rng)
    previous = None
    for insertion in range(6):
        t = SliceTracker.continued(previous, SliceKalmanSettings())
        nominal = rng.normal(0, 3, 3)
        # the expectation of each insertion: the nominal tip (what the loop aims at)
        t.predict(mode="reorientation", x_planned=np.r_[nominal, d])
        for k in range(4):  # still frames at the target depth, alternately in the two slices
            m = measure(nominal, d, a if k % 2 else n, rng, bias=b_true)
            t.step(m, mode="still", couple=nominal if k == 0 else None)
        previous = t
    err = t.bias - b_true
    sd = np.sqrt(np.diag(t.bias_P))
    assert np.all(np.abs(err) < 3 * sd + 1e-9)
    assert np.linalg.norm(err) < 0.6
    assert np.all(sd < 0.8)


def _coverage_run(seed):
    rng = np.random.default_rng(seed)
    s = SliceKalmanSettings(gating=False)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    plan = np.r_[rng.normal(0, 20, 3), d]
    # the truth drawn from the filter's own prior: the re-orientation's C_w about the plan
    tip = plan[:3] + rng.normal(0, math.sqrt(s.process_position_variance_mm2), 3)
    o = d + rng.normal(0, math.sqrt(s.process_direction_variance), 3)
    o /= np.linalg.norm(o)
    a, n = frame_about(d, rng)
    t = SliceTracker(s)
    t.predict(mode="reorientation", x_planned=plan)
    for k in range(int(rng.integers(2, 6))):
        phase = a if k % 2 == 0 else n
        normal = np.cross(d, phase)
        sd = s.segmentation_sd_mm
        base = tip - 30.0 * o
        m = SliceMeasurement(
            tip + rng.normal(0, sd) * d + rng.normal(0, sd) * phase + 1.0 * normal,
            base + rng.normal(0, 1.0) * d + rng.normal(0, sd) * phase + 1.0 * normal,
            d, phase,
        )  # fmt: skip
        t.step(m, mode="still", settings=dataclasses_replace(s))
    e = tip - t.x[:3]
    P_tip = t.P[:3, :3]
    target = tip + rng.normal(0, 1.0, 3)
    true_distance = float(np.linalg.norm(target - tip))
    return float(e @ np.linalg.solve(P_tip, e)), true_distance <= tip_bound_mm(t.x, t.P, target)


def dataclasses_replace(s):
    import dataclasses

    return dataclasses.replace(s, still_position_variance_mm2=0.0, still_direction_variance=0.0)


def test_the_95_percent_bound_from_P_covers_the_truth_when_the_measurements_match_the_model():
    runs = [_coverage_run(seed) for seed in range(2000)]
    d2 = np.array([r[0] for r in runs])
    covered = np.array([r[1] for r in runs])
    # the tip's 95 % ellipsoid holds the true tip 95 % of the time (n = 2000: SD 0.5 %)
    assert 0.935 <= float(np.mean(d2 <= CHI2_3D_95)) <= 0.965
    # and the decision's bound (the ball about the ellipsoid) at least that often
    assert float(np.mean(covered)) >= 0.95


def test_a_gross_outlier_is_rejected_and_a_jumped_base_drops_to_the_tip():
    rng = np.random.default_rng(11)
    d = np.array([1.0, 0.0, 0.0])
    a, n = frame_about(d, rng)
    t = SliceTracker()
    t.predict(mode="reorientation", x_planned=np.r_[0, 0, 0, d])
    for k in range(4):
        t.step(measure(np.zeros(3), d, a if k % 2 else n, rng), mode="still")
    far = measure(np.zeros(3), d, a, rng, bias=20.0 * a)
    assert t.step(far, mode="still")[2] == "rejected"
    m = measure(np.zeros(3), d, a, rng)
    jumped = SliceMeasurement(m.tip, m.base + 8.0 * a, m.read, m.phase)
    assert t.step(jumped, mode="still")[2] == "tip only"
    t.history.to_array()
    assert list(t.history.action[-2:]) == ["rejected", "tip only"]


def test_predictions_are_recorded_and_the_modes_checked():
    t = SliceTracker()
    with pytest.raises(FeedbackError, match="state"):
        t.predict(mode="insertion", advance_mm=10.0)
    with pytest.raises(FeedbackError, match="mode"):
        t.predict(mode="sideways")
    with pytest.raises(FeedbackError, match="x_planned"):
        t.predict(mode="reorientation")
    t.predict(mode="reorientation", x_planned=[0, 0, 0, 0, 0, 1])
    x, P, action = t.track(None, mode="insertion", advance_mm=10.0, couple=[0.0, 0.0, 10.0])
    assert action == "no measurement" and x[2] == pytest.approx(10.0, abs=0.5)
    t.history.to_array()
    assert list(t.history.action) == ["no measurement", "no measurement", "bias coupling"]
    with pytest.raises(FeedbackError, match="segmentation_sd_mm"):
        SliceKalmanSettings(segmentation_sd_mm=0.0)
