"""Never a claim without a measurement (issue 19.1): the decision table with and without a
measurement, the 95 % bound, the reported plane's tolerance, and the loop on the twin with a
segmenter that finds nothing, a scanner that rounds its slice position and one that reports
another plane."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sunram_lab.errors import FeedbackError
from sunram_lab.feedback import policy as rules
from sunram_lab.feedback.needle import classical_segmenter
from sunram_lab.feedback.policy import LOOP_KALMAN, Evidence, LoopPolicy
from sunram_lab.procedure.intraop import run_loop
from sunram_lab.robot.kinematics import forward
from sunram_lab.robot.model import SUNRAM7
from sunram_lab.studies.path_execution import plan_execution
from sunram_lab.twin.devices import SimClock, SimulatedRobot, SimulatedScanner
from sunram_lab.world.realtime import rounded_plane
from sunram_lab.world.robot_error import ErrorDraw, RobotErrorModel, draw_errors
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import default_scene

SCENE = default_scene()
PATH, DISCRETE = plan_execution(scene=SCENE)
T_TRUE = np.linalg.inv(nominal_pcs_from_rbf())
POLICY = LoopPolicy()
SETUP = rules.loop_setup(
    DISCRETE.steps, PATH.entry_pose, PATH.q_target, T_TRUE, policy=POLICY,
    kalman=LOOP_KALMAN, model=SUNRAM7, plane_settings=None,
)  # fmt: skip
GOAL = SETUP.steps[-1]
ON_TARGET = np.r_[SETUP.target_tip, SETUP.target_dir]


def _decide(evidence, estimate=ON_TARGET, policy=POLICY, **kw):
    args = dict(
        steps=GOAL, at_target=True, depth_mm=40.0, estimate=estimate, offset=np.zeros(3),
        measured=True, stage=4, previous={}, final_offset=np.zeros(3), adjustments=0,
        reinsertions=0, setup=SETUP, policy=policy, evidence=evidence,
    )  # fmt: skip
    args.update(kw)
    return rules.decide(**args)


def _lateral(mm):
    a = np.cross(SETUP.target_dir, [1.0, 0.0, 0.0])
    return mm * a / np.linalg.norm(a)


# -- the decision table -------------------------------------------------------------------------


def test_a_prediction_on_the_target_never_stops_it_looks_again_widens_then_holds():
    # the estimate is the plan itself (nothing segmented): 0 mm from the target, and no claim
    for ev, want in (
        (None, "reimage"),
        (Evidence(), "reimage"),
        (Evidence(reimages=POLICY.max_reimages), "widen"),
        (Evidence(reimages=POLICY.max_reimages, widened=True), "hold"),
    ):
        d = _decide(ev, measured=False)
        assert (d.action, d.verified, d.change) == (want, False, None)
    # without a widened search: re-image, then hold
    narrow = LoopPolicy(widen_offsets_mm=())
    assert _decide(Evidence(reimages=2), policy=narrow).action == "hold"


def test_a_prediction_far_off_the_target_neither_corrects_nor_reinserts_on_it():
    far = np.r_[SETUP.target_tip + _lateral(6.0), SETUP.target_dir]
    assert _decide(None, estimate=far, measured=False).action == "reimage"
    # the same estimate measured in both slices: a re-insertion (or a correction), as before
    measured = Evidence(2, 2, 6.0 + 1.0)
    assert _decide(measured, estimate=far, offset=_lateral(6.0)).action in ("reinsert", "adjust")


def test_stop_needs_both_slices_and_the_bound_under_the_tolerance():
    near = np.r_[SETUP.target_tip + _lateral(0.2), SETUP.target_dir]
    tol = POLICY.verify_tolerance_mm
    both = _decide(Evidence(2, 2, tol - 0.1), estimate=near)
    assert both.action == "stop" and both.verified and both.bound_mm == tol - 0.1
    assert rules.outcome_of(both.action) == "at_target_verified"
    for ev in (
        Evidence(4, 0, 0.5),  # only the first slice: its offset across itself is not measured
        Evidence(0, 4, 0.5),  # only the cross slice
        Evidence(2, 2, tol),  # the bound at the tolerance: not under it
    ):
        d = _decide(ev, estimate=near)
        assert d.action == "reimage" and not d.verified
        assert rules.outcome_of(d.action) == "unverified"


def test_found_in_both_slices_but_the_bound_short_corrects_nearer_rather_than_widening():
    # within the stop tolerance, seen in both slices, the re-imaging spent: the bound is held
    # up by the error itself, so one bounded correction brings the tip nearer
    near = np.r_[SETUP.target_tip + _lateral(0.55), SETUP.target_dir]
    short = Evidence(4, 4, 1.6, reimages=POLICY.max_reimages)
    d = _decide(short, estimate=near, depth_mm=20.0)
    assert d.action == "adjust" and np.any(d.change) and not d.verified
    # no correction left: a re-insertion while one is left (the error holds the bound up), then
    # it holds (a widened search finds nothing new for a needle it sees)
    kw = dict(estimate=near, depth_mm=20.0, adjustments=POLICY.max_final_adjustments)
    assert _decide(short, **kw).action == "reinsert"
    assert _decide(short, reinsertions=POLICY.max_reinsertions, **kw).action == "hold"
    held = LoopPolicy(reinsert_unverified=False)
    assert _decide(short, policy=held, **kw).action == "hold"
    # a bound held up by its spread, not the error: no re-aim takes that away, it holds
    wide = Evidence(4, 4, 0.55 + POLICY.verify_tolerance_mm + 0.1, reimages=POLICY.max_reimages)
    assert _decide(wide, **kw).action == "hold"
    # a slice that has not found the needle: the widened search, not a correction
    lost = Evidence(4, 0, 1.6, reimages=POLICY.max_reimages)
    assert _decide(lost, estimate=near, depth_mm=20.0).action == "widen"


def test_nothing_left_to_correct_stops_only_verified():
    # deep enough that J1-J4 cannot move in tissue; no re-insertion left
    est = np.r_[SETUP.target_tip + _lateral(1.0), SETUP.target_dir]
    deep = POLICY.no_correction_depth_mm
    kw = dict(estimate=est, depth_mm=deep, reinsertions=POLICY.max_reinsertions,
              adjustments=POLICY.max_final_adjustments)  # fmt: skip
    assert _decide(Evidence(3, 3, 1.4), **kw).action == "stop"
    spent = Evidence(3, 3, 1.9, reimages=POLICY.max_reimages, widened=True)
    assert _decide(spent, **kw).action == "hold"


def test_outcomes_and_looks_are_named():
    assert rules.OUTCOMES == ("at_target_verified", "unverified", "aborted")
    assert rules.outcome_of("hold") == rules.outcome_of("reinsert") == "unverified"
    assert rules.look_frames(None, POLICY) == POLICY.final_frames - 1
    assert rules.look_frames("reimage", POLICY) == POLICY.final_frames
    assert rules.look_frames("widen", POLICY) == 2 * len(POLICY.widen_offsets_mm)
    with pytest.raises(FeedbackError, match="look"):
        rules.look_frames("sideways", POLICY)


@pytest.mark.parametrize(
    "field, value",
    [("verify_tolerance_mm", 0.0), ("max_reimages", -1), ("widen_offsets_mm", (0.0,)),
     ("widen_offsets_mm", [5.0]), ("plane_tolerance_mm", -0.1), ("plane_tolerance_deg", 0.0)],
)  # fmt: skip
def test_policy_refuses_bad_outcome_settings(field, value):
    with pytest.raises(FeedbackError, match=field):
        LoopPolicy(**{field: value})


def test_widened_search_shifts_both_slices_across_themselves():
    plane_a, _ = rules.frame_request(GOAL, np.zeros(3), 40.0, SETUP, POLICY)
    x = ON_TARGET
    o = POLICY.widen_offsets_mm
    for i in range(rules.look_frames("widen", POLICY)):
        plane, in_a, _ = rules.look_plane("widen", i, [], plane_a, x, SETUP, POLICY)
        shift = plane.centre_pcs_mm - plane_a.centre_pcs_mm
        if in_a:  # the first slice moved along its normal by the offset
            np.testing.assert_allclose(plane.normal, plane_a.normal)
            assert shift @ plane_a.normal == pytest.approx(o[i // 2])
        else:  # the cross slice (normal = the first's phase) moved along the first's phase
            np.testing.assert_allclose(plane.normal, plane_a.phase)
            tip_pcs = SETUP.pcs_from_rbf[:3, :3] @ x[:3] + SETUP.pcs_from_rbf[:3, 3]
            assert (plane.centre_pcs_mm - tip_pcs) @ plane_a.phase == pytest.approx(o[i // 2])


# -- the 95 % bound -----------------------------------------------------------------------------


def test_the_bound_covers_95_percent_of_the_true_tips_near_and_far_from_the_target():
    rng = np.random.default_rng(7)
    target = np.zeros(3)
    for e_mm in (0.0, 0.3, 1.0, 3.0):
        a = rng.normal(size=(3, 3))
        P = a @ a.T * 0.1 + np.eye(3) * 0.02  # anisotropic
        P6 = np.eye(6)
        P6[:3, :3] = P
        estimate = np.r_[e_mm * rng.normal(size=3) / math.sqrt(3), 0, 0, 1]
        bound = rules.tip_bound_mm(estimate, P6, target)
        tips = rng.multivariate_normal(estimate[:3], P, size=20000)
        covered = np.mean(np.linalg.norm(tips - target, axis=1) <= bound)
        assert covered >= 0.95, (e_mm, covered)
    # at the target with an isotropic P it is the chi quantile of 3 degrees of freedom: 2.80 σ
    # (the bound along the error, 1.96 σ, would cover 72 % there)
    iso = np.eye(6) * 0.25
    assert rules.tip_bound_mm(np.r_[target, 0, 0, 1], iso, target) == pytest.approx(
        math.sqrt(7.8147) * 0.5, rel=1e-4
    )


# -- the reported plane -------------------------------------------------------------------------


class _Frame:
    def __init__(self, plane, acquired_s=10.0):
        self.plane, self.acquired_s = plane, acquired_s


def _turned(plane, deg):
    """``plane`` turned about its read axis by ``deg``."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    phase = c * plane.phase + s * plane.normal
    normal = np.cross(plane.read, phase)
    return dataclasses.replace(plane, phase=phase, normal=normal)


