"""The needle filter (thesis eq. 24-31) against a hand-written numpy version, limits, gating."""

import math

import numpy as np
import pytest

from sunram_lab.errors import FeedbackError
from sunram_lab.feedback.kalman import (
    GatingSettings,
    KalmanSettings,
    NeedleTracker,
    insertion_transition,
    kalman_step,
    measurement_from_segment,
    normalised_direction,
)

TOL = 1e-12  # mm, mm² and dimensionless alike: states and covariances are of order 0.01-100


def eq_25_31(x, P, z, mode, x_planned, advance_mm, C_w, C_v):
    """The thesis's summary of II-F written out in plain numpy (eq. 27-31, 25, 26)."""
    I = np.eye(6)
    if mode == "reorientation":
        x_prior, P_prior = np.asarray(x_planned, float), C_w.copy()  # eq. 27 with F = 0, B = I
    else:
        F = np.block([[I[:3, :3], advance_mm * I[:3, :3]], [np.zeros((3, 3)), I[:3, :3]]])
        x_prior, P_prior = F @ x, F @ P @ F.T + C_w  # eq. 28, 29
    H = I
    v = z - H @ x_prior  # eq. 30
    K = P_prior @ H.T @ np.linalg.inv(H @ P_prior @ H.T + C_v)  # eq. 31
    return x_prior + K @ v, (I - K @ H) @ P_prior  # eq. 25, 26


def random_case(rng):
    x = np.concatenate([rng.normal(0, 30, 3), rng.normal(0, 1, 3)])
    # a covariance of the filter's own scale: mm² for the tip, ~0.01 for a unit direction
    D = np.diag([3.0, 3.0, 3.0, 0.1, 0.1, 0.1])
    A = rng.normal(size=(6, 6))
    P = D @ (A @ A.T + 0.1 * np.eye(6)) @ D
    z = np.concatenate([rng.normal(0, 30, 3), rng.normal(0, 1, 3)])
    x_planned = np.concatenate([rng.normal(0, 30, 3), rng.normal(0, 1, 3)])
    settings = KalmanSettings(
        process_position_variance_mm2=float(rng.uniform(0.5, 20)),
        process_direction_variance=float(rng.uniform(1e-3, 0.1)),
        measurement_position_variance_mm2=float(rng.uniform(0.5, 5)),
        measurement_direction_variance=float(rng.uniform(1e-3, 0.1)),
    )
    return x, P, z, x_planned, settings


@pytest.mark.parametrize("mode", ["reorientation", "insertion"])
def test_step_equals_hand_written_eq_25_31(mode):
    rng = np.random.default_rng(2024)
    for _ in range(50):
        x, P, z, x_planned, s = random_case(rng)
        advance = float(rng.uniform(1, 20))
        up = kalman_step(x, P, z, mode=mode, x_planned=x_planned, advance_mm=advance, settings=s)
        want_x, want_P = eq_25_31(
            x, P, z, mode, x_planned, advance, s.process_covariance, s.measurement_covariance
        )
        np.testing.assert_allclose(up.x, want_x, rtol=0, atol=TOL)
        np.testing.assert_allclose(up.P, want_P, rtol=0, atol=TOL)
        assert up.decision.action == "accepted" and up.decision.threshold_sq == math.inf


def test_thesis_defaults_and_reorientation_weights():
    s = KalmanSettings()
    assert np.diag(s.process_covariance).tolist() == [10, 10, 10, 0.0025, 0.0025, 0.0025]
    assert np.diag(s.measurement_covariance).tolist() == [1, 1, 1, 0.05, 0.05, 0.05]
    planned = np.array([0.0, 0, 0, 0, 1, 0])
    z = np.array([11.0, 0, 0, 0, 0, 1])
    up = kalman_step(None, None, z, mode="reorientation", x_planned=planned)
    # a weighted average: 10/11 of the measured tip, 0.0025/0.0525 of the measured direction
    np.testing.assert_allclose(up.x[:3], [10, 0, 0], atol=1e-12)
    np.testing.assert_allclose(up.x[3:], [0, 1 - 1 / 21, 1 / 21], atol=1e-12)
    np.testing.assert_array_equal(up.P_prior, s.process_covariance)


def test_insertion_transition_is_eq_28():
    F = insertion_transition(10.0)
    x = np.array([1.0, 2, 3, 0, 0.6, 0.8])
    np.testing.assert_allclose(F @ x, [1, 8, 11, 0, 0.6, 0.8])


