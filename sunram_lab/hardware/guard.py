"""The joint guard: the one pure check every outgoing set-point passes (safety practice).

``guard_setpoint(target, previous, limits)`` is the only way to a frame on the wire
(``hardware.controller`` sends nothing it has not returned). It either returns the set-point
unchanged, as int64 steps, or raises ``GuardError`` naming the joint, the value and the limit:

1. **Finite integers.** Five finite numbers, each an integer number of steps (3.0 passes,
   3.5, -165.7, NaN and inf do not), checked as given, before any cast: a pneumatic stepper
   makes whole steps only (II-D.3). A value beyond int32 is out of range.
2. **Joint limits.** Each joint inside ``[step_lower, step_upper]``, the integer steps inside
   Table I's limits. A joint that already sits *outside* (read back by ``resync`` after a
   manual move, say) may only move back towards the inside: not further out, not past the
   opposite limit.
3. **Step rate.** Each joint at most ``max_steps_per_cycle`` from ``previous`` (the last
   acknowledged position): the controller board steps at 10 Hz through 7 m tubes (II-D.3), so
   one 100 ms cycle is one step per joint; a faster set-point would be a commanded jump the
   steppers cannot follow.

``guard_target`` does 1 and 2 only, for a move's final set-point before it is split into
cycles, so that a move outside the limits is refused whole before anything is sent.

Steps here are the library's (from q = 0, ``RobotModel.q_from_steps``); the wire's counters
from the homed zero are ``hardware.controller``'s business.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np

from ..errors import GuardError
from ..robot.model import SUNRAM7, RobotModel

__all__ = ["GuardLimits", "guard_target", "guard_setpoint"]

_INT32_MAX = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class GuardLimits:
    """What the guard allows.

    Attributes
    ----------
    step_lower, step_upper : (5,) int, the joint limits in steps (inclusive).
    max_steps_per_cycle : (5,) int ≥ 1, the largest change per set-point, steps.
    step_size : (5,) rad/mm per step (only to word the errors in degrees / mm).
    revolute : (5,) bool (the same).
    """

    step_lower: tuple
    step_upper: tuple
    max_steps_per_cycle: tuple = (1, 1, 1, 1, 1)
    step_size: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    revolute: tuple = (True, True, True, True, False)

    def __post_init__(self):
        lo = tuple(int(v) for v in self.step_lower)
        hi = tuple(int(v) for v in self.step_upper)
        rate = tuple(int(v) for v in np.broadcast_to(self.max_steps_per_cycle, (5,)))
        if len(lo) != 5 or len(hi) != 5 or any(a > b for a, b in zip(lo, hi, strict=True)):
            raise GuardError(f"limits: expected 5 lower ≤ upper step limits, got {lo}, {hi}")
        if min(rate) < 1:
            raise GuardError(f"max_steps_per_cycle: expected ≥ 1 per joint, got {rate}")
        object.__setattr__(self, "step_lower", lo)
        object.__setattr__(self, "step_upper", hi)
        object.__setattr__(self, "max_steps_per_cycle", rate)
        object.__setattr__(self, "step_size", tuple(float(v) for v in self.step_size))
        object.__setattr__(self, "revolute", tuple(bool(v) for v in self.revolute))

    @classmethod
    def from_model(cls, model: RobotModel = SUNRAM7, max_steps_per_cycle=1) -> GuardLimits:
        """Table I's limits in steps (``RobotModel.step_lower/upper``) and a step rate."""
        return cls(
            tuple(model.step_lower),
            tuple(model.step_upper),
            max_steps_per_cycle,
            tuple(model.step_size),
            tuple(model.revolute),
        )

    def describe(self, joint: int, steps: int | None = None) -> str:
        """'J5 limits [-198, 24] steps ([-119.63, 14.50] mm)' (and a value, if given)."""
        lo, hi = self.step_lower[joint], self.step_upper[joint]
        size = self.step_size[joint]
        text = f"J{joint + 1} limits [{lo}, {hi}] steps"
        if size:
            scale, unit = (np.degrees(size), "°") if self.revolute[joint] else (size, " mm")
            text += f" ([{lo * scale:.2f}, {hi * scale:.2f}]{unit})"
            if steps is not None:
                text = f"J{joint + 1} = {steps} steps ({steps * scale:.2f}{unit}) outside " + text
        elif steps is not None:
            text = f"J{joint + 1} = {steps} steps outside " + text
        return text


def _number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_)


