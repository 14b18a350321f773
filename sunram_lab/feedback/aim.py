"""Aiming the needle in steps: the joint calibration fitted to an estimate, the tip's Jacobian in
steps, the bounded integer correction in tissue and the aim at a shifted tip.

The closed loop (``feedback.policy``, ``procedure.intraop``) uses these; they are pure functions
of the robot model and the numbers given, and each is tested on its own
(``tests/feedback/test_loop.py``).
"""

from __future__ import annotations

import numpy as np

from ..robot.kinematics import forward
from ..robot.model import SUNRAM7, RobotModel
from .kalman import normalised_direction

__all__ = [
    "joint_offset_from_estimate",
    "lateral_part",
    "tip_jacobian",
    "tip_jacobian_at",
    "in_tissue_correction",
    "aim_by_jacobian",
]


def joint_offset_from_estimate(
    q_commanded,
    x_estimate,
    P=None,
    prior_sd=None,
    q_start=None,
    model: RobotModel = SUNRAM7,
    iterations: int = 6,
) -> np.ndarray:
    """The joint calibration δ (5,) rad/mm such that FK(q_commanded + δ) fits the estimate.

    A maximum a-posteriori fit: Gauss-Newton on the estimate's residual whitened by its
    covariance, ``L⁻¹ (FK(q + δ) − x̂)`` with ``P = L Lᵀ``, plus the prior ``δ / prior_sd``
    (joint offsets of a few steps: zero offsets, sag, a joint short of its set-point). Without
    the prior a tip offset seen 10 mm into tissue is explained as well by a parallel shift of
    the needle (J3 and J4 turned together) as by the pitch error that caused it; the prior picks
    the few-steps explanation. Numerical Jacobian from one vectorised FK of six configurations.
    Never raises for an estimate outside the workspace: it returns the best fit.

    Parameters
    ----------
    q_commanded : (5,) the commanded configuration, rad/mm.
    x_estimate : (6,) the needle estimate (tip RBF mm, direction; normalised here).
    P : (6, 6) its covariance (default: 0.5 mm and 0.02 per direction component).
    prior_sd : (5,) prior standard deviation of δ, rad/mm (default: no prior).
    q_start : where the iteration starts (default: the commanded q).
    """
    qc = np.asarray(q_commanded, float)
    x = normalised_direction(x_estimate)
    if P is None:
        P = np.diag([0.25] * 3 + [4e-4] * 3)
    L_inv = np.linalg.inv(np.linalg.cholesky(np.asarray(P, float) + 1e-12 * np.eye(6)))
    w_prior = None if prior_sd is None else 1.0 / np.asarray(prior_sd, float)
    q = qc.copy() if q_start is None else np.asarray(q_start, float).copy()
    h = np.array([1e-6, 1e-6, 1e-6, 1e-6, 1e-4])
    for _ in range(iterations):
        qs = np.vstack([q, q + np.diag(h)])
        tips, dirs = forward(qs, model, check=False)
        res = (np.concatenate([tips - x[:3], dirs - x[3:]], axis=1)) @ L_inv.T
        J = ((res[1:] - res[0]) / h[:, None]).T  # (6, 5)
        r = res[0]
        if w_prior is not None:
            J = np.vstack([J, np.diag(w_prior)])
            r = np.concatenate([r, w_prior * (q - qc)])
        dq = np.linalg.lstsq(J, -r, rcond=None)[0]
        q = q + dq
        if np.max(np.abs(dq[:4])) < 1e-9 and abs(dq[4]) < 1e-6:
            break
    return q - qc


