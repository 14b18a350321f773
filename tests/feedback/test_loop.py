"""The closed loop (procedure.intraop) on the twin's robot and scanner (twin.devices)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sunram_lab.errors import ControllerError, FeedbackError
from sunram_lab.feedback.aim import (
    aim_by_jacobian,
    in_tissue_correction,
    joint_offset_from_estimate,
    tip_jacobian,
)
from sunram_lab.feedback.needle import classical_segmenter
from sunram_lab.feedback.policy import LoopPolicy
from sunram_lab.procedure.intraop import run_loop
from sunram_lab.robot.kinematics import forward
from sunram_lab.robot.model import SUNRAM7
from sunram_lab.studies.path_execution import plan_execution
from sunram_lab.twin.devices import SimClock, SimulatedRobot, SimulatedScanner
from sunram_lab.world.robot_error import ErrorDraw, RobotErrorModel, draw_errors
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import default_scene

SCENE = default_scene()
PLAN = plan_execution(scene=SCENE)
T_TRUE = np.linalg.inv(nominal_pcs_from_rbf())


class RecordingRobot(SimulatedRobot):
    """The twin's robot that also fails the test on any set-point outside the limits."""

    def move_to(self, steps):
        s = np.asarray(steps)
        assert np.all(s >= SUNRAM7.step_lower) and np.all(s <= SUNRAM7.step_upper), s
        return super().move_to(steps)


def _run(errors, draw, seed=0, drop=0.0, policy=None):
    policy = LoopPolicy() if policy is None else policy
    path, discrete = PLAN
    clock = SimClock()
    robot = RecordingRobot(SCENE, errors, draw, clock)
    scanner = SimulatedScanner(SCENE, T_TRUE, robot, clock, np.random.default_rng(seed), drop=drop)
    result = run_loop(
        robot,
        scanner,
        classical_segmenter,
        discrete.steps,
        path.entry_pose,
        path.q_target,
        T_TRUE,
        clock=clock,
        policy=policy,
    )
    return result, robot, scanner, clock


def _true_tip_error(robot, clock):
    target = forward(PLAN[0].q_target)[0]
    return float(np.linalg.norm(robot.needle_at(clock()).tip_rbf_mm - target))


def _check_bound(result, policy):
    prev = None
    for c in result.commands:
        if prev is not None and c.in_tissue:
            change = np.abs(c.steps[:4] - prev[:4]) * SUNRAM7.step_size[:4]
            assert np.all(change <= c.bound_rad + 1e-12), (c.kind, change, c.bound_rad)
            depth = max(c.depth_mm, 0.0)
            assert c.bound_rad <= policy.correction_bound_rad(depth) + 1e-12
        prev = c.steps


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    sag=st.floats(0.0, 6.0),
    shortfall=st.floats(0.0, 8.0),
    deflection=st.floats(0.0, 6.0),
    seed=st.integers(0, 2**16),
)
def test_loop_never_commands_outside_the_limits_nor_beyond_its_bound(
    sag, shortfall, deflection, seed
):
    errors = RobotErrorModel(
        zero_offset_steps=0.5,
        j4_sag_steps=sag,
        j3_shortfall_steps=shortfall,
        deflection_mm_at_50mm=deflection,
        missed_step_rate=0.02,
    )
    policy = LoopPolicy()
    result, robot, _, _ = _run(errors, draw_errors(np.random.default_rng(seed)), seed, 0.1, policy)
    steps = result.steps
    assert np.all(steps >= SUNRAM7.step_lower) and np.all(steps <= SUNRAM7.step_upper)
    assert np.all(SUNRAM7.within_limits(SUNRAM7.q_from_steps(np.array(robot.sent))))
    _check_bound(result, policy)


def test_a_perfect_robot_reaches_the_target():
    result, robot, _, clock = _run(RobotErrorModel(), ErrorDraw.nominal())
    assert _true_tip_error(robot, clock) < 1.0
    assert result.stages[-1].decision == "stop"


def test_every_other_frame_dropped_still_converges():
    errors = RobotErrorModel(j4_sag_steps=3.0)
    result, robot, scanner, clock = _run(errors, ErrorDraw.nominal(), drop=lambda k: k % 2 == 1)
    assert scanner.dropped > 0
    assert all(s.measured for s in result.stages)
    assert _true_tip_error(robot, clock) < 1.5


def test_late_frames_are_never_used_as_current():
    result, robot, scanner, _ = _run(RobotErrorModel(j4_sag_steps=3.0), ErrorDraw.nominal())
    # with 150-350 ms latency at 30 Hz the first frames after each move were acquired before it
    assert sum(s.frames_discarded for s in result.stages) >= len(result.stages)
    assert scanner.rendered <= scanner.delivered


def test_no_frame_at_all_goes_on_with_the_prediction():
    result, _, _, _ = _run(RobotErrorModel(), ErrorDraw.nominal(), drop=1.0)
    assert not any(s.measured for s in result.stages)
    assert all(s.action == "no measurement" for s in result.stages)