def test_step_does_not_renormalise_and_normalised_direction_does():
    planned = np.array([0.0, 0, 0, 0, 1, 0])
    z = np.array([0.0, 0, 0, 1, 0, 0])
    up = kalman_step(None, None, z, mode="reorientation", x_planned=planned)
    assert np.linalg.norm(up.x[3:]) < 1 - 1e-3
    unit = normalised_direction(up.x)
    assert np.linalg.norm(unit[3:]) == pytest.approx(1, abs=1e-15)
    np.testing.assert_array_equal(unit[:3], up.x[:3])


@pytest.mark.parametrize("mode", ["reorientation", "insertion"])
def test_zero_measurement_noise_returns_the_measurement(mode):
    rng = np.random.default_rng(7)
    x, P, z, x_planned, _ = random_case(rng)
    s = KalmanSettings(measurement_position_variance_mm2=0.0, measurement_direction_variance=0.0)
    up = kalman_step(x, P, z, mode=mode, x_planned=x_planned, settings=s)
    np.testing.assert_allclose(up.x, z, rtol=0, atol=1e-9)
    np.testing.assert_allclose(up.P, 0, atol=1e-9)


@pytest.mark.parametrize("mode", ["reorientation", "insertion"])
def test_infinite_measurement_noise_returns_the_prediction(mode):
    rng = np.random.default_rng(8)
    x, P, z, x_planned, _ = random_case(rng)
    s = KalmanSettings(measurement_position_variance_mm2=1e20, measurement_direction_variance=1e20)
    up = kalman_step(x, P, z, mode=mode, x_planned=x_planned, settings=s)
    np.testing.assert_allclose(up.x, up.x_prior, rtol=0, atol=1e-9)
    np.testing.assert_allclose(up.P, up.P_prior, rtol=0, atol=1e-9)
    if mode == "reorientation":
        np.testing.assert_array_equal(up.x_prior, x_planned)
    else:
        np.testing.assert_allclose(up.x_prior, insertion_transition(10.0) @ x, atol=1e-12)