def lateral_part(v: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The part of ``v`` (3,) across the unit direction ``d``."""
    return v - float(v @ d) * d


def tip_jacobian(steps, model: RobotModel = SUNRAM7) -> np.ndarray:
    """(3, 5) the tip's displacement per step of each joint at the step vector ``steps``, mm
    (central differences of FK over one step)."""
    return tip_jacobian_at(np.asarray(steps, float), model)


def in_tissue_correction(
    steps,
    error_rbf_mm,
    bound_steps,
    one_sided_sign,
    *,
    max_j5_steps: int,
    model: RobotModel = SUNRAM7,
    j1_j4_range_steps: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """The integer step change that best moves the tip by ``error_rbf_mm`` within the bound.

    Exhaustive over J1-J4 changes of at most ``bound_steps`` (4,) each (and at most
    ``j1_j4_range_steps``), a joint with ``one_sided_sign`` (4,) of +1 / -1 only that way and
    with 0 not at all (NaN: both ways); J5 for each candidate rounded to the remaining
    along-needle error, within ``max_j5_steps``. The tip moves by ``tip_jacobian`` · change
    (linear over a few steps); the cost is the squared remaining error plus 1e-3 mm² per step
    moved (the smaller move among equals).

    Returns
    -------
    (change (5,) int, predicted remaining error (3,) mm).
    """
    J = tip_jacobian(steps, model)
    e = np.asarray(error_rbf_mm, float)
    axes = []
    for j in range(4):
        b = int(min(max(bound_steps[j], 0), j1_j4_range_steps))
        s = one_sided_sign[j]
        if np.isnan(s):
            axes.append(np.arange(-b, b + 1))
        elif s > 0:
            axes.append(np.arange(0, b + 1))
        elif s < 0:
            axes.append(np.arange(-b, 1))
        else:
            axes.append(np.zeros(1, dtype=np.int64))
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 4)
    r = e[None, :] - grid @ J[:, :4].T  # (n, 3)
    j5 = J[:, 4]
    n5 = np.clip(np.rint(r @ j5 / float(j5 @ j5)), -max_j5_steps, max_j5_steps)
    r = r - n5[:, None] * j5[None, :]
    cost = np.einsum("ij,ij->i", r, r) + 1e-3 * (np.abs(grid).sum(axis=1) + np.abs(n5))
    k = int(np.argmin(cost))
    change = np.concatenate([grid[k], [n5[k]]]).astype(np.int64)
    return change, r[k]


def aim_by_jacobian(
    steps, tip_rbf_mm, model: RobotModel = SUNRAM7, iterations: int = 8
) -> np.ndarray:
    """A step vector near ``steps`` whose nominal tip is nearest ``tip_rbf_mm``.

    Damped least squares in steps (the smallest change of J1-J5 that moves the tip there,
    ``tip_jacobian`` re-evaluated each iteration, inside the joint limits), rounded, then the
    best of the J1-J4 roundings one step either way (J5 along the rest).
    """
    lo, hi = model.step_lower.astype(float), model.step_upper.astype(float)
    target = np.asarray(tip_rbf_mm, float)
    x = np.asarray(steps, float).copy()
    for _ in range(iterations):
        tip = forward(x * model.step_size, model, check=False)[0]
        r = target - tip
        if np.linalg.norm(r) < 1e-3:
            break
        J = tip_jacobian_at(x, model)
        dx = J.T @ np.linalg.solve(J @ J.T + 1e-3 * np.eye(3), r)
        x = np.clip(x + dx, lo, hi)
    base = np.clip(np.rint(x), lo, hi).astype(np.int64)
    grid = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 4, indexing="ij"), -1).reshape(-1, 4)
    cand = np.repeat(base[None], len(grid), axis=0)
    cand[:, :4] = np.clip(cand[:, :4] + grid, model.step_lower[:4], model.step_upper[:4])
    tips, dirs = forward(model.q_from_steps(cand), model, check=False)
    n5 = np.rint(np.einsum("ij,ij->i", target - tips, dirs) / model.step_size[4])
    cand[:, 4] = np.clip(cand[:, 4] + n5.astype(np.int64), model.step_lower[4], model.step_upper[4])
    tips = forward(model.q_from_steps(cand), model, check=False)[0]
    return cand[int(np.argmin(np.linalg.norm(tips - target, axis=1)))].copy()


def tip_jacobian_at(x, model: RobotModel) -> np.ndarray:
    """``tip_jacobian`` at fractional steps ``x`` (5,), unchecked."""
    q = np.asarray(x, float) * model.step_size
    h = np.diag(model.step_size)
    tips = forward(np.vstack([q + h, q - h]), model, check=False)[0]
    return ((tips[:5] - tips[5:]) / 2.0).T