def test_a_reported_plane_within_the_tolerance_is_used_beyond_it_is_a_named_mismatch():
    plane, _ = rules.frame_request(GOAL, np.zeros(3), 40.0, SETUP, POLICY)
    ok = lambda p: rules.frame_check(_Frame(p), plane, 9.5, 10.2, POLICY)  # noqa: E731
    assert ok(rounded_plane(plane, 2)) is None  # 0.01 mm rounding: measured
    shifted = dataclasses.replace(plane, centre_pcs_mm=plane.centre_pcs_mm + 0.4 * plane.normal)
    assert ok(shifted) is None
    far = dataclasses.replace(plane, centre_pcs_mm=plane.centre_pcs_mm + 0.6 * plane.normal)
    assert ok(far) == "plane_mismatch"
    assert ok(_turned(plane, 0.4)) is None
    assert ok(_turned(plane, 0.6)) == "plane_mismatch"
    assert rules.frame_check(None, plane, 9.5, 10.2, POLICY) == "missing"
    assert rules.frame_check(_Frame(plane, 9.0), plane, 9.5, 10.2, POLICY) == "stale"
    assert rules.frame_check(_Frame(plane), plane, 9.5, 11.5, POLICY) == "too_old"
    np.testing.assert_array_equal(rules.LOST_COUNTS["plane_mismatch"], [1, 0, 1])
    dist, angle = rules.plane_mismatch(_turned(far, 0.6), plane)
    assert dist == pytest.approx(0.6) and angle == pytest.approx(0.6)


