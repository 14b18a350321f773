"""hardware.guard: table first, then properties (hypothesis): nothing outside is ever allowed."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sunram_lab.errors import GuardError
from sunram_lab.hardware.guard import GuardLimits, guard_setpoint, guard_target
from sunram_lab.robot.model import SUNRAM7

LIMITS = GuardLimits.from_model(SUNRAM7, max_steps_per_cycle=3)
LO, HI = np.array(LIMITS.step_lower), np.array(LIMITS.step_upper)
HOME = np.array([0, 0, 0, 0, -166])


def test_limits_are_table_i_in_steps():
    assert LIMITS.step_lower == tuple(SUNRAM7.step_lower)
    assert LIMITS.step_upper == tuple(SUNRAM7.step_upper)
    # J5 [-120, 15] mm at 0.604174 mm per step
    assert (LIMITS.step_lower[4], LIMITS.step_upper[4]) == (-198, 24)


def test_inside_passes_unchanged():
    out = guard_setpoint([1, -2, 3, 0, -165], HOME, LIMITS)
    assert out.tolist() == [1, -2, 3, 0, -165] and out.dtype == np.int64


@pytest.mark.parametrize(
    "target, previous, match",
    [
        ([0, 0, 0, 0, np.nan], HOME, "finite"),
        ([0, 0, 0, 0, np.inf], HOME, "finite"),
        ([0, 0, 0.5, 0, -166], HOME, "whole steps"),
        ([0, 0, 0, 0], HOME, "5 integer steps"),
        ("abc", HOME, "5 integer steps"),
        ([0, 0, 0, 0, 2**40], HOME, "whole steps"),
        ([0, 0, -1, 0, -166], HOME, r"J3 = -1 steps .* outside J3 limits \[0, 86\]"),
        ([0, 0, 0, 0, 25], [0, 0, 0, 0, 23], r"J5 = 25 steps \(15.10 mm\) outside"),
        ([0, 0, 0, 0, -162], HOME, "J5: 4 steps in one cycle, at most 3"),
        ([0, 0, 0, 0, -166], [0, 0, 0, 0, np.nan], "previous position"),
    ],
)
def test_refused(target, previous, match):
    with pytest.raises(GuardError, match=match):
        guard_setpoint(target, previous, LIMITS)


def test_outside_only_back_inside():
    above = HI + np.array([0, 0, 0, 0, 5])  # J5 five steps past its upper limit
    assert guard_setpoint(above - [0, 0, 0, 0, 1], above, LIMITS)[4] == HI[4] + 4
    with pytest.raises(GuardError, match="move it back inside"):
        guard_setpoint(above + [0, 0, 0, 0, 1], above, LIMITS)
    below = LO - np.array([0, 0, 2, 0, 0])
    assert guard_setpoint(below + [0, 0, 1, 0, 0], below, LIMITS)[2] == LO[2] - 1
    with pytest.raises(GuardError):
        guard_setpoint(below - [0, 0, 1, 0, 0], below, LIMITS)


def test_target_check_ignores_the_rate():
    assert guard_target([0, 0, 0, 0, 0], HOME, LIMITS).tolist() == [0, 0, 0, 0, 0]


def test_limits_rejected():
    with pytest.raises(GuardError, match="lower ≤ upper"):
        GuardLimits((0,) * 5, (-1,) * 5)
    with pytest.raises(GuardError, match="≥ 1"):
        GuardLimits((0,) * 5, (1,) * 5, max_steps_per_cycle=0)


anything = st.one_of(
    st.integers(-500, 500),
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.integers(-(2**62), 2**62),
)


@st.composite
def target_and_previous(draw):
    """A previous position anywhere (inside, at or past a limit) and a target near it, or
    anything at all."""
    prev = np.array(draw(st.lists(st.integers(-210, 100), min_size=5, max_size=5)))
    near = [int(p) + draw(st.integers(-5, 5)) for p in prev]
    target = draw(st.one_of(st.just(near), st.lists(anything, min_size=5, max_size=5)))
    return target, prev


@given(target_and_previous())
def test_nothing_outside_is_ever_allowed(pair):
    target, prev = pair
    try:
        out = guard_setpoint(target, prev, LIMITS)
    except GuardError:
        return
    assert out.dtype == np.int64 and out.shape == (5,)
    assert np.array_equal(out, np.asarray(target, dtype=float))  # unchanged
    assert np.all(np.abs(out - prev) <= 3)
    inside = (out >= LO) & (out <= HI)
    # a joint outside is one that was outside and moved back towards (not past) the inside
    back = ((prev > HI) & (out <= prev)) | ((prev < LO) & (out >= prev))
    assert np.all(inside | back)
    assert np.all(out >= np.minimum(LO, prev)) and np.all(out <= np.maximum(HI, prev))


@given(st.lists(st.integers(-5, 5), min_size=5, max_size=5))
def test_from_inside_every_allowed_target_is_inside(delta):
    start = np.array([0, 0, 1, 1, -196])  # J1/J2 mid-range, J3/J4 one step in, J5 near its low end
    try:
        out = guard_setpoint(start + np.array(delta), start, LIMITS)
    except GuardError:
        return
    assert np.all((out >= LO) & (out <= HI))