def _as_steps(values, name: str, limits: GuardLimits) -> np.ndarray:
    """``values`` as (5,) int64 steps, checked in this order before any cast: five real
    numbers, each finite, each whole, each inside int32 (a larger one is out of range)."""
    try:
        items = np.asarray(values, dtype=object).reshape(-1)
    except (TypeError, ValueError) as err:
        raise GuardError(f"{name}: expected 5 integer steps (J1..J5), got {values!r}") from err
    if items.shape != (5,):
        raise GuardError(
            f"{name}: expected 5 integer steps (J1..J5), got {items.size} values: {values!r}"
        )
    a = np.zeros(5)
    for j, v in enumerate(items):
        if not _number(v):
            raise GuardError(
                f"{name}: J{j + 1} = {_short(v)}: expected a number of whole steps inside "
                f"{limits.describe(j)}; nothing was sent to the controller"
            )
        try:
            a[j] = float(v)
        except OverflowError:  # an int beyond float: out of range, whatever the limits
            raise GuardError(
                f"{name}: J{j + 1} = {_short(v)} steps is out of range: "
                f"{limits.describe(j)}; nothing was sent to the controller"
            ) from None
    for j in range(5):
        if not math.isfinite(a[j]):
            raise GuardError(
                f"{name}: J{j + 1} = {a[j]} is not finite (expected whole steps inside "
                f"{limits.describe(j)}); nothing was sent to the controller"
            )
    for j in range(5):
        if abs(a[j]) > _INT32_MAX:
            raise GuardError(
                f"{name}: J{j + 1} = {_short(items[j])} steps is out of range: "
                f"{limits.describe(j)}; nothing was sent to the controller"
            )
    for j in range(5):
        if a[j] != math.floor(a[j]):
            raise GuardError(
                f"{name}: J{j + 1} = {items[j]!r} is not whole steps (a stepper makes whole "
                f"steps only; {limits.describe(j)}); discretise the configuration first "
                "(robot.discretise); nothing was sent to the controller"
            )
    return a.astype(np.int64)


def _short(v) -> str:
    text = repr(v)
    return text if len(text) <= 24 else f"{text[:10]}...{text[-6:]} ({len(text)} digits)"


def guard_target(target, previous, limits: GuardLimits) -> np.ndarray:
    """Rules 1 and 2: ``target`` (5,) as int64 steps, or ``GuardError``.

    ``previous`` (5,) is where the robot is (the last acknowledged position). A joint outside
    its limits may move back towards them (staying outside, or into the range) but never
    further out and never past the opposite limit.
    """
    t = _as_steps(target, "set-point", limits)
    p = _as_steps(previous, "previous position", limits)
    lo, hi = np.asarray(limits.step_lower), np.asarray(limits.step_upper)
    for j in range(5):
        if lo[j] <= t[j] <= hi[j]:
            continue
        # outside: allowed only if the joint is outside already, on that side, and this moves
        # it back (not past the other limit: t outside on p's side, between p and the limit)
        back = (p[j] > hi[j] and hi[j] < t[j] <= p[j]) or (p[j] < lo[j] and p[j] <= t[j] < lo[j])
        if back:
            continue
        if lo[j] <= p[j] <= hi[j]:
            where = ""
        elif (p[j] > hi[j] and t[j] < lo[j]) or (p[j] < lo[j] and t[j] > hi[j]):
            where = (
                f" (it is at {p[j]}, outside the other limit: a joint outside may move back "
                "into its range, never past the opposite limit)"
            )
        else:
            where = f" (it is at {p[j]}: move it back inside, not further out)"
        raise GuardError(
            f"{limits.describe(j, int(t[j]))}{where}; nothing was sent to the controller"
        )
    return t


def guard_setpoint(target, previous, limits: GuardLimits) -> np.ndarray:
    """Rules 1-3: the set-point to send (int64 (5,), ``target`` unchanged) or ``GuardError``.

    Examples
    --------
    >>> limits = GuardLimits((-10,) * 5, (10,) * 5, max_steps_per_cycle=2)
    >>> guard_setpoint([1, 2, 0, 0, -2], [0, 0, 0, 0, 0], limits).tolist()
    [1, 2, 0, 0, -2]
    """
    t = guard_target(target, previous, limits)
    p = _as_steps(previous, "previous position", limits)
    delta = np.abs(t - p)
    rate = np.asarray(limits.max_steps_per_cycle)
    for j in np.flatnonzero(delta > rate):
        raise GuardError(
            f"J{j + 1}: {int(delta[j])} steps in one cycle, at most {int(rate[j])} allowed "
            f"(from {int(p[j])} to {int(t[j])}); split the move into cycles "
            "(Controller.move_to does); nothing was sent to the controller"
        )
    return t
