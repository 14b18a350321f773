"""hardware.guard: table first, then properties (hypothesis): nothing outside is ever allowed."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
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
        ([0, 0, 0, 0, 2**40], HOME, r"J5 = 1099511627776 steps is out of range: J5 limits"),
        ([0, 0, 0, 0, 1e300], HOME, r"J5 = 1e\+300 steps is out of range: J5 limits"),
        ([0, 0, 0, 0, 10**400], HOME, r"J5 = 1000000000\.\.\.000000 \(401 digits\) steps is out"),
        ([0, 0, 0, 0, -(10**400)], HOME, "J5 = .* steps is out of range"),
        ([0, 0, 0, 0, -165.7], HOME, r"J5 = -165.7 is not whole steps .*J5 limits \[-198, 24\]"),
        ([0, 0, 0, 0, np.float32(-165.5)], HOME, "J5 = .*-165.5.* is not whole steps"),
        ([0, np.nan, 0, 0, -166], HOME, r"J2 = nan is not finite .*J2 limits"),
        ([0, 0, 0, -np.inf, -166], HOME, r"J4 = -inf is not finite .*J4 limits"),
        ([0, 0, "1", 0, -166], HOME, r"J3 = '1': expected a number of whole steps inside J3"),
        ([0, 0, 0, 0, None], HOME, "J5 = None: expected a number"),
        ([[0, 0], [0, 0, 0]], HOME, "5 integer steps"),
        ([0, 0, -1, 0, -166], HOME, r"J3 = -1 steps .* outside J3 limits \[0, 86\]"),
        ([0, 0, 0, 0, 25], [0, 0, 0, 0, 23], r"J5 = 25 steps \(15.10 mm\) outside"),
        ([0, 0, 0, 0, -162], HOME, "J5: 4 steps in one cycle, at most 3"),
        ([0, 0, 0, 0, -166], [0, 0, 0, 0, np.nan], "previous position: J5 = nan"),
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


def test_outside_never_past_the_opposite_limit():
    # J5 one step above its upper limit (24): back inside is allowed, past -198 is not
    above = np.array([0, 0, 0, 0, HI[4] + 1])
    assert guard_target([0, 0, 0, 0, -198], above, LIMITS)[4] == -198
    with pytest.raises(
        GuardError,
        match=r"J5 = -199 steps \(-120.23 mm\) outside J5 limits \[-198, 24\].*it is at 25.*"
        "never past the opposite limit",
    ):
        guard_target([0, 0, 0, 0, LO[4] - 1], above, LIMITS)
    # and the same from below: J3 under 0 may go up to 86, not to 87
    below = np.array([0, 0, LO[2] - 2, 0, -166])
    assert guard_target([0, 0, HI[2], 0, -166], below, LIMITS)[2] == HI[2]
    with pytest.raises(GuardError, match=r"J3 = 87 steps .* outside J3 limits \[0, 86\]"):
        guard_target([0, 0, HI[2] + 1, 0, -166], below, LIMITS)


def test_a_fraction_is_refused_not_truncated():
    # -165.7 is not -165: the guard sees the value as given
    with pytest.raises(GuardError, match="not whole steps"):
        guard_target([0, 0, 0, 0, -165.7], HOME, LIMITS)
    assert guard_target([0, 0, 0, 0, -165.0], HOME, LIMITS).tolist() == [0, 0, 0, 0, -165]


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


@settings(derandomize=True, max_examples=200, deadline=None)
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


@settings(derandomize=True, max_examples=200, deadline=None)
@given(st.lists(st.integers(-5, 5), min_size=5, max_size=5))
def test_from_inside_every_allowed_target_is_inside(delta):
    start = np.array([0, 0, 1, 1, -196])  # J1/J2 mid-range, J3/J4 one step in, J5 near its low end
    try:
        out = guard_setpoint(start + np.array(delta), start, LIMITS)
    except GuardError:
        return
    assert np.all((out >= LO) & (out <= HI))


@settings(derandomize=True, max_examples=300, deadline=None)
@given(
    st.lists(st.integers(-400, 300), min_size=5, max_size=5),
    st.lists(st.one_of(st.integers(-400, 300), anything), min_size=5, max_size=5),
)
def test_a_final_target_never_crosses_to_the_other_side(prev, target):
    """guard_target (no rate limit): a joint outside may come back, never go past the
    opposite limit or further out; a joint inside stays inside."""
    prev = np.array(prev)
    try:
        out = guard_target(target, prev, LIMITS)
    except GuardError:
        return
    assert np.array_equal(out, np.asarray(target, dtype=float))
    assert np.all(out >= np.minimum(LO, prev)) and np.all(out <= np.maximum(HI, prev))
