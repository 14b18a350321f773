"""The closed loop's pure decisions (feedback.policy), each on its own: no robot, no scanner."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sunram_lab.errors import FeedbackError
from sunram_lab.feedback import policy as rules
from sunram_lab.feedback.aim import in_tissue_correction, tip_jacobian
from sunram_lab.feedback.policy import LOOP_KALMAN, LoopPolicy
from sunram_lab.feedback.scanplane import ScanPlane
from sunram_lab.robot.kinematics import forward
from sunram_lab.robot.model import SUNRAM7
from sunram_lab.studies.path_execution import plan_execution
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import default_scene

PATH, DISCRETE = plan_execution(scene=default_scene())
T_CAL = np.linalg.inv(nominal_pcs_from_rbf())
POLICY = LoopPolicy()


def _setup(policy=POLICY, plane_settings=None):
    return rules.loop_setup(
        DISCRETE.steps, PATH.entry_pose, PATH.q_target, T_CAL, policy=policy,
        kalman=LOOP_KALMAN, model=SUNRAM7, plane_settings=plane_settings,
    )  # fmt: skip


SETUP = _setup()
GOAL = SETUP.steps[-1]
AT_TARGET = np.r_[SETUP.target_tip, SETUP.target_dir]
#: the still needle found in both slices, its 95 % bound well under the tolerance (the decision
#: table's measured rows; tests/feedback/test_outcome.py has the rest)
MEASURED = rules.Evidence(in_plane=2, cross=2, bound_mm=0.8)


def _decide(**kw):
    args = dict(
        steps=GOAL, at_target=True, depth_mm=40.0, estimate=AT_TARGET,
        offset=np.zeros(3), measured=True, stage=4, previous={}, final_offset=np.zeros(3),
        adjustments=0, reinsertions=0, setup=SETUP, policy=POLICY,
        evidence=MEASURED,
    )  # fmt: skip
    args.update(kw)
    return rules.decide(**args)


def _lateral(mm):
    """A (3,) offset of ``mm`` across the planned needle."""
    d = SETUP.target_dir
    a = np.cross(d, [1.0, 0.0, 0.0])
    return mm * a / np.linalg.norm(a)


# -- the decision table -------------------------------------------------------------------------


def test_at_the_target_within_the_tolerance_stops():
    est = np.r_[SETUP.target_tip + _lateral(0.3), SETUP.target_dir]
    d = _decide(estimate=est)
    assert d.action == "stop" and d.change is None
    assert d.tip_error_mm == pytest.approx(0.3) and d.lateral_error_mm == pytest.approx(0.3)


def test_at_the_target_a_correctable_error_is_one_bounded_correction_computed_once():
    J = tip_jacobian(GOAL)
    planted = np.array([1, -1, 1, 0, 3])
    est = np.r_[SETUP.target_tip - J @ planted, SETUP.target_dir]
    d = _decide(estimate=est)
    assert d.action == "adjust"
    # the change is the first of the chain correction_plan computes, the one in_tissue_correction
    # gives for the whole error at the bound of this depth
    bound = POLICY.correction_bound_steps(40.0 + POLICY.max_final_adjustment_mm, SUNRAM7)
    change, _ = in_tissue_correction(
        GOAL, J @ planted, bound, SETUP.tissue_sign, max_j5_steps=int(5.0 / SETUP.j5_step)
    )
    np.testing.assert_array_equal(d.change, change)
    np.testing.assert_array_equal(d.change, planted)
    assert np.all(np.abs(d.change[:4]) <= bound)


def test_at_the_target_an_error_the_corrections_cannot_reach_reinserts():
    # this deep the bound is zero: J1-J4 cannot move in tissue, a lateral error stays
    offset, deep = _lateral(3.0), POLICY.no_correction_depth_mm
    est = np.r_[SETUP.target_tip + offset, SETUP.target_dir]
    d = _decide(estimate=est, offset=offset, depth_mm=deep)
    assert d.action == "reinsert" and d.change is None
    np.testing.assert_array_equal(d.final_offset, offset)
    # no re-insertion left and nothing the bounded corrections can move: the bound is at least
    # the 3 mm error, not verified, so the loop looks again and then holds, never "stop"
    off = rules.Evidence(2, 2, 3.0 + 0.8)
    out = _decide(estimate=est, depth_mm=deep, reinsertions=POLICY.max_reinsertions,
                  evidence=off)  # fmt: skip
    assert out.action == "reimage" and out.change is None and not out.verified
    spent = rules.Evidence(2, 2, 3.8, reimages=POLICY.max_reimages, widened=True)
    last = _decide(estimate=est, depth_mm=deep, reinsertions=POLICY.max_reinsertions,
                   adjustments=POLICY.max_final_adjustments, evidence=spent)  # fmt: skip
    assert last.action == "hold"


def test_before_the_target_the_first_insertion_aborts_only_far_off_the_planned_line():
    near, far = _lateral(POLICY.first_insertion_abort_mm - 1.0), _lateral(25.0)
    kept = np.array([1.0, 2.0, 3.0])
    d = _decide(at_target=False, stage=1, offset=near, final_offset=kept)
    assert d.action == "advance"
    np.testing.assert_array_equal(d.final_offset, kept)
    d = _decide(at_target=False, stage=1, offset=far, final_offset=kept)
    assert d.action == "reinsert"
    np.testing.assert_allclose(d.final_offset, far)  # the target-depth offset predicted
    # a stage without a measurement compares nothing
    assert _decide(at_target=False, stage=1, offset=far, measured=False).action == "advance"


def test_before_the_target_a_reinsertion_compares_with_the_last_insertion_at_that_stage():
    previous = {1: _lateral(5.0), -1: np.array([0.0, 0.0, 2.0])}
    same = _decide(at_target=False, stage=1, offset=_lateral(5.0) + _lateral(9.0),
                   previous=previous, reinsertions=1)  # fmt: skip
    assert same.action == "advance"
    changed = _decide(at_target=False, stage=1, offset=_lateral(5.0) + _lateral(11.0),
                      previous=previous, reinsertions=1)  # fmt: skip
    assert changed.action == "reinsert"
    np.testing.assert_allclose(changed.final_offset, previous[-1] + _lateral(11.0))
    # a stage the last insertion did not measure compares nothing
    assert _decide(at_target=False, stage=2, offset=_lateral(30.0), previous=previous,
                   reinsertions=1).action == "advance"  # fmt: skip


def test_decide_changes_none_of_its_inputs():
    offset, previous, est = _lateral(6.0), {1: _lateral(1.0)}, AT_TARGET.copy()
    copies = offset.copy(), {k: v.copy() for k, v in previous.items()}, est.copy(), GOAL.copy()
    _decide(estimate=est + np.r_[offset, 0, 0, 0], offset=offset, previous=previous)
    np.testing.assert_array_equal(offset, copies[0])
    assert previous.keys() == copies[1].keys()
    np.testing.assert_array_equal(est, copies[2])
    np.testing.assert_array_equal(GOAL, copies[3])


# -- the in-tissue correction and its bound -----------------------------------------------------


def test_correction_plan_chains_the_corrections_left_within_the_bound():
    err = _lateral(3.0) + 2.0 * SETUP.target_dir
    none, residual = rules.correction_plan(GOAL, err, 0, 40.0, SETUP, POLICY)
    assert none is None
    np.testing.assert_array_equal(residual, err)
    first, one = rules.correction_plan(GOAL, err, 1, 40.0, SETUP, POLICY)
    again, three = rules.correction_plan(GOAL, err, 3, 40.0, SETUP, POLICY)
    np.testing.assert_array_equal(first, again)  # the first of the chain is the one sent
    assert np.linalg.norm(three) <= np.linalg.norm(one) <= np.linalg.norm(err)
    bound = POLICY.correction_bound_steps(45.0, SUNRAM7)
    assert np.all(np.abs(first[:4]) <= bound)
    # deeper, the bound is zero: only J5 moves
    deep, _ = rules.correction_plan(GOAL, err, 1, POLICY.no_correction_depth_mm, SETUP, POLICY)
    assert not np.any(deep[:4])


def test_clip_setpoint_keeps_the_limits_and_the_in_tissue_bound():
    current = GOAL.copy()
    far = current + np.array([40, -40, 40, 40, 0])
    req, s, in_tissue, bound = rules.clip_setpoint(current, far, 30.0, 30.0, POLICY, SUNRAM7)
    np.testing.assert_array_equal(req, far)
    assert in_tissue and bound == pytest.approx(POLICY.correction_bound_rad(30.0))
    np.testing.assert_array_equal(
        np.abs(s[:4] - current[:4]), POLICY.correction_bound_steps(30.0, SUNRAM7)
    )
    req, s, in_tissue, bound = rules.clip_setpoint(None, SUNRAM7.step_upper + 5, 0.0, 0.0,
                                                   POLICY, SUNRAM7)  # fmt: skip
    assert not in_tissue and bound == math.inf
    np.testing.assert_array_equal(s, SUNRAM7.step_upper)


# -- set-points ---------------------------------------------------------------------------------


def _stage_depths(policy):
    entry = np.r_[GOAL[:4], SETUP.steps[PATH.entry_pose][4]]
    current, depth, stage, depths = entry.copy(), 0.0, 0, []
    while (nxt := rules.stage_setpoint(current, GOAL, entry, depth, stage, policy, SUNRAM7)):
        current, depth, stage = nxt[0], nxt[1], stage + 1
        depths.append(depth)
        np.testing.assert_array_equal(current[:4], GOAL[:4])
    assert current[4] == GOAL[4]
    return np.array(depths)


def test_stage_setpoints_go_first_feedback_depth_then_stages_to_the_goal_exactly():
    depths = _stage_depths(POLICY)
    assert POLICY.final_look_mm == 0.0  # measured, not kept (LoopPolicy's docstring)
    assert depths[0] == POLICY.first_feedback_depth_mm
    assert np.all(np.diff(depths[:-1]) == POLICY.stage_mm)
    assert np.diff(depths)[-1] <= POLICY.stage_mm


def test_the_last_stage_looks_final_look_mm_before_the_goal():
    look = dataclasses.replace(POLICY, final_look_mm=5.0)
    policy = dataclasses.replace(look, stage_mm=15.0)  # a last stage of 7 mm on this path
    plain = _stage_depths(dataclasses.replace(policy, final_look_mm=0.0))
    depths = _stage_depths(policy)
    assert plain[-1] - plain[-2] > look.final_look_mm + 1.0  # so this path gets a look
    np.testing.assert_array_equal(depths[:-2], plain[:-1])  # the stages before are the same
    assert depths[-1] == plain[-1]
    assert depths[-1] - depths[-2] == pytest.approx(look.final_look_mm, abs=0.5 * 0.604)
    # a last stage no more than 1 mm longer than the look is not split
    np.testing.assert_array_equal(_stage_depths(look), _stage_depths(POLICY))
    with pytest.raises(FeedbackError, match="final_look_mm"):
        dataclasses.replace(POLICY, final_look_mm=-1.0)


def test_reorientation_ends_every_joint_from_the_side_the_plan_approached():
    approach = np.array([1.0, -1.0, 1.0, 0.0])
    entry = np.array([100, 100, 100, 100, 50])
    current = np.array([110, 90, 90, 120, 10])  # J1 and J2 must come back against their side
    sps = rules.reorient_setpoints(current, entry, approach, POLICY)
    assert len(sps) == 3
    over = sps[0][0]
    np.testing.assert_array_equal(over[:4], [100 - 8, 100 + 8, 100, 100])
    np.testing.assert_array_equal(sps[1][0][:4], entry[:4])
    assert sps[1][0][4] == current[4]  # J5 stays retracted while J1-J4 move
    np.testing.assert_array_equal(sps[2][0], entry)
    assert [sp[1:] for sp in sps] == [(-10.0, -10.0), (-10.0, -10.0), (-10.0, 0.0)]
    # from the plan's side: no overshoot
    from_the_side = np.array([90, 110, 90, 90, 10])
    assert len(rules.reorient_setpoints(from_the_side, entry, approach, POLICY)) == 2


def test_retract_goes_the_clearance_behind_the_entry():
    back = rules.retract_setpoint(GOAL, 40.0, POLICY, SUNRAM7)
    np.testing.assert_array_equal(back[:4], GOAL[:4])
    assert SUNRAM7.q_from_steps(back)[4] <= 40.0 - POLICY.retract_clearance_mm


# -- frames -------------------------------------------------------------------------------------


def test_expected_offset_follows_the_last_insertion_moved_by_this_ones_change():
    a, b, c = np.array([1.0, 0, 0]), np.array([0, 2.0, 0]), np.array([0, 0, 3.0])
    np.testing.assert_array_equal(rules.expected_offset(2, 0, a, {}, {}), a)
    np.testing.assert_array_equal(rules.expected_offset(2, 0, a, {2: b}, {}), b)
    np.testing.assert_array_equal(rules.expected_offset(2, 0, a, {1: c, 2: b}, {1: c + a}), b + a)
    np.testing.assert_array_equal(rules.expected_offset(2, 1, a, {2: b}, {}), a)  # corrected


class _Frame:
    def __init__(self, plane, acquired_s):
        self.plane, self.acquired_s = plane, acquired_s


def test_a_frame_is_used_only_after_the_command_at_the_plane_and_fresh():
    plane, _ = rules.frame_request(GOAL, np.zeros(3), 40.0, SETUP, POLICY)
    other = rules.cross_plane(plane, SETUP.target_tip + 5.0, SETUP)
    assert rules.frame_usable(_Frame(plane, 10.0), plane, 9.5, 10.2, POLICY)
    assert not rules.frame_usable(_Frame(plane, 9.0), plane, 9.5, 10.2, POLICY)  # before
    assert not rules.frame_usable(_Frame(other, 10.0), plane, 9.5, 10.2, POLICY)  # elsewhere
    assert not rules.frame_usable(_Frame(plane, 10.0), plane, 9.5, 11.5, POLICY)  # stale


def test_the_requested_slice_holds_the_expected_needle_and_the_hint_is_its_pixels():
    offset = np.array([1.0, -2.0, 0.5])
    plane, (hint_tip, hint_base) = rules.frame_request(GOAL, offset, 40.0, SETUP, POLICY)
    tip, d = forward(SUNRAM7.q_from_steps(GOAL))
    pcs = np.linalg.inv(T_CAL)
    for point in (tip + offset, tip + offset - 40.0 * d):
        p = pcs[:3, :3] @ point + pcs[:3, 3]
        assert abs((p - plane.centre_pcs_mm) @ plane.normal) < 1e-6
    assert np.linalg.norm(np.subtract(hint_tip, hint_base)) > 10
    cross = rules.cross_plane(plane, tip + offset, SETUP)
    assert abs(cross.normal @ plane.normal) < 1e-9 and isinstance(cross, ScanPlane)


def test_still_estimate_takes_each_component_from_the_slice_that_holds_it():
    plane, _ = rules.frame_request(GOAL, np.zeros(3), 40.0, SETUP, POLICY)
    x = np.r_[SETUP.target_tip, SETUP.target_dir]
    n_a = T_CAL[:3, :3] @ plane.normal  # across the first slice, in RBF
    p_a = T_CAL[:3, :3] @ plane.phase  # across the needle in the first slice
    tip, base = x[:3], x[:3] - 20.0 * x[3:]
    in_a = (tip + 1.5 * p_a, base + 1.5 * p_a)  # the first slice sees the in-plane offset
    in_b = (tip + 2.0 * n_a + 9.0 * p_a, base + 2.0 * n_a)  # the cross one the other
    est = rules.still_estimate([(in_a, True), (in_b, False)], plane, x, SETUP)
    np.testing.assert_allclose((est[:3] - tip) @ p_a, 1.5, atol=1e-9)
    np.testing.assert_allclose((est[:3] - tip) @ n_a, 2.0, atol=1e-9)
    np.testing.assert_allclose(rules.still_estimate([], plane, x, SETUP), x, atol=1e-12)


# -- the filter's inputs ------------------------------------------------------------------------


def test_filter_inputs_reorient_first_then_carry_the_command_history():
    first = rules.filter_inputs(False, GOAL, GOAL, np.array([0, 1.0, 0]), None, SETUP, POLICY)
    tip, d = forward(SUNRAM7.q_from_steps(GOAL))
    assert first["mode"] == "reorientation" and first["settings"] is LOOP_KALMAN
    np.testing.assert_allclose(first["x_planned"], np.r_[tip + [0, 1.0, 0], d])
    moved = GOAL + np.array([0, 0, 1, 0, 20])
    z = (tip, tip - 20.0 * d)
    later = rules.filter_inputs(True, GOAL, moved, np.zeros(3), z, SETUP, POLICY)
    assert later["mode"] == "insertion"
    assert later["advance_mm"] == pytest.approx(20 * SUNRAM7.step_size[4])
    t1, d1 = forward(SUNRAM7.q_from_steps(moved))
    np.testing.assert_allclose(later["control"], np.r_[t1 - tip - later["advance_mm"] * d1, d1 - d])
    # a 20 mm chord's direction variance: 2 σ² / L²
    var = later["settings"].measurement_direction_variance
    assert var == pytest.approx(2 * 0.5**2 / 20.0**2)


# -- the re-aim ---------------------------------------------------------------------------------


def test_reaim_puts_the_nominal_tip_where_the_measured_offset_is_undone():
    entry = np.r_[GOAL[:4], GOAL[4] - SETUP.depth_steps]
    b = np.array([1.5, -1.0, 0.5])
    goal = rules.reaim(GOAL, entry, b, SETUP, POLICY)
    tip, d = forward(SUNRAM7.q_from_steps(goal))
    assert np.linalg.norm(tip - (SETUP.target_tip - b)) <= POLICY.aim_tip_tolerance_mm + 1e-9
    angle = math.degrees(math.acos(min(1.0, float(d @ SETUP.target_dir))))
    assert angle <= POLICY.max_aim_angle_deg
    assert np.all(goal >= SUNRAM7.step_lower) and np.all(goal <= SUNRAM7.step_upper)


def test_a_re_aim_leaves_j5_travel_for_the_steps_it_misses_in_tissue():
    # a tip the plan's direction reaches only one step short of J5's limit: a re-aim there could
    # not deepen the needle when it falls short (thesis preset, seeds 1066, 1132: J5 at 24 of 24)
    deep = np.r_[GOAL[:4], SUNRAM7.step_upper[4] - 1]
    tip, _ = forward(SUNRAM7.q_from_steps(deep))
    reserve = int(math.ceil(POLICY.aim_j5_reserve_mm / SETUP.j5_step))
    steps = rules.aim_steps(tip, deep, SETUP, POLICY)
    reached, d = forward(SUNRAM7.q_from_steps(steps))
    assert steps[4] <= SUNRAM7.step_upper[4] - reserve
    assert np.linalg.norm(reached - tip) <= POLICY.aim_tip_tolerance_mm
    angle = math.degrees(math.acos(min(1.0, float(d @ SETUP.target_dir))))
    assert angle <= POLICY.max_aim_angle_deg
    # without the reserve the plan's own direction is kept, J5 where the tip needs it
    none = rules.aim_steps(tip, deep, SETUP, LoopPolicy(aim_j5_reserve_mm=0.0))
    np.testing.assert_array_equal(none, deep)
    with pytest.raises(FeedbackError, match="aim_j5_reserve_mm"):
        LoopPolicy(aim_j5_reserve_mm=-1.0)


# -- the inputs ---------------------------------------------------------------------------------


def test_plane_settings_refuse_a_key_the_slice_does_not_take():
    with pytest.raises(FeedbackError, match=r"plane_settings: unknown keys \['model'\]"):
        _setup(plane_settings={"model": SUNRAM7, "fov_mm": (300.0, 300.0)})
    ok = _setup(plane_settings={"fov_mm": (200.0, 200.0), "prefer": "axial"})
    assert ok.plane_kw == {"fov_mm": (200.0, 200.0), "prefer": "axial"}


def test_an_unverified_loop_says_why_it_holds():
    at_limit = np.r_[GOAL[:4], SUNRAM7.step_upper[4]]
    short = np.r_[SETUP.target_tip - 2.0 * SETUP.target_dir, SETUP.target_dir]
    ev = rules.Evidence(in_plane=2, cross=2, bound_mm=3.1, reimages=2)
    why = rules.unverified_reason(ev, at_limit, short, 3, SETUP, POLICY)
    assert "J5 is at its travel limit with the tip 2.0 mm short of the target" in why
    assert "the tip is estimated 2.0 mm from the target, its 95 % bound 3.1 mm over the 1.5" in why
    assert "all 3 re-insertions were used" in why
    # J5 with travel left, one slice only, re-insertions left: none of those words
    one = rules.Evidence(in_plane=3, cross=0, bound_mm=2.0, reimages=2, widened=True)
    why = rules.unverified_reason(one, GOAL, short, 1, SETUP, POLICY)
    assert why.startswith("the tip was found in the first slice only")
    assert "J5" not in why and "re-insertions" not in why
    nothing = rules.unverified_reason(rules.Evidence(reimages=2, widened=True), GOAL, short, 0,
                                      SETUP, POLICY)
    assert nothing == ("the needle was not found in any frame at the target depth (after 2 "
                       "re-imaging round(s), the widened search)")
    # each reason names its cause (the words the notebook's table groups by)
    assert rules.unverified_cause(nothing) == "needle not found at the target depth"
    assert rules.unverified_cause(why) == "tip found in one slice only"
    limit = rules.unverified_reason(ev, at_limit, short, 3, SETUP, POLICY)
    assert rules.unverified_cause(limit) == "J5 at its travel limit, the tip short"
    bound = rules.unverified_reason(ev, GOAL, short, 1, SETUP, POLICY)
    assert rules.unverified_cause(bound) == "tip measured, its 95 % bound over the tolerance"
    assert rules.unverified_cause("open loop: nothing was measured") == "other"