def test_measurement_from_segment_is_eq_24():
    z = measurement_from_segment([3.0, 4.0, 12.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(z, [3, 4, 12, 3 / 13, 4 / 13, 12 / 13])
    literal = measurement_from_segment([3.0, 4.0, 12.0], [0.0, 0.0, 0.0], normalise=False)
    np.testing.assert_allclose(literal[3:], [3, 4, 12])


GATED = KalmanSettings(gating=GatingSettings(enabled=True))
PLANNED = np.array([10.0, 100.0, 30.0, 0.0, 1.0, 0.0])


def test_gating_rejects_a_planted_outlier_and_says_so():
    good = PLANNED + np.array([3.0, -2.0, 4.0, 0.05, 0.0, -0.1])  # feed-forward-sized miss
    up = kalman_step(None, None, good, mode="reorientation", x_planned=PLANNED, settings=GATED)
    assert up.decision.action == "accepted" and up.decision.used
    assert up.decision.threshold_sq == pytest.approx(22.4577, abs=1e-3)  # chi2(6).ppf(0.999)
    outlier = PLANNED + np.array([30.0, 0.0, -25.0, 0.0, 0.0, 0.0])
    up = kalman_step(None, None, outlier, mode="reorientation", x_planned=PLANNED, settings=GATED)
    assert up.decision.action == "rejected" and not up.decision.used
    assert up.decision.mahalanobis_sq > up.decision.threshold_sq
    assert "kept the prediction" in up.decision.reason
    np.testing.assert_array_equal(up.x, PLANNED)
    np.testing.assert_array_equal(up.gain, 0)
    # the same outlier passes untouched with gating off (the thesis's filter)
    up = kalman_step(None, None, outlier, mode="reorientation", x_planned=PLANNED)
    assert up.decision.action == "accepted"


def test_gating_down_weights_when_asked():
    s = KalmanSettings(gating=GatingSettings(enabled=True, outlier_action="down-weight"))
    outlier = PLANNED + np.array([30.0, 0.0, -25.0, 0.0, 0.0, 0.0])
    up = kalman_step(None, None, outlier, mode="reorientation", x_planned=PLANNED, settings=s)
    d = up.decision
    assert d.action == "down-weighted" and d.measurement_scale == pytest.approx(
        d.mahalanobis_sq / d.threshold_sq
    )
    full = kalman_step(None, None, outlier, mode="reorientation", x_planned=PLANNED)
    moved, moved_full = (np.linalg.norm(u.x[:3] - PLANNED[:3]) for u in (up, full))
    assert 0 < moved < moved_full


def test_base_jump_drops_the_direction_only():
    z = PLANNED + np.array([1.0, 0.5, -1.0, 0.3, 0.0, 0.2])
    up = kalman_step(
        None, None, z, mode="reorientation", x_planned=PLANNED, settings=GATED, base_jump_mm=6.0
    )
    assert up.decision.components == "position" and up.decision.dof == 3
    assert "base jumped 6.00 mm" in up.decision.reason
    np.testing.assert_array_equal(up.x[3:], PLANNED[3:])  # direction kept at the prediction
    np.testing.assert_allclose(up.x[:3], PLANNED[:3] + 10 / 11 * (z[:3] - PLANNED[:3]))
    small = kalman_step(
        None, None, z, mode="reorientation", x_planned=PLANNED, settings=GATED, base_jump_mm=1.0
    )
    assert small.decision.components == "full"


def test_tracker_history_matches_repeated_steps():
    rng = np.random.default_rng(11)
    s = KalmanSettings(gating=GatingSettings(enabled=True, base_jump_threshold_mm=3.0))
    tips = np.array([[0, 10, 0], [0.5, 20, 0.2], [0.8, 30, -0.1], [1.0, 40, 0.3]]) + rng.normal(
        0, 0.5, (4, 3)
    )
    bases = np.array([[0, 0, 0], [0.2, 0, 0], [6.0, 0, 0], [0.1, 0, 0.1]], dtype=float)
    plan = np.array([0.0, 10, 0, 0, 1, 0])
    tracker = NeedleTracker(s)
    x = P = None
    ref = []
    for k in range(4):
        mode = "reorientation" if k == 0 else "insertion"
        up = tracker.step(tips[k], bases[k], mode=mode, x_planned=plan)
        z = measurement_from_segment(tips[k], bases[k])
        jump = None if not ref else float(np.linalg.norm(bases[k] - np.mean(ref, axis=0)))
        want = kalman_step(x, P, z, mode=mode, x_planned=plan, settings=s, base_jump_mm=jump)
        if want.decision.used and want.decision.components == "full":
            ref.append(bases[k])
        x, P = want.x, want.P
        np.testing.assert_array_equal(up.x, want.x)
        assert up.decision == want.decision
    tracker.history.to_array()
    assert tracker.history.x.shape == (4, 6) and tracker.history.P.shape == (4, 6, 6)
    np.testing.assert_array_equal(tracker.history.x[-1], x)
    assert list(tracker.history.components) == ["full", "full", "position", "full"]
    assert list(tracker.history.mode) == ["reorientation"] + ["insertion"] * 3


def test_tracker_records_predict_only_steps_in_its_history():
    """A stage without a measurement is eq. 27-29 without the update, and the Saver has it."""
    s = KalmanSettings()
    C_w = s.process_covariance
    plan = np.array([0.0, 10, 0, 0, 1, 0])
    tracker = NeedleTracker(s)
    x, P = tracker.predict(mode="reorientation", x_planned=plan)  # eq. 27: x⁻ = plan, P⁻ = C_w
    np.testing.assert_array_equal(x, plan)
    np.testing.assert_array_equal(P, C_w)
    up = tracker.step([0.3, 20.5, 0.0], [0.0, 0.0, 0.0], mode="insertion", advance_mm=10.0)
    control = np.array([0.5, 0.0, -0.2, 0.01, 0.0, 0.0])
    x2, P2 = tracker.predict(mode="insertion", advance_mm=5.0, control=control)
    F = insertion_transition(5.0)
    np.testing.assert_allclose(x2, F @ (up.x + control))  # eq. 28 with the control input
    np.testing.assert_allclose(P2, F @ up.P @ F.T + C_w)  # eq. 29
    still = KalmanSettings(process_position_variance_mm2=0.01, process_direction_variance=1e-6)
    x3, P3, action = tracker.track(None, mode="insertion", advance_mm=0.0, settings=still)
    np.testing.assert_array_equal(x3, x2)
    np.testing.assert_allclose(P3, P2 + still.process_covariance)
    assert action == "no measurement" and tracker.settings is s  # the override was for one step
    tracker.history.to_array()
    assert tracker.history.x.shape == (4, 6)
    assert list(tracker.history.action) == ["no measurement", "accepted"] + ["no measurement"] * 2
    assert list(tracker.history.mode) == ["reorientation"] + ["insertion"] * 3
    np.testing.assert_array_equal(tracker.history.P[-1], P3)
    assert np.isnan(tracker.history.z[-1]).all() and not np.isnan(tracker.history.z[1]).any()
    assert len(tracker.updates) == 1  # the updates are the measurements'
    with pytest.raises(FeedbackError, match="insertion' prediction needs a state"):
        NeedleTracker().predict(mode="insertion")


def test_tracker_step_with_control_and_settings_is_the_step_from_the_shifted_state():
    plan = np.array([0.0, 10, 0, 0, 1, 0])
    a, b = NeedleTracker(), NeedleTracker()
    for t in (a, b):
        t.step([0, 10.5, 0], [0, 0, 0], mode="reorientation", x_planned=plan)
    control = np.array([0.4, 0.0, 0.1, 0.0, 0.0, 0.0])
    noisy = KalmanSettings(measurement_direction_variance=0.2)
    got = a.step([0.5, 20.0, 0], [0, 0, 0], mode="insertion", control=control, settings=noisy)
    z = measurement_from_segment([0.5, 20.0, 0], [0, 0, 0])
    want = kalman_step(b.x + control, b.P, z, mode="insertion", settings=noisy, base_jump_mm=0.0)
    np.testing.assert_array_equal(got.x, want.x)
    np.testing.assert_array_equal(got.P, want.P)


# one test per rejected input -------------------------------------------------------------


def test_rejects_unknown_mode():
    with pytest.raises(FeedbackError, match="mode: expected one of"):
        kalman_step(None, None, PLANNED, mode="advance", x_planned=PLANNED)


def test_rejects_reorientation_without_plan():
    with pytest.raises(FeedbackError, match="x_planned: required"):
        kalman_step(None, None, PLANNED, mode="reorientation")


def test_rejects_insertion_without_state():
    with pytest.raises(FeedbackError, match="needs both"):
        kalman_step(None, None, PLANNED, mode="insertion")


def test_rejects_wrong_measurement_shape():
    with pytest.raises(FeedbackError, match=r"z: expected shape \(6,\), got \(3,\)"):
        kalman_step(None, None, PLANNED[:3], mode="reorientation", x_planned=PLANNED)


def test_rejects_non_finite_measurement():
    z = PLANNED.copy()
    z[4] = np.nan
    with pytest.raises(FeedbackError, match="z: expected finite values"):
        kalman_step(None, None, z, mode="reorientation", x_planned=PLANNED)


def test_rejects_wrong_covariance_shape():
    with pytest.raises(FeedbackError, match=r"P: expected shape \(6, 6\), got \(3, 3\)"):
        kalman_step(PLANNED, np.eye(3), PLANNED, mode="insertion")


def test_rejects_asymmetric_covariance():
    P = np.eye(6)
    P[0, 1] = 1.0
    with pytest.raises(FeedbackError, match="symmetric covariance"):
        kalman_step(PLANNED, P, PLANNED, mode="insertion")


def test_rejects_non_finite_advance():
    with pytest.raises(FeedbackError, match="advance_mm: expected a finite length"):
        kalman_step(PLANNED, np.eye(6), PLANNED, mode="insertion", advance_mm=math.inf)


def test_rejects_negative_base_jump():
    with pytest.raises(FeedbackError, match="base_jump_mm: expected a distance"):
        kalman_step(None, None, PLANNED, mode="reorientation", x_planned=PLANNED, base_jump_mm=-1)


def test_rejects_non_positive_process_variance():
    with pytest.raises(FeedbackError, match="process_position_variance_mm2: expected a finite"):
        KalmanSettings(process_position_variance_mm2=0.0)


def test_rejects_infinite_measurement_variance():
    with pytest.raises(FeedbackError, match="measurement_direction_variance: expected a finite"):
        KalmanSettings(measurement_direction_variance=math.inf)


def test_rejects_unknown_outlier_action():
    with pytest.raises(FeedbackError, match="outlier_action: expected one of"):
        GatingSettings(outlier_action="drop")


def test_rejects_bad_gate_probability():
    with pytest.raises(FeedbackError, match=r"mahalanobis_probability: expected a probability"):
        GatingSettings(mahalanobis_probability=1.0)


def test_rejects_coinciding_tip_and_base():
    with pytest.raises(FeedbackError, match="coincide"):
        measurement_from_segment([1.0, 2, 3], [1.0, 2, 3])


def test_rejects_tip_of_wrong_shape():
    with pytest.raises(FeedbackError, match=r"tip_rbf_mm: expected shape \(3,\)"):
        measurement_from_segment([1.0, 2], [1.0, 2, 3])


def test_rejects_zero_direction():
    with pytest.raises(FeedbackError, match="zero length"):
        normalised_direction([1.0, 2, 3, 0, 0, 0])


def test_tracker_rejects_half_a_start():
    with pytest.raises(FeedbackError, match="give both"):
        NeedleTracker(x=PLANNED)


def test_mahalanobis_test_can_be_turned_off_keeping_the_base_jump_check():
    s = KalmanSettings(gating=GatingSettings(enabled=True, mahalanobis_probability=None))
    outlier = PLANNED + np.array([30.0, 0.0, -25.0, 0.0, 0.0, 0.0])
    up = kalman_step(
        None, None, outlier, mode="reorientation", x_planned=PLANNED, settings=s, base_jump_mm=4.0
    )
    assert up.decision.action == "accepted" and up.decision.components == "position"
    assert up.decision.threshold_sq == math.inf
