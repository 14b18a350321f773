"""The Table II pose sequence, its integer steps and the 10 Hz schedule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sunram_lab import thesis
from sunram_lab.errors import PlanningError
from sunram_lab.planning import (
    PathSettings,
    discretise_path,
    line_entry,
    plan_from_entry,
    plan_path,
    schedule,
)
from sunram_lab.report import Report
from sunram_lab.robot import SUNRAM7, forward
from sunram_lab.robot.workspace import WorkspaceSettings, monte_carlo_map
from sunram_lab.studies.path_planning import (
    PathPlanningSettings,
    compare_table_ii,
    discretise_and_schedule,
    planning_run_comparisons,
    reproduce_table_ii,
    table_ii_comparisons,
    table_ii_q,
    workspace_maps,
)

PRINT_TOL = 0.005  # Table II prints two decimals (° and mm)


@pytest.fixture(scope="module")
def table_ii():
    return thesis.load("table_ii")


def test_table_ii_from_its_entry_and_target(table_ii):
    q = table_ii_q(table_ii)
    path = plan_path(q[4], q[8])
    assert path.entry_pose == 4 and len(path.q) == 9
    assert np.allclose(path.q, q, atol=1e-12)
    assert path.labels[3] == "J1, J2"  # the table, not the text's "J1 and J4"


def test_table_ii_from_its_target_by_ik(table_ii):
    """FK of pose 8 gives the target and direction; IK and the 37.88 mm depth give the table."""
    diff = reproduce_table_ii(table_ii)
    assert diff["max_diff_deg"].max() < PRINT_TOL
    assert diff["diff_j5_mm"].max() < PRINT_TOL


def test_table_ii_with_the_entry_from_the_mesh(breast_mesh, table_ii):
    target, direction = forward(table_ii_q(table_ii)[8])
    path = plan_from_entry(line_entry(breast_mesh, target, direction))
    diff = compare_table_ii(path, table_ii)
    assert diff["max_diff_deg"].max() < PRINT_TOL
    assert diff["diff_j5_mm"].max() < 1.0  # the entry depends on the phantom's surface


def test_stages_never_leave_a_zero_length_pose():
    q_t = np.array([*np.radians([0.0, 0.0, 20.0, 30.0]), -30.0])
    q_e = q_t.copy()
    q_e[4] = -60.0  # exactly 3 stages of 10 mm
    path = plan_path(q_e, q_t)
    assert path.q[:, 4].tolist() == [-100, -100, -100, -100, -60, -50, -40, -30]
    assert np.all(np.diff(path.q[path.entry_pose :, 4]) > 0)


def test_entry_at_the_target_is_a_single_pose():
    q_t = np.array([*np.radians([0.0, 0.0, 20.0, 30.0]), -30.0])
    path = plan_path(q_t, q_t)
    assert len(path.q) == 5


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"j": 3, "value": np.radians(55.0)}, r"pose 2 \(J3, J4\): J4 = 55.00° outside \[0, 50\]°"),
        ({"j": 0, "value": np.radians(-25.0)}, r"pose 3 \(J1, J2\): J1 = -25.00° outside"),
        ({"j": 4, "value": 20.0}, r"J5 = 20.00 mm outside \[-120, 15\] mm"),
    ],
)
def test_every_pose_is_checked_against_the_limits(change, match):
    q_t = np.array([*np.radians([0.0, 0.0, 20.0, 30.0]), -30.0])
    q_t[change["j"]] = change["value"]
    q_e = q_t.copy()
    q_e[4] = min(q_t[4], -30.0) - 20.0
    with pytest.raises(PlanningError, match=match):
        plan_path(q_e, q_t)


def test_entry_and_target_on_different_lines():
    q_t = np.array([*np.radians([0.0, 0.0, 20.0, 30.0]), -30.0])
    q_e = q_t.copy()
    q_e[0] = 0.1
    with pytest.raises(PlanningError, match="differ in J1-J4"):
        plan_path(q_e, q_t)


def test_entry_beyond_the_target():
    q_t = np.array([*np.radians([0.0, 0.0, 20.0, 30.0]), -30.0])
    q_e = q_t.copy()
    q_e[4] = -20.0
    with pytest.raises(PlanningError, match="beyond the target"):
        plan_path(q_e, q_t)


@pytest.mark.parametrize("method", ["optimal", "rounding"])
def test_discretised_path(table_ii, method):
    q = table_ii_q(table_ii)
    path = plan_path(q[4], q[8])
    dp = discretise_path(path, method=method, max_angle_deg=2.0)
    s = dp.steps
    assert s.dtype.kind == "i" and s.shape == (9, 5)
    assert np.all((s >= SUNRAM7.step_lower) & (s <= SUNRAM7.step_upper))
    assert np.array_equal(s[-1], dp.target.steps)
    assert np.all(s[3:, :4] == s[-1, :4])  # one needle line from pose 3 on
    assert np.all(s[2:, 2:4] == s[-1, 2:4])
    assert s[1, 3] == round(np.radians(10.0) / SUNRAM7.step_size[3])
    # the stages keep their planned length to half a step
    stage = np.diff(dp.q[path.entry_pose :, 4])
    planned = np.diff(path.q[path.entry_pose :, 4])
    assert np.all(np.abs(stage - planned) <= SUNRAM7.step_size[4] + 1e-9)
    if method == "optimal":
        assert dp.tip_error_mm < 0.2 and dp.angle_deg <= 2.0 + 1e-9


def test_schedule_example():
    s = schedule(np.array([[0, 0, 0, 0, 0], [3, 1, 0, 0, -2], [3, 1, 0, 0, -2]]))
    assert s.setpoints[:, 0].tolist() == [0, 1, 2, 3]
    assert s.pose_ticks.tolist() == [0, 3, 0]
    assert s.seconds == pytest.approx(0.3)


@given(
    st.lists(st.lists(st.integers(-60, 60), min_size=5, max_size=5), min_size=2, max_size=6),
    st.sampled_from([5.0, 10.0]),
)
def test_schedule_moves_at_most_one_step_per_tick(rows, hz):
    steps = np.array(rows, dtype=np.int64)
    s = schedule(steps, stepper_hz=hz)
    assert np.abs(np.diff(s.setpoints, axis=0)).max(initial=0) <= 1
    ends = np.cumsum(s.pose_ticks)
    assert np.array_equal(s.setpoints[ends], steps)  # every pose reached at its segment end
    assert np.array_equal(s.pose_ticks[1:], np.abs(np.diff(steps, axis=0)).max(axis=1))
    assert s.seconds == pytest.approx(s.pose_ticks.sum() / hz)


def test_schedule_rejects_real_valued_steps():
    with pytest.raises(ValueError, match="integers"):
        schedule(np.zeros((2, 5)))


def test_settings_validate():
    with pytest.raises(ValueError):
        PathSettings(stage_mm=0.0)


# ------------------------------------------------------------------------------ comparisons
# (the report.Comparison lists notebook 05 records)


@pytest.fixture
def mesh_entry(breast_mesh, table_ii):
    """Table II's needle line through the analytic phantom's surface."""
    target, direction = forward(table_ii_q(table_ii)[8])
    return line_entry(breast_mesh, target, direction)


def test_table_ii_comparisons_hold_and_follow_the_table(table_ii, mesh_entry, report, well_formed):
    ours = reproduce_table_ii(table_ii)
    comparisons = table_ii_comparisons(ours, mesh_entry)
    well_formed(comparisons)
    report.check()  # Table II from its own target: within the printing's 0.005
    verdicts = ["consistent by construction"] * 3 + ["documented deviation"]
    assert [c.verdict for c in comparisons] == verdicts
    assert comparisons[1].thesis == thesis.value("planning_table_ii_entry_j5")
    assert comparisons[2].ours == ours.loc[8, "j5_mm"]
    assert comparisons[3].ours == pytest.approx(mesh_entry.q_entry[4])
    # ours follows the table: J5 at the entry 0.01 mm off leaves the tolerance
    ours.loc[4, "j5_mm"] += 0.01
    moved = table_ii_comparisons(ours, mesh_entry)
    assert moved[1].ours == pytest.approx(comparisons[1].ours + 0.01)
    off = Report("00_test_off")
    off.record(moved)
    with pytest.raises(AssertionError, match="pose 4, J5 at the entry"):
        off.check()


def test_planning_run_comparisons_follow_their_inputs(mesh_entry, well_formed):
    steps = discretise_path(plan_from_entry(mesh_entry), "optimal", 2.0)
    plan_schedule = schedule(steps.steps)
    automatic = dataclasses.replace(mesh_entry, depth_mm=mesh_entry.depth_mm + 5.0)
    comparisons = planning_run_comparisons(0.3, mesh_entry, automatic, steps, plan_schedule)
    well_formed(comparisons)
    depth = mesh_entry.depth_mm
    expected = [0.3, depth, depth + 5.0, steps.tip_error_mm, plan_schedule.seconds]
    assert [c.ours for c in comparisons] == pytest.approx(expected)
    assert comparisons[1].thesis == thesis.value("planning_table_ii_depth")
    assert comparisons[1].verdict == "documented deviation"
    again = planning_run_comparisons(0.7, automatic, mesh_entry, steps, plan_schedule)
    assert [c.ours for c in again[:3]] == pytest.approx([0.7, depth + 5.0, depth])


# ------------------------------------------------------------------------------ settings
# (PathPlanningSettings: notebook 05's run)


def test_planning_settings_defaults_are_the_thesis(table_ii):
    s = PathPlanningSettings()
    assert s.mask_threshold == thesis.value("planning_entry_mask_threshold")
    assert s.stepper_hz == thesis.value("planning_stepper_hz")
    assert s.workspace.n_samples == thesis.value("workspace_samples")
    assert s.workspace.n_directions == thesis.value("workspace_ik_directions")
    assert PathPlanningSettings(mask_threshold=None, stepper_hz=None) == s  # None: the thesis's
    assert PathPlanningSettings(mask_threshold=0.6).mask_threshold == 0.6
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.seed = 6
    with pytest.raises(ValueError, match="positive"):
        PathPlanningSettings(stepper_hz=0.0)


def test_discretise_and_schedule_follow_the_settings(table_ii):
    q = table_ii_q(table_ii)
    path = plan_path(q[4], q[8])
    steps, plan_schedule = discretise_and_schedule(path)
    reference = discretise_path(path, "optimal", 2.0)
    np.testing.assert_array_equal(steps.steps, reference.steps)
    assert plan_schedule.seconds == pytest.approx(schedule(reference.steps, 10.0).seconds)
    _, fast = discretise_and_schedule(path, PathPlanningSettings(stepper_hz=20.0))
    assert fast.seconds == pytest.approx(plan_schedule.seconds / 2)
    tight, _ = discretise_and_schedule(path, PathPlanningSettings(max_angle_deg=0.5))
    assert tight.angle_deg <= 0.5 + 1e-9 < steps.angle_deg
    assert tight.tip_error_mm > steps.tip_error_mm


def test_reproduce_table_ii_plans_from_the_entry_pose_it_is_given(table_ii):
    """Pose 5 as the entry leaves 27.88 mm of depth: three stages, one pose short of the table."""
    with pytest.raises(ValueError, match="8 poses planned, the thesis lists 9"):
        reproduce_table_ii(table_ii, entry_pose=5)
    assert reproduce_table_ii(table_ii)["diff_j5_mm"].max() < PRINT_TOL


def test_workspace_maps_follow_the_settings():
    small = WorkspaceSettings(n_samples=3000, n_directions=10)
    mc_grid, ik_grid = workspace_maps(PathPlanningSettings(workspace=small))
    reference, _ = monte_carlo_map(np.random.default_rng(5), small)
    np.testing.assert_array_equal(mc_grid.indices, reference.indices)
    np.testing.assert_array_equal(ik_grid.indices, mc_grid.indices)  # the IK map of its voxels
    assert ik_grid.counts.max() <= small.n_directions
    other, _ = workspace_maps(PathPlanningSettings(seed=6, workspace=small))
    assert len(other) != len(mc_grid) or not np.array_equal(other.indices, mc_grid.indices)
