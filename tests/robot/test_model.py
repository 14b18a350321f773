"""The robot model as data (Table I) and the one step <-> q conversion."""

import numpy as np
import pytest

from sunram_lab import thesis
from sunram_lab.robot import SUNRAM7, SUNRAM7_TABLE_I, load_model


def test_table_i_limits_and_axes():
    t = thesis.load("table_i")
    scale = np.where(t["unit"] == "deg", np.pi / 180, 1.0)
    np.testing.assert_allclose(SUNRAM7.lower, t["lower"] * scale)
    np.testing.assert_allclose(SUNRAM7.upper, t["upper"] * scale)
    np.testing.assert_allclose(SUNRAM7.axes, t[["axis_x", "axis_y", "axis_z"]].to_numpy())
    np.testing.assert_allclose(SUNRAM7_TABLE_I.step_size, t["step_size"] * scale)


def test_fitted_step_sizes_round_to_table_i():
    t = thesis.load("table_i")
    scale = np.where(t["unit"] == "deg", 180 / np.pi, 1.0)
    np.testing.assert_allclose(np.round(SUNRAM7.step_size * scale, 2), t["step_size"])
    assert SUNRAM7.step_size_source.startswith("fitted")


def test_steps_round_trip():
    steps = np.array([[80, 14, 53, 82, -3], [-5, 8, 8, 31, -38]])
    np.testing.assert_array_equal(SUNRAM7.steps_from_q(SUNRAM7.q_from_steps(steps)), steps)


def test_model_is_frozen():
    with pytest.raises(ValueError):
        SUNRAM7.lower[0] = 1.0
    with pytest.raises(AttributeError):
        SUNRAM7.name = "x"


def test_home_pose_and_step_range():
    np.testing.assert_allclose(SUNRAM7.home_q, [0, 0, 0, 0, -100])
    assert np.all(SUNRAM7.step_lower <= 0) and np.all(SUNRAM7.step_upper >= 0)
    assert SUNRAM7.within_limits(SUNRAM7.q_from_steps(SUNRAM7.step_upper))


def test_bad_input():
    with pytest.raises(ValueError, match="integers"):
        SUNRAM7.q_from_steps([0.5, 0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"\(\.\.\., 5\)"):
        SUNRAM7.steps_from_q([0, 0, 0])
    with pytest.raises(ValueError, match="unknown set"):
        load_model(step_sizes="nope")
