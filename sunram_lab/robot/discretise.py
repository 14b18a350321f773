"""From a continuous joint configuration to integer steps (thesis II-E, eq. 21-22, Algorithm 2).

The Sunram 7's pneumatic steppers reach only a lattice of configurations ``q = steps * step_size``.
This module holds the thesis's three ways to pick a step vector for a target tip and needle
direction, faithful enough to rerun its Table V, and one of ours. The rerun itself (Table V's
targets, the benchmark tables of notebook 04 and benchmarks/bench_discretise.py) is in
``discretise_study``; this module holds the algorithms only:

``round_steps``
    Plain rounding of the exact steps of the IK solution (Table V, "Rounded").
``grid_search``
    Every step vector in a 10-per-joint box around the rounded one, 10^5 evaluations, vectorised
    (Table V, "Grid"). Reading of "10 values per joint": offsets −5..+4 about the rounded steps,
    joint 1 outermost (``itertools.product`` order), the printed iteration is the 1-based index
    of the first best. That reading reproduces the printed iteration number of all five trials
    of Table V from the printed configurations (e.g. trial 2: index 66786 = digits 6,6,7,8,6 =
    offsets +1,+1,+2,+3,+1 from (−73, 21, 29, 53, −56)).
``joint_effect_search``
    Algorithm 2 with eq. 21-22: from the rounded steps, move the joint whose one-step effect has
    the largest component along the tip error, in the direction of its sign, to an untried
    configuration; two steps if all one-step moves were tried, and so on.
``optimal_steps``
    Ours: the step vector with the least tip error over the whole joint range among those whose
    needle direction is within ``max_angle_deg`` of the asked one, with a certificate of
    optimality (see ``OptimalityCertificate``).

Why ``optimal_steps`` is exact. The needle direction depends on yaw θ1+θ2 and pitch θ3−θ4 only
(``kinematics.direction_from_q``). An angle ≤ α to the asked direction (yaw0, pitch0) implies
|pitch − pitch0| ≤ α and cos(pitch0)·|sin(yaw − yaw0)| ≤ sin α (the distance from the asked
direction to the vertical plane of the needle), two linear bands in step space for the pairs
(s1, s2) and (s3, s4). Write the tip as ``R(yaw) X(s3, s4, s5) + b(s1, s2)``: J1 and J2 rotate
about z, J3 and J4 about x and J5 slides along the needle, so in the frame of the (s1, s2) pair
the tip error is |X(s3, s4, s5) − T'(s1, s2)| with ``T' = R(−yaw)(T − b)``. X is
``P(s3, s4) + d5 w(s3, s4)`` with ``P_x = 13.5`` mm and ``w_x = 0`` for every (s3, s4), so
``|T'_x − 13.5|`` is a lower bound of the tip error of every candidate of that (s1, s2) pair,
and for each (s1, s2, s3, s4) the error is a convex quadratic in d5, minimised over the integer
steps by the floor or ceiling of the projection (clipped into J5's limits). Pairs are visited in
increasing order of their bound; the search stops when the next bound is no better than the best
error found. Every candidate of the bands is either evaluated exactly or has a lower bound
no better than the result, so nothing within the tolerance is better. ``brute_force`` checks
this on small boxes (tests/robot/test_discretise.py).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..errors import UnreachableError
from ..frames import angle_deg, check_points, unit
from .kinematics import forward, inverse, inverse_batch
from .model import SUNRAM7, RobotModel

__all__ = [
    "Discretisation",
    "OptimalityCertificate",
    "angle_deg",
    "evaluate_steps",
    "exact_steps_for",
    "round_steps",
    "grid_search",
    "joint_effect_search",
    "optimal_steps",
    "admissible_pairs",
    "yaw_pair_lower_bound_mm",
    "brute_force",
    "pareto_front",
    "error_at_angle",
    "GRID_OFFSETS",
    "tips_from_steps",
    "yaw_pitch",
]

#: Grid search offsets about the rounded steps: 10 values per joint (Table V caption).
GRID_OFFSETS = tuple(range(-5, 5))
#: A target whose exact pose is beyond a joint limit is still solved when some step vector
#: within the limits comes this close (mm); beyond it ``optimal_steps`` raises.
UNREACHABLE_MISS_MM = 1.0
_COS_EPS = 1e-15  # cos rounding slack; far below the Pareto step of pareto_front


@dataclasses.dataclass(frozen=True)
class OptimalityCertificate:
    """Why no step vector within the tolerance is better than the one returned.

    Attributes
    ----------
    max_angle_deg : the orientation tolerance asked.
    n_yaw_pairs : admissible (s1, s2) pairs: within limits and the yaw band.
    n_pitch_pairs : admissible (s3, s4) pairs: within limits and the pitch band.
    n_candidates : ``n_yaw_pairs * n_pitch_pairs``, every (s1..s4) that can meet the tolerance;
        each stands for all its s5 (the best s5 is found in closed form).
    n_evaluated : candidates whose tip error was computed exactly.
    pruned_lower_bound_mm : the least lower bound among the (s1, s2) pairs not evaluated
        (``inf`` if none was pruned); it is ≥ the returned tip error.
    """

    max_angle_deg: float
    n_yaw_pairs: int
    n_pitch_pairs: int
    n_candidates: int
    n_evaluated: int
    pruned_lower_bound_mm: float


@dataclasses.dataclass(frozen=True)
class Discretisation:
    """One integer step vector for a target, and how it was found.

    Attributes
    ----------
    method : "rounding", "grid", "joint_effect", "optimal" or "brute_force".
    steps : (5,) int step vector.
    q : (5,) its configuration, rad/mm.
    tip_rbf_mm : (3,) its needle tip, RBF mm.
    tip_error_mm : distance from the target tip, mm.
    angle_deg : angle between its needle and the asked direction, degrees.
    iteration : the thesis's "Iter." column: 1-based index of the best evaluation (grid), the
        iteration that reached it (joint effect; 0 = the rounded start); None otherwise.
    evaluations : tip positions computed.
    seconds : wall time of the search.
    history_mm : joint effect only: (iterations + 1,) tip error of the configuration of each
        iteration (index 0 = the rounded start).
    certificate : optimal only: the evidence of optimality.
    """

    method: str
    steps: np.ndarray
    q: np.ndarray
    tip_rbf_mm: np.ndarray
    tip_error_mm: float
    angle_deg: float
    iteration: int | None = None
    evaluations: int = 1
    seconds: float = 0.0
    history_mm: np.ndarray | None = None
    certificate: OptimalityCertificate | None = None

    def as_dict(self) -> dict:
        """JSON-ready summary (the ``sunram-lab discretise --json`` object)."""
        out = {
            "method": self.method,
            "steps": [int(s) for s in self.steps],
            "q": [float(v) for v in self.q],
            "tip_rbf_mm": [float(v) for v in self.tip_rbf_mm],
            "tip_error_mm": float(self.tip_error_mm),
            "angle_deg": float(self.angle_deg),
            "seconds": float(self.seconds),
            "evaluations": int(self.evaluations),
            "iteration": self.iteration,
        }
        if self.certificate is not None:
            out["certificate"] = dataclasses.asdict(self.certificate)
        return out


# --------------------------------------------------------------------------------------------
# helpers


def _check_target(tip, direction):
    tip = check_points(tip, "tip")
    if tip.shape != (3,):
        raise ValueError(f"tip: expected shape (3,) (one target, RBF mm), got {tip.shape}")
    d = unit(direction)
    if d.shape != (3,):
        raise ValueError(f"direction: expected shape (3,), got {d.shape}")
    return tip, d


def _check_angle(max_angle_deg: float) -> float:
    a = float(max_angle_deg)
    if not (np.isfinite(a) and 0.0 <= a <= 45.0):
        raise ValueError(
            "max_angle_deg: expected an orientation tolerance in [0, 45] degrees, "
            f"got {max_angle_deg}"
        )
    return np.radians(a)


def yaw_pitch(d: np.ndarray):
    """Yaw (about z, from +y) and pitch (towards +z) of unit directions (..., 3), rad."""
    return np.arctan2(-d[..., 0], d[..., 1]), np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))


def tips_from_steps(steps: np.ndarray, model: RobotModel):
    """FK (tip RBF mm, unit direction) of integer step vectors (..., 5), unchecked."""
    return forward(steps.astype(float) * model.step_size, model, check=False)


def _in_limits(steps: np.ndarray, model: RobotModel) -> np.ndarray:
    return np.all((steps >= model.step_lower) & (steps <= model.step_upper), axis=-1)


def evaluate_steps(
    steps, tip, direction, model: RobotModel = SUNRAM7, method: str = "given", **extra
) -> Discretisation:
    """The tip error and needle angle of one integer step vector (5,) for a target.

    Raises
    ------
    ValueError if ``steps`` is not 5 integers within the joint limits.
    """
    tip, d = _check_target(tip, direction)
    steps = np.asarray(steps)
    q = model.q_from_steps(steps)
    if steps.shape != (5,):
        raise ValueError(f"steps: expected shape (5,), got {steps.shape}")
    steps = steps.astype(np.int64)
    if not _in_limits(steps, model):
        raise ValueError(
            f"steps {steps.tolist()} outside the joint limits "
            f"[{model.step_lower.tolist()}, {model.step_upper.tolist()}]: evaluate step vectors "
            "within those bounds (RobotModel.step_lower / step_upper)"
        )
    t, u = forward(q, model, check=False)
    return Discretisation(
        method=method,
        steps=steps,
        q=q,
        tip_rbf_mm=t,
        tip_error_mm=float(np.linalg.norm(t - tip)),
        angle_deg=float(angle_deg(u, d)),
        **extra,
    )


def exact_steps_for(tip, direction, model: RobotModel = SUNRAM7) -> np.ndarray:
    """Continuous step counts (5,) of the IK solution (eq. 8-9); raises ``UnreachableError``."""
    tip, d = _check_target(tip, direction)
    return model.exact_steps(inverse(tip, d, model))


# --------------------------------------------------------------------------------------------
# the thesis's methods


def round_steps(tip, direction, model: RobotModel = SUNRAM7) -> Discretisation:
    """Table V "Rounded": the nearest integer of each exact step count of the IK solution.

    Parameters
    ----------
    tip : (3,) target needle tip, RBF mm.
    direction : (3,) asked needle direction, RBF (normalised here).

    Raises
    ------
    UnreachableError
        If the IK has no solution within the joint limits, or rounding leaves them.

    Examples
    --------
    >>> r = round_steps([9.90, 109.25, 55.59], [-0.0674, 0.9964, -0.0507])
    >>> r.steps.tolist(), round(r.tip_error_mm, 2)
    ([6, 8, 34, 39, -26], 0.23)
    """
    t0 = time.perf_counter()
    steps = np.rint(exact_steps_for(tip, direction, model)).astype(np.int64)
    if not _in_limits(steps, model):
        raise UnreachableError(
            f"rounded steps {steps.tolist()} leave the joint limits "
            f"[{model.step_lower.tolist()}, {model.step_upper.tolist()}]; use the exact optimiser "
            "instead (`sunram-lab discretise --method optimal`, or optimal_steps in Python)",
            reason="rounding leaves the joint limits",
        )
    res = evaluate_steps(steps, tip, direction, model, method="rounding")
    return dataclasses.replace(res, seconds=time.perf_counter() - t0)


def _start(tip, direction, start, model):
    if start is None:
        return round_steps(tip, direction, model).steps
    start = np.asarray(start)
    model.q_from_steps(start)  # validates integers and shape
    return start.astype(np.int64)


def grid_search(
    tip, direction, model: RobotModel = SUNRAM7, start=None, offsets=GRID_OFFSETS
) -> Discretisation:
    """Table V "Grid": every step vector ``start + o``, o in ``offsets``^5, the least tip error.

    10 offsets per joint give the thesis's 100,000 evaluations, computed in one vectorised FK.
    Configurations beyond a joint limit are skipped (never returned).

    Parameters
    ----------
    tip, direction : the target (RBF mm; any non-zero length).
    start : (5,) int, the centre; default the rounded steps (``round_steps``).
    offsets : the step offsets per joint; default −5..+4 (see the module docstring).

    Returns
    -------
    Discretisation with ``iteration`` = the 1-based index of the first best in
    ``itertools.product(offsets, repeat=5)`` order (joint 1 outermost), as Table V prints it.
    """
    t0 = time.perf_counter()
    tip, d = _check_target(tip, direction)
    centre = _start(tip, direction, start, model)
    off = np.asarray(offsets, dtype=np.int64)
    grid = np.stack(np.meshgrid(*([off] * 5), indexing="ij"), axis=-1).reshape(-1, 5)
    steps = centre + grid
    t, _ = tips_from_steps(steps, model)
    err = np.linalg.norm(t - tip, axis=-1)
    err[~_in_limits(steps, model)] = np.inf
    best = int(np.argmin(err))  # the first of equals, as a strict "<" loop keeps it
    if not np.isfinite(err[best]):
        raise UnreachableError(
            "grid search: every configuration of the 10-per-joint grid leaves the joint limits; "
            "start from steps inside the limits, or use the exact optimiser "
            "(`sunram-lab discretise --method optimal`, or optimal_steps in Python)",
            reason="joint limits",
        )
    res = evaluate_steps(
        steps[best], tip, d, model, method="grid", iteration=best + 1, evaluations=len(steps)
    )
    return dataclasses.replace(res, seconds=time.perf_counter() - t0)


def joint_effect_search(
    tip,
    direction,
    model: RobotModel = SUNRAM7,
    iterations: int = 1000,
    start=None,
    normalise_effects: bool = False,
) -> Discretisation:
    """Table V "Joint": the joint-effect search of Algorithm 2 (eq. 21-22).

    Each iteration at the current steps c (Algorithm 2):

    1. effect vectors ``v_i = t(c + e_i) − t(c)`` of one step of each joint (eq. 21);
    2. target error ``t_e = target − t(c)``; weights ``w_i = v_i · t_e / |t_e|`` (eq. 22);
    3. joints ordered by ``|w_i|``, largest first; the sign of ``w_i`` gives the direction;
    4. for k = 1, 2, ... ("Max Steps"): for the ordered joints, the first ``c + k sign(w_i) e_i``
       not tried before (and within the joint limits) becomes the next iteration's
       configuration.

    Every configuration's error is saved; the result is the best of them.

    Parameters
    ----------
    iterations : number of moves (Table V: 1000).
    start : (5,) int; default the rounded steps (Algorithm 2: "round(exact joint steps)").
    normalise_effects : use ``v_i / |v_i|`` in eq. 22, as the text's "normalized joint effects"
        reads; False (default) is eq. 22 as printed.

    Returns
    -------
    Discretisation with ``iteration`` = the iteration at which the best was reached (0 = start)
    and ``history_mm`` (iterations + 1,) the error of each iteration's configuration.
    """
    t0 = time.perf_counter()
    tip, d = _check_target(tip, direction)
    if int(iterations) < 0:
        raise ValueError(f"iterations: expected a count ≥ 0, got {iterations}")
    c = _start(tip, direction, start, model)
    lo, hi = model.step_lower, model.step_upper
    eye = np.eye(5, dtype=np.int64)
    tried = {tuple(c)}
    history = np.empty(int(iterations) + 1)
    best_err, best_steps, best_it = np.inf, c, 0
    evaluations = 0
    max_k = int(np.max(hi - lo))
    for it in range(int(iterations) + 1):
        # eq. 21: the current tip and the tip after one more step of each joint, in one FK
        t, _ = tips_from_steps(np.vstack([c, c + eye]), model)
        evaluations += 6
        tc = t[0]
        err = float(np.linalg.norm(tip - tc))
        history[it] = err
        if err < best_err:
            best_err, best_steps, best_it = err, c.copy(), it
        if it == int(iterations):
            break
        v = t[1:] - tc  # eq. 21
        te = tip - tc
        if normalise_effects:
            v = v / np.linalg.norm(v, axis=1, keepdims=True)
        w = v @ te / np.linalg.norm(te)  # eq. 22
        order = np.argsort(-np.abs(w), kind="stable")
        sign = np.where(w >= 0, 1, -1)
        moved = False
        for k in range(1, max_k + 1):  # Algorithm 2: "for Max Steps"
            for i in order:  # "for Ordered Joints"
                cand = c + k * sign[i] * eye[i]
                key = tuple(cand)
                if key in tried or cand[i] < lo[i] or cand[i] > hi[i]:
                    continue
                tried.add(key)
                c, moved = cand, True
                break
            if moved:
                break
        if not moved:  # every move along every joint tried: nothing new to visit
            history = history[: it + 1]
            break
    res = evaluate_steps(
        best_steps,
        tip,
        d,
        model,
        method="joint_effect",
        iteration=best_it,
        evaluations=evaluations,
        history_mm=history,
    )
    return dataclasses.replace(res, seconds=time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------
# ours


def _pairs(lo_a, hi_a, lo_b, hi_b, a, b, centre, half, sign_b):
    """Integer pairs (sa, sb) within limits with |a sa + sign_b b sb − centre| ≤ half (+eps)."""
    sa = np.arange(lo_a, hi_a + 1)
    eps = 1e-9
    if sign_b > 0:
        lo = np.ceil((centre - half - a * sa) / b - eps)
        hi = np.floor((centre + half - a * sa) / b + eps)
    else:
        lo = np.ceil((a * sa - centre - half) / b - eps)
        hi = np.floor((a * sa - centre + half) / b + eps)
    lo = np.maximum(lo, lo_b).astype(np.int64)
    hi = np.minimum(hi, hi_b).astype(np.int64)
    count = np.maximum(hi - lo + 1, 0)
    rep_a = np.repeat(sa, count)
    start = np.repeat(lo - np.concatenate([[0], np.cumsum(count)[:-1]]), count)
    rep_b = start + np.arange(count.sum())
    return rep_a, rep_b


def admissible_pairs(
    direction, max_angle_deg: float, model: RobotModel = SUNRAM7, step_lower=None, step_upper=None
):
    """The step pairs that can point the needle within ``max_angle_deg`` of ``direction``.

    A needle angle ≤ α to (yaw0, pitch0) implies |pitch − pitch0| ≤ α (pitch = θ3 − θ4) and
    cos(pitch0) |sin(yaw − yaw0)| ≤ sin α (yaw = θ1 + θ2; the left side is the sine of the
    distance from the asked direction to the needle's vertical plane). Both bands are necessary
    conditions, so every step vector within the tolerance has its (s1, s2) and (s3, s4) here.

    Returns
    -------
    ((s1, s2), (s3, s4)): int arrays of the admissible pairs within the limits (or the box).
    """
    d0 = unit(direction)
    alpha = _check_angle(max_angle_deg)
    lo = model.step_lower if step_lower is None else np.maximum(step_lower, model.step_lower)
    hi = model.step_upper if step_upper is None else np.minimum(step_upper, model.step_upper)
    a = model.step_size
    yaw0, pitch0 = yaw_pitch(d0)
    # pitch band: |a3 s3 − a4 s4 − pitch0| ≤ α
    s3, s4 = _pairs(lo[2], hi[2], lo[3], hi[3], a[2], a[3], pitch0, alpha, -1)
    # yaw band: |Δyaw| ≤ asin(sin α / cos pitch0), valid while α < 90° − |pitch0| (beyond it
    # the needle may point backwards: no yaw band, every (s1, s2) within the limits)
    if alpha < np.pi / 2 - abs(pitch0) and np.sin(alpha) < np.cos(pitch0):
        centre, half_yaw = yaw0, np.arcsin(np.sin(alpha) / np.cos(pitch0))
    else:
        centre, half_yaw = 0.0, 4 * np.pi
    s1, s2 = _pairs(lo[0], hi[0], lo[1], hi[1], a[0], a[1], centre, half_yaw, +1)
    return (s1, s2), (s3, s4)


def yaw_pair_lower_bound_mm(tip, s1, s2, px_lo: float, px_hi: float, model: RobotModel = SUNRAM7):
    """The pruning bound of ``optimal_steps``: no step vector with J1/J2 steps (s1, s2) can put
    the tip closer to ``tip`` than this.

    J1 and J2 turn about z, so tip = R(yaw) X + b with X the tip of the J3/J4/J5 part in the
    frame of the J1/J2 pair; J3 and J4 turn about x and J5 slides along a needle with no x
    component, so X_x stays within [px_lo, px_hi] (13.5 mm for the Sunram 7). Hence
    |tip − tip(s)| ≥ dist(T'_x, [px_lo, px_hi]) with T' = R(−yaw)(tip − b).

    Returns (T' (n, 3), bound (n,) mm) for the pairs (s1, s2) of shape (n,).
    """
    a = model.step_size
    th1, th2 = a[0] * np.asarray(s1), a[1] * np.asarray(s2)
    yaw = th1 + th2
    p1, p2 = model.points_mm[0], model.points_mm[1]
    c1, n1 = np.cos(th1), np.sin(th1)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r = p2 - p1
    bx = p1[0] + c1 * r[0] - n1 * r[1] - (cy * p2[0] - sy * p2[1])
    by = p1[1] + n1 * r[0] + c1 * r[1] - (sy * p2[0] + cy * p2[1])
    ux, uy = tip[0] - bx, tip[1] - by
    tj = np.stack([cy * ux + sy * uy, -sy * ux + cy * uy, np.full(len(yaw), tip[2])], axis=-1)
    bound = np.maximum(np.maximum(px_lo - tj[:, 0], tj[:, 0] - px_hi), 0.0)
    return tj, bound


def optimal_steps(
    tip,
    direction,
    max_angle_deg: float = 2.0,
    model: RobotModel = SUNRAM7,
    step_lower=None,
    step_upper=None,
    chunk: int = 32,
) -> Discretisation:
    """Ours: the least tip error of any step vector with the needle within a tolerance.

    Exhaustive over the joint range (or the box ``step_lower..step_upper``), with the
    certificate of the module docstring.

    Parameters
    ----------
    tip : (3,) target tip, RBF mm.
    direction : (3,) asked needle direction, RBF.
    max_angle_deg : orientation tolerance, degrees, in [0, 45] (default 2°).
    step_lower, step_upper : (5,) int, optional box (default: the joint limits), for checks.
    chunk : (s1, s2) pairs evaluated per vectorised batch.

    Returns
    -------
    Discretisation with ``certificate``. Ties in tip error go to the smaller angle.

    Raises
    ------
    UnreachableError
        If no continuous pose exists (a helper circle of the IK is missed), or the exact pose
        is beyond a joint limit and no step vector within the limits comes within
        ``UNREACHABLE_MISS_MM`` of the tip (``inverse``'s message names the joint), or no step
        vector within the limits points within the tolerance. A pose just past a limit is
        solved: the optimum over the steps inside the limits is returned.

    Examples
    --------
    >>> r = optimal_steps([9.90, 109.25, 55.59], [-0.0674, 0.9964, -0.0507], 2.0)
    >>> bool(r.tip_error_mm < 0.05 and r.angle_deg <= 2.0)
    True
    """
    t0 = time.perf_counter()
    tip, d0 = _check_target(tip, direction)
    alpha = _check_angle(max_angle_deg)
    exact = inverse_batch(tip, d0, model)
    if int(exact.reason) in (1, 2, 8):  # no continuous pose at all: a helper circle is missed
        inverse(tip, d0, model)  # raises, naming the circle
    lo = model.step_lower if step_lower is None else np.maximum(step_lower, model.step_lower)
    hi = model.step_upper if step_upper is None else np.minimum(step_upper, model.step_upper)
    lo, hi = np.asarray(lo, np.int64), np.asarray(hi, np.int64)
    a = model.step_size
    yaw0, pitch0 = yaw_pitch(d0)
    cos_alpha = np.cos(alpha)

    (s1, s2), (s3, s4) = admissible_pairs(d0, max_angle_deg, model, lo, hi)
    n_yaw, n_pitch = len(s1), len(s3)
    none_msg = (
        f"no step vector within the joint limits points within {max_angle_deg}° of "
        f"direction {np.round(d0, 4).tolist()}; allow a larger max_angle_deg"
    )
    if n_yaw == 0 or n_pitch == 0:
        raise UnreachableError(none_msg, reason="orientation tolerance")

    # (s3, s4) part in the frame of the J1/J2 pair: X = P + d5 w (P_x = 13.5, w_x = 0)
    pitch = a[2] * s3 - a[3] * s4
    q34 = np.zeros((n_pitch, 5))
    q34[:, 2], q34[:, 3] = a[2] * s3, a[3] * s4
    p_k, w_k = forward(q34, model, check=False)
    exact_x = bool(np.all(np.abs(w_k[:, 0]) < 1e-12))
    px_lo, px_hi = p_k[:, 0].min(), p_k[:, 0].max()

    yaw = a[0] * s1 + a[1] * s2
    tj, bound = yaw_pair_lower_bound_mm(tip, s1, s2, px_lo, px_hi, model)
    if not exact_x:
        bound = np.zeros(n_yaw)
    order = np.argsort(bound, kind="stable")

    cos_p0, sin_p0 = np.cos(pitch0), np.sin(pitch0)
    cos_pk, sin_pk = np.cos(pitch), np.sin(pitch)
    best = (np.inf, np.inf, None)  # (error, angle, (j, k, s5))
    evaluated = 0
    visited = np.zeros(n_yaw, dtype=bool)
    a5, lo5, hi5 = a[4], lo[4], hi[4]
    for startj in range(0, n_yaw, chunk):
        js = order[startj : startj + chunk]
        if bound[js[0]] >= best[0]:
            break
        js = js[bound[js] < best[0]]
        visited[js] = True
        # exact angle of every (j, k): cos = cos p cos p0 cos Δyaw + sin p sin p0
        cosang = (
            cos_pk[None, :] * cos_p0 * np.cos(yaw[js] - yaw0)[:, None] + sin_pk[None, :] * sin_p0
        )
        ok = cosang >= cos_alpha - _COS_EPS
        jj, kk = np.nonzero(ok)
        evaluated += len(jj)
        if len(jj) == 0:
            continue
        rel = tj[js[jj]] - p_k[kk]  # (M, 3)
        proj = np.sum(rel * w_k[kk], axis=1) / a5  # continuous s5 (eq. J5 along the needle)
        cand = np.stack([np.floor(proj), np.floor(proj) + 1], axis=1)
        cand = np.clip(cand, lo5, hi5)
        resid = rel[:, None, :] - cand[..., None] * a5 * w_k[kk][:, None, :]
        err2 = np.sum(resid**2, axis=-1)
        pick = np.argmin(err2, axis=1)
        e = np.sqrt(err2[np.arange(len(jj)), pick])
        ang = np.arccos(np.clip(cosang[jj, kk], -1.0, 1.0))
        m = np.lexsort((ang, e))[0]
        if (e[m], ang[m]) < best[:2]:
            best = (float(e[m]), float(ang[m]), (js[jj[m]], kk[m], int(cand[m, pick[m]])))
    if best[2] is None:
        raise UnreachableError(none_msg, reason="orientation tolerance")
    if not bool(exact.reachable) and best[0] > UNREACHABLE_MISS_MM:
        try:
            inverse(tip, d0, model)
        except UnreachableError as exc:
            raise UnreachableError(
                f"{exc} The nearest step vector within the joint limits and {max_angle_deg}° "
                f"misses the tip by {best[0]:.2f} mm.",
                reason=exc.reason,
            ) from None
    j, k, s5 = best[2]
    pruned_bound = float(bound[~visited].min()) if not visited.all() else np.inf
    steps = np.array([s1[j], s2[j], s3[k], s4[k], s5], dtype=np.int64)
    cert = OptimalityCertificate(
        max_angle_deg=float(max_angle_deg),
        n_yaw_pairs=n_yaw,
        n_pitch_pairs=n_pitch,
        n_candidates=n_yaw * n_pitch,
        n_evaluated=evaluated,
        pruned_lower_bound_mm=pruned_bound,
    )
    res = evaluate_steps(
        steps, tip, d0, model, method="optimal", certificate=cert, evaluations=evaluated
    )
    return dataclasses.replace(res, seconds=time.perf_counter() - t0)


def brute_force(
    tip, direction, step_lower, step_upper, max_angle_deg: float = 2.0, model: RobotModel = SUNRAM7
) -> Discretisation:
    """Every step vector in the box ``step_lower..step_upper`` (5,), the least tip error.

    The reference ``optimal_steps`` is held to on small boxes. Ties go to the smaller angle.
    """
    t0 = time.perf_counter()
    tip, d0 = _check_target(tip, direction)
    alpha = _check_angle(max_angle_deg)
    lo = np.maximum(np.asarray(step_lower, np.int64), model.step_lower)
    hi = np.minimum(np.asarray(step_upper, np.int64), model.step_upper)
    axes = [np.arange(lo[i], hi[i] + 1) for i in range(5)]
    steps = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 5)
    t, u = tips_from_steps(steps, model)
    err = np.linalg.norm(t - tip, axis=-1)
    ang = np.radians(angle_deg(u, d0))
    ok = ang <= alpha + 1e-9
    if not np.any(ok):
        raise UnreachableError(
            f"brute force: no step vector in the box {lo.tolist()}..{hi.tolist()} points within "
            f"{max_angle_deg}° of the direction; widen the box or the tolerance",
            reason="orientation tolerance",
        )
    idx = np.nonzero(ok)[0]
    best = idx[np.lexsort((ang[idx], err[idx]))[0]]
    res = evaluate_steps(steps[best], tip, d0, model, method="brute_force", evaluations=len(steps))
    return dataclasses.replace(res, seconds=time.perf_counter() - t0)


def pareto_front(
    tip,
    direction,
    max_angle_deg: float = 5.0,
    model: RobotModel = SUNRAM7,
    max_error_mm: float = 1.0,
):
    """The Pareto front of tip error against needle angle, up to ``max_angle_deg``.

    Exact: starting at the tolerance ``max_angle_deg``, the optimum's own angle minus a hair
    is the next tolerance, until no step vector is left or the error exceeds ``max_error_mm``.
    Every step vector within the joint limits, ``max_angle_deg`` and ``max_error_mm`` is
    dominated by (or equal to) a row.

    Returns
    -------
    pandas.DataFrame with columns ``angle_deg``, ``tip_error_mm``, ``steps`` (tuples), sorted
    by increasing angle (so decreasing error).
    """
    import pandas as pd

    rows = []
    alpha = float(max_angle_deg)
    while alpha >= 0:
        try:
            r = optimal_steps(tip, direction, alpha, model)
        except UnreachableError:
            break
        if r.tip_error_mm > max_error_mm:
            break
        if rows and r.angle_deg >= rows[-1]["angle_deg"]:
            break  # no progress (rounding at the tolerance boundary): stop rather than loop
        rows.append(
            {
                "angle_deg": r.angle_deg,
                "tip_error_mm": r.tip_error_mm,
                "steps": tuple(int(s) for s in r.steps),
            }
        )
        alpha = r.angle_deg - max(1e-6, 1e-5 * r.angle_deg)
    return pd.DataFrame(rows[::-1], columns=["angle_deg", "tip_error_mm", "steps"])


def error_at_angle(front, angle_deg_value) -> float:
    """Least tip error (mm) of a ``pareto_front`` table with the needle within an angle (°)."""
    sel = front[front["angle_deg"] <= angle_deg_value + 1e-9]
    return float(sel["tip_error_mm"].min()) if len(sel) else float("inf")