def test_rounded_plane_of_0_decimals_can_exceed_the_tolerance():
    # the tolerance is stated, not infinite: a position rounded to whole millimetres may be
    # up to sqrt(3)/2 mm off, beyond 0.5 mm
    plane, _ = rules.frame_request(GOAL, np.zeros(3), 40.0, SETUP, POLICY)
    moved = dataclasses.replace(plane, centre_pcs_mm=np.floor(plane.centre_pcs_mm) + 0.5)
    assert rules.plane_mismatch(rounded_plane(moved, 0), moved)[0] == pytest.approx(
        math.sqrt(3) / 2
    )


# -- the loop on the twin -----------------------------------------------------------------------


class _Counting:
    """A segmenter wrapper that counts its calls."""

    def __init__(self, segment):
        self.segment, self.calls = segment, 0

    def __call__(self, frame, hint=None):
        self.calls += 1
        return self.segment(frame, hint=hint)


def _nothing(frame, hint=None):
    return None


class _ElsewhereScanner(SimulatedScanner):
    """The twin's scanner that reports every frame's plane 1 mm along its normal."""

    def acquire(self, plane):
        f = super().acquire(plane)
        if f is None:
            return None
        moved = f.plane.centre_pcs_mm + 1.0 * f.plane.normal
        return dataclasses.replace(
            f, plane=dataclasses.replace(f.plane, centre_pcs_mm=moved), acquired_plane=f.plane
        )