def test_correction_bound_shrinks_with_depth():
    p = LoopPolicy(max_correction_deg_at_entry=2.0, no_correction_depth_mm=50.0)
    assert p.correction_bound_rad(-5.0) == pytest.approx(math.radians(2.0))
    assert p.correction_bound_rad(25.0) == pytest.approx(math.radians(1.0))
    assert p.correction_bound_rad(60.0) == 0.0


def test_joint_offset_recovers_a_planted_offset():
    q = PLAN[1].q[-1]
    planted = np.array([0.002, -0.004, 0.01, 0.02, 0.5])
    x = np.concatenate(forward(q + planted))
    delta = joint_offset_from_estimate(q, x, P=np.diag([1e-4] * 3 + [1e-8] * 3))
    np.testing.assert_allclose(forward(q + delta)[0], x[:3], atol=1e-4)


def _approach(discrete, entry_pose):
    moved = np.sign(np.diff(discrete.steps[: entry_pose + 1, :4], axis=0))
    return [next((m for m in moved[::-1, j] if m != 0), 0) for j in range(4)]


def test_thesis_preset_converges_with_one_side_for_every_setpoint():
    path, discrete = PLAN
    errors = RobotErrorModel.thesis()
    result, robot, _, clock = _run(errors, draw_errors(np.random.default_rng(3)), seed=3, drop=0.1)
    # open loop this path misses by about the thesis's 8.8 mm; closed, well under 1.5 mm
    assert _true_tip_error(robot, clock) < 1.5
    assert 1 <= result.reinsertions <= 2
    approach = _approach(discrete, path.entry_pose)
    prev = None
    last_move = list(approach)
    for c in result.commands:
        if prev is not None:
            move = np.sign(c.steps[:4] - prev[:4])
            if c.in_tissue:
                # J3 never turns back in tissue (its shortfall would flip)
                assert move[2] in (0, approach[2]), c
                # and every insertion starts with each joint's last move from the plan's side
                assert all(last_move[j] in (0, approach[j]) for j in range(4)), (c, last_move)
            for j in range(4):
                if move[j] != 0:
                    last_move[j] = move[j]
        prev = c.steps


def test_in_tissue_correction_keeps_the_bound_and_the_side():
    steps = PLAN[1].steps[-1]
    J = tip_jacobian(steps)
    planted = np.array([3, -1, 1, -1, 2])
    error = J @ planted
    bound = np.array([4, 2, 1, 1])
    change, residual = in_tissue_correction(
        steps, error, bound, np.array([np.nan, np.nan, 1.0, np.nan]), max_j5_steps=8
    )
    assert np.all(np.abs(change[:4]) <= bound) and change[2] >= 0
    np.testing.assert_array_equal(change, planted)
    assert np.linalg.norm(residual) < 1e-9
    # J3 may not turn back: the same error asked with J3 only negative gets no J3 at all
    change, residual = in_tissue_correction(
        steps, error, bound, np.array([np.nan, np.nan, -1.0, np.nan]), max_j5_steps=8
    )
    assert change[2] <= 0 and np.all(np.abs(change[:4]) <= bound)
    assert np.linalg.norm(residual) < np.linalg.norm(error)


def test_aim_by_jacobian_reaches_a_shifted_tip():
    steps = PLAN[1].steps[-1]
    tip = forward(SUNRAM7.q_from_steps(steps))[0]
    aim = tip + np.array([0.0, 0.0, 6.0])
    found = aim_by_jacobian(steps, aim)
    assert np.all(found >= SUNRAM7.step_lower) and np.all(found <= SUNRAM7.step_upper)
    assert np.linalg.norm(forward(SUNRAM7.q_from_steps(found))[0] - aim) < 1.0


@pytest.mark.parametrize(
    "field, value",
    [
        ("stage_mm", 0.0),
        ("max_reinsertions", -1),
        ("max_correction_deg_at_entry", -1.0),
        ("final_frames", 0),
        ("one_sided_joints", (4,)),
        ("plane_orientation", "oblique"),
        ("learning_gain", 0.0),
    ],
)
def test_policy_rejects(field, value):
    with pytest.raises(FeedbackError, match=field):
        LoopPolicy(**{field: value})


def test_simulated_robot_refuses_a_setpoint_outside_the_limits():
    robot = SimulatedRobot(SCENE, RobotErrorModel(), ErrorDraw.nominal(), SimClock())
    bad = SUNRAM7.step_upper + np.array([1, 0, 0, 0, 0])
    with pytest.raises(ControllerError, match="outside the joint limits"):
        robot.move_to(bad)


def test_loop_rejects_malformed_path():
    with pytest.raises(FeedbackError, match="path_steps"):
        run_loop(
            None, None, None, np.zeros((3, 4), int), 1, np.zeros(5), np.eye(4), clock=lambda: 0.0
        )


def test_loop_refuses_a_plane_setting_the_slice_does_not_take():
    """``plane_settings`` used to drop ``"model"`` silently; now it names the key and the remedy."""
    path, discrete = PLAN
    with pytest.raises(FeedbackError, match=r"unknown keys \['model'\].*own model= argument"):
        run_loop(
            None, None, None, discrete.steps, path.entry_pose, path.q_target, T_TRUE,
            clock=lambda: 0.0, plane_settings={"model": SUNRAM7, "prefer": "sagittal"},
        )  # fmt: skip
