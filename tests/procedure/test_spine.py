"""The spine written once: ``angle_deg`` (atan2), the evaluation line, ``plan``'s entry rules,
and the open-loop run that the study, the twin's robot and the board share."""

import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.errors import PlanningError
from sunram_lab.procedure import evaluate, plan
from sunram_lab.robot.kinematics import forward, inverse
from sunram_lab.robot.model import SUNRAM7
from sunram_lab.studies import path_execution as pe
from sunram_lab.twin.devices import SimClock, SimulatedRobot
from sunram_lab.world.execution import open_loop
from sunram_lab.world.robot_error import RobotErrorModel, draw_errors
from sunram_lab.world.scene import default_scene


def test_angle_deg_is_exact_at_small_angles():
    """arccos(a·b) rounds 1e-7° to 0 or to 1e-6°; atan2 keeps it to 1e-15 relative."""
    tiny = np.radians(1e-7)
    a, b = [1.0, 0.0, 0.0], [np.cos(tiny), np.sin(tiny), 0.0]
    assert float(frames.angle_deg(a, b)) == pytest.approx(1e-7, rel=1e-9)
    both = frames.angle_deg([[0, 0, 2.0]] * 2, [[0, 1, 1.0], [0, 0, -3]])
    np.testing.assert_allclose(both, [45, 180])
    assert evaluate.angle_deg is frames.angle_deg and pe.angle_deg is frames.angle_deg


def test_unit_raises_the_callers_error():
    with pytest.raises(PlanningError, match="zero length"):
        frames.unit([0.0, 0.0, 0.0], "direction", PlanningError)
    with pytest.raises(PlanningError, match=r"\(3,\)"):
        frames.unit([[1.0, 0.0, 0.0]] * 2, "direction", PlanningError, shape=(3,))


def test_evaluation_line_takes_the_needle_in_tissue_by_arc_length():
    """A needle bent at the entry: the part past the entry along the needle is the line, the
    air part (along another direction) is left out."""
    entry = np.array([0.0, 0.0, 0.0])
    air = entry + np.outer(np.linspace(-20, 0, 41), [1.0, 0.0, 0.0])[:-1]
    d = frames.unit([1.0, 0.3, 0.0])
    tissue = entry + np.outer(np.linspace(0, 30, 61), d)
    point, direction = evaluate.evaluation_line(np.vstack([air, tissue]), entry)
    assert float(frames.angle_deg(direction, d)) < 1e-6
    assert evaluate.path_error_mm(tissue, (point, direction)) < 1e-9
    assert len(evaluate.in_tissue_points(tissue, None)) == 2  # no entry: the tip's last segment


def test_plan_with_a_given_entry_is_iii5s_plan():
    """``procedure.plan``'s given-entry rule gives the IK-at-target plan III-5 used (its
    printed last steps), and a point past the target is refused."""
    p = pe.plan_iii5()
    np.testing.assert_array_equal(p.path_steps[-1], [70, 7, 20, 52, -59])
    settings = pe.ExecutionSettings()
    q_t = inverse(np.asarray(settings.target_rbf_mm), frames.unit(settings.direction_rbf))
    np.testing.assert_array_equal(p.q_target, q_t)
    assert p.entry.q_entry[4] == pytest.approx(q_t[4] - p.entry.depth_mm, abs=1e-12)
    with pytest.raises(PlanningError, match="not before the target"):
        plan(p.target_rbf_mm, direction=p.direction, entry_rbf_mm=p.target_rbf_mm + p.direction)
    with pytest.raises(PlanningError, match="breast surface"):
        plan(p.target_rbf_mm)


def test_open_loop_from_home_is_the_twins_robot_moved_step_by_step():
    """``world.open_loop`` (scene rule, from home) reaches what ``SimulatedRobot`` reaches
    when the same steps are sent one by one: the same ticks, time, and needle."""
    p = pe.plan_iii5()
    scene, errors = default_scene(), RobotErrorModel.thesis()
    draw = draw_errors(np.random.default_rng(3))
    clock = SimClock()
    robot = SimulatedRobot(scene, errors, draw, clock)
    for s in p.path_steps:
        robot.move_to(np.asarray(s, dtype=np.int64))
    home = SUNRAM7.steps_from_q(SUNRAM7.home_q)
    run = open_loop(p, scene, errors, draw, start_steps=home)
    np.testing.assert_array_equal(run.schedule.setpoints, robot.tick_steps)
    np.testing.assert_array_equal(run.q_reached, robot.reached_q())
    assert run.seconds == clock()
    np.testing.assert_array_equal(run.needle.tip_rbf_mm, robot.needle_at(clock()).tip_rbf_mm)
    assert forward(run.q_poses[-1])[0].shape == (3,)