def _run(errors, draw, segmenter, seed=0, scanner_cls=SimulatedScanner, **scanner_kw):
    clock = SimClock()
    robot = SimulatedRobot(SCENE, errors, draw, clock)
    scanner = scanner_cls(
        SCENE, T_TRUE, robot, clock, np.random.default_rng(seed), drop=0.1, **scanner_kw
    )
    result = run_loop(
        robot, scanner, segmenter, DISCRETE.steps, PATH.entry_pose, PATH.q_target, T_TRUE,
        clock=clock, policy=POLICY,
    )  # fmt: skip
    tip = robot.needle_at(clock()).tip_rbf_mm
    return result, float(np.linalg.norm(tip - forward(PATH.q_target)[0]))


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_a_segmenter_that_finds_nothing_never_ends_verified(seed):
    # the thesis robot's errors: the needle ends millimetres off, and the plan says 0 mm
    errors = RobotErrorModel.thesis()
    result, true_error = _run(errors, draw_errors(np.random.default_rng(seed)), _nothing, seed)
    decisions = [s.decision for s in result.stages]
    assert result.outcome == "unverified" and not result.verified
    assert decisions[-1] == "hold" and "stop" not in decisions
    assert {"reimage", "widen"} <= set(decisions)  # it looked again and wider before holding
    assert result.measured_stages == 0
    assert math.isfinite(result.estimate_bound_mm)
    assert result.estimate_bound_mm >= POLICY.verify_tolerance_mm
    assert true_error > 2.0  # the claim it does not make would have been false
    # and it says why it holds
    assert result.reason.startswith("the needle was not found in any frame at the target depth")
    assert "the widened search" in result.reason
    assert result.outcome_fields()["reason"] == result.reason


def test_a_perfect_plan_with_nothing_segmented_still_holds():
    # the worst case of the old rule: the prediction is exactly on the target
    result, _ = _run(RobotErrorModel(), ErrorDraw.nominal(), _nothing)
    assert result.estimated_error_mm < POLICY.target_tolerance_mm
    assert result.outcome == "unverified" and result.stages[-1].decision == "hold"


def test_a_scanner_that_rounds_its_slice_position_still_measures_and_verifies():
    seg = _Counting(classical_segmenter)
    result, true_error = _run(
        RobotErrorModel(j4_sag_steps=3.0), ErrorDraw.nominal(), seg, reported_plane_decimals=2
    )
    assert seg.calls > 0 and result.measured_stages >= len(result.stages) - 1
    assert result.outcome == "at_target_verified" and result.verified
    assert result.estimate_bound_mm < POLICY.verify_tolerance_mm
    assert true_error < POLICY.verify_tolerance_mm
    assert result.reason == ""


def test_a_reported_plane_beyond_the_tolerance_is_counted_and_never_used():
    seg = _Counting(classical_segmenter)
    result, _ = _run(
        RobotErrorModel(j4_sag_steps=3.0), ErrorDraw.nominal(), seg, scanner_cls=_ElsewhereScanner
    )
    assert seg.calls == 0  # no frame was segmented: every one was at another plane
    assert all(s.plane_mismatch > 0 for s in result.stages)
    assert all(s.plane_mismatch <= s.frames_discarded for s in result.stages)
    assert result.measured_stages == 0 and result.outcome == "unverified"
