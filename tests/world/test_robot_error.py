"""The robot error model: each term does what its docstring says; the thesis preset."""

import dataclasses

import numpy as np
import pytest

from sunram_lab.errors import FeedbackError
from sunram_lab.robot import SUNRAM7, forward
from sunram_lab.world.robot_error import (
    TERMS,
    ErrorDraw,
    RobotErrorModel,
    draw_errors,
    error_budget,
    estimated_calibration,
    reached_q,
    true_needle,
)
from sunram_lab.world.scene import default_scene

HOME = SUNRAM7.steps_from_q(SUNRAM7.home_q)
TARGET = np.array([70, 7, 20, 52, -59])
SEQ = np.stack([HOME, [0, 0, 0, 17, -166], [0, 0, 20, 52, -166], [70, 7, 20, 52, -166], TARGET])


def test_perfect_robot_reaches_the_commanded_pose():
    q = reached_q(SEQ, RobotErrorModel(), draw_errors(np.random.default_rng(0)))
    np.testing.assert_allclose(q, SUNRAM7.q_from_steps(SEQ))


def test_j4_sag_lowers_the_tip_by_three_steps():
    q = reached_q(SEQ, RobotErrorModel(j4_sag_steps=3.0), ErrorDraw.nominal())
    np.testing.assert_allclose((q - SUNRAM7.q_from_steps(SEQ))[:, 3], 3 * SUNRAM7.step_size[3])
    assert forward(q[-1])[0][2] < forward(SUNRAM7.q_from_steps(TARGET))[0][2]


def test_j3_falls_short_towards_where_it_came_from():
    q = reached_q(SEQ, RobotErrorModel(j3_shortfall_steps=4.0), ErrorDraw.nominal())
    steps = q / SUNRAM7.step_size
    assert steps[0, 2] == pytest.approx(0.0)  # never moved
    assert steps[-1, 2] == pytest.approx(16.0)  # 20 commanded, came from 0
    back = np.stack([SEQ[-1], SEQ[-1] - [0, 0, 10, 0, 0]])
    q2 = reached_q(back, RobotErrorModel(j3_shortfall_steps=4.0), ErrorDraw.nominal())
    assert q2[-1, 2] / SUNRAM7.step_size[2] == pytest.approx(10 + 4)  # moved down: stops above


def test_zero_offsets_are_within_half_a_step_and_seeded():
    e = RobotErrorModel(zero_offset_steps=0.5)
    a = reached_q(SEQ, e, draw_errors(np.random.default_rng(5)))
    b = reached_q(SEQ, e, draw_errors(np.random.default_rng(5)))
    np.testing.assert_array_equal(a, b)
    off = a / SUNRAM7.step_size - SEQ
    assert np.all(np.abs(off) <= 0.5) and np.ptp(off, axis=0).max() < 1e-9  # constant per joint


def test_missed_steps_only_in_tissue():
    e = RobotErrorModel(missed_step_rate=0.5)
    seq = np.stack([TARGET - [0, 0, 0, 0, 40], TARGET - [0, 0, 0, 0, 20], TARGET])
    draw = draw_errors(np.random.default_rng(1))
    air = reached_q(seq, e, draw, [False, False, False])
    np.testing.assert_allclose(air, SUNRAM7.q_from_steps(seq))
    tissue = reached_q(seq, e, draw, [False, True, True]) / SUNRAM7.step_size
    missed = seq[:, 4] - tissue[:, 4]
    assert missed[0] == 0 and 0 < missed[1] <= missed[2] <= 40


def test_deflection_grows_with_depth_squared():
    scene = default_scene()
    q = SUNRAM7.q_from_steps(TARGET)
    straight = true_needle(q, scene, RobotErrorModel())
    bent = true_needle(q, scene, RobotErrorModel(deflection_mm_at_50mm=4.0))
    tip, d = forward(q)
    np.testing.assert_allclose(straight.tip_rbf_mm, tip)
    pts = bent.points_rbf_mm[1:]
    s = (pts - pts[0]) @ d
    lateral = np.linalg.norm(pts - pts[0] - np.outer(s, d), axis=1)
    np.testing.assert_allclose(lateral, 4.0 * (s / 50.0) ** 2, atol=1e-9)
    assert bent.tip_rbf_mm[2] < tip[2]  # towards gravity


def test_calibration_error_moves_the_target_by_the_stated_amount():
    draw = draw_errors(np.random.default_rng(3))
    target = np.array([33.47, 94.32, 23.93])
    e = RobotErrorModel(calibration_error_mm=0.47, calibration_rotation_deg=0.2)
    est = estimated_calibration(np.eye(4), e, draw, target)
    assert np.linalg.norm(est[:3, :3] @ target + est[:3, 3] - target) == pytest.approx(0.47)
    assert np.allclose(estimated_calibration(np.eye(4), e, ErrorDraw.nominal(), target), np.eye(4))


def test_only_and_without_switch_terms():
    full = RobotErrorModel.thesis()
    for term in TERMS:
        assert full.only(term).without(term) == RobotErrorModel()
    assert full.only("j4_sag") == RobotErrorModel(j4_sag_steps=3.0)
    with pytest.raises(FeedbackError, match="unknown error term"):
        full.only("backlash")


def test_error_budget_rows():
    rows = error_budget(lambda e: {"sag": e.j4_sag_steps}, RobotErrorModel.thesis())
    by = {r["term"]: r for r in rows}
    assert by["j4_sag"]["sag only"] == 3.0 and by["j4_sag"]["sag without"] == 0.0
    assert by["all"]["sag only"] == 3.0 and by["all"]["sag without"] == 0.0


def test_rejects_bad_parameters():
    with pytest.raises(FeedbackError, match="missed_step_rate"):
        RobotErrorModel(missed_step_rate=1.5)
    with pytest.raises(FeedbackError, match="j4_sag_steps"):
        RobotErrorModel(j4_sag_steps=-1.0)
    with pytest.raises(FeedbackError, match="steps"):
        reached_q(np.zeros((3, 4), int), RobotErrorModel(), ErrorDraw.nominal())
    assert dataclasses.is_dataclass(RobotErrorModel.thesis())
