"""Forward and inverse kinematics of the Sunram 7 (thesis II-B.1-2, eq. 1-9, Fig. 6-7).

``forward`` is the product of exponentials of eq. 1-7, vectorised over leading axes.
``inverse`` is the thesis's geometric solution: the orientation fixes yaw θ1+θ2 and pitch
θ3−θ4; the XY projection of the offset line (eq. 8) meets the 228 mm circle about J1 (θ1, θ2);
the 60 mm circle about J3 (eq. 9) gives θ3, θ4; J5 is the remaining distance along the needle.
"""

from __future__ import annotations

import numpy as np

from ..errors import UnreachableError
from ..frames import check_points
from .model import SUNRAM7, RobotModel

__all__ = [
    "forward",
    "forward_pose",
    "inverse",
    "inverse_batch",
    "direction_from_q",
    "joint_points",
    "IKResult",
    "REASONS",
]

#: Meaning of ``IKResult.reason`` codes (0 = reachable).
REASONS = (
    "reachable",
    "the offset line's XY projection misses the 228 mm circle about J1 (eq. 8, Fig. 6)",
    "the offset line misses the 60 mm circle about J3 (eq. 9, Fig. 7)",
    "J1 outside its limits",
    "J2 outside its limits",
    "J3 outside its limits",
    "J4 outside its limits",
    "J5 outside its limits",
    "the needle direction is vertical: yaw θ1+θ2 is undefined",
)
_LIMIT_TOL = 1e-9


def _check_q(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.ndim == 0 or q.shape[-1] != 5:
        raise ValueError(
            f"q: expected shape (..., 5) = (θ1, θ2, θ3, θ4 in rad, d5 in mm), got {q.shape}"
        )
    if not np.all(np.isfinite(q)):
        raise ValueError("q: contains NaN or inf; pass finite joint values (rad, mm)")
    return q


def _hat(axis: np.ndarray) -> np.ndarray:
    """ω̂ of eq. 5."""
    return np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])


def _twist_exponential(i: int, theta, model: RobotModel) -> np.ndarray:
    """e^{ξ̂_i θ} (..., 4, 4) of eq. 4-6, literally: the reference path for tests."""
    theta = np.asarray(theta, dtype=float)
    out = np.zeros(theta.shape + (4, 4))
    out[..., 3, 3] = 1.0
    xi = model.twists[i]
    v, w = xi[:3], xi[3:]
    if model.revolute[i]:
        rot = _rodrigues(w, theta)
        out[..., :3, :3] = rot
        out[..., :3, 3] = (np.eye(3) - rot) @ np.cross(w, v)  # eq. 4
    else:
        out[..., :3, :3] = np.eye(3)
        out[..., :3, 3] = theta[..., None] * v  # eq. 3: a pure translation
    return out


def _rodrigues(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """e^{ω̂θ} = I + ω̂ sin θ + ω̂²(1 − cos θ), eq. 6: (..., 3, 3)."""
    w = _hat(axis)
    s = np.sin(theta)[..., None, None]
    c = np.cos(theta)[..., None, None]
    return np.eye(3) + s * w + (1.0 - c) * (w @ w)


def _const_matvec(m: np.ndarray, v: np.ndarray) -> list:
    """Constant (3, 3) matrix times vectors given as 3 rows of (N,); zero entries skipped."""
    out = []
    for a in range(3):
        acc = 0.0
        for b in range(3):
            if m[a, b] != 0.0:
                acc = acc + m[a, b] * v[b]
        out.append(acc)
    return out


def _rotate(axis: np.ndarray, sin: np.ndarray, one_minus_cos: np.ndarray, v: list) -> list:
    """e^{ω̂θ} v = v + ω̂v sin θ + ω̂²v (1 − cos θ), eq. 6 applied to vectors (3 rows of (N,)).

    For an axis along ±x, ±y or ±z (all of Table I's) this is a planar rotation of the other
    two coordinates, computed as such; any other axis takes the general form.
    """
    nonzero = np.flatnonzero(axis)
    if len(nonzero) == 1:
        k = int(nonzero[0])
        a, b = (k + 1) % 3, (k + 2) % 3  # right-handed pair about axis k
        s = sin * np.sign(axis[k])
        c = 1.0 - one_minus_cos
        out = list(v)
        out[a] = c * v[a] - s * v[b]
        out[b] = s * v[a] + c * v[b]
        return out
    w = _hat(axis)
    wv = _const_matvec(w, v)
    wwv = _const_matvec(w @ w, v)
    return [v[a] + sin * wv[a] + one_minus_cos * wwv[a] for a in range(3)]


def _forward_unchecked(q: np.ndarray, model: RobotModel):
    """Tip (..., 3) and direction (..., 3) of g_st(q) = e^{ξ1θ1}...e^{ξ5θ5} g_st(0), eq. 1, 7.

    The product of eq. 1 applied right to left to the tip point p_EE and to the needle axis
    ŷ, so each joint costs one rotation of two (3, N) vectors instead of a 4x4 product
    (the target: FK of 100,000 configurations in < 50 ms). ``forward_pose`` builds the same
    product from 4x4 matrices; the tests hold the two paths to each other.
    """
    batch = q.shape[:-1]
    theta = q.reshape(-1, 5).T  # (5, N)
    n = theta.shape[1]
    tip = [np.full(n, c) for c in model.p_ee_mm]
    direction = [np.zeros(n), np.ones(n), np.zeros(n)]
    for i in range(4, -1, -1):
        if model.revolute[i]:
            point = model.points_mm[i]
            s, c = np.sin(theta[i]), 1.0 - np.cos(theta[i])
            # eq. 4 with v = −ω × q: a rotation about the axis through q_i
            rel = _rotate(model.axes[i], s, c, [tip[a] - point[a] for a in range(3)])
            tip = [rel[a] + point[a] for a in range(3)]
            direction = _rotate(model.axes[i], s, c, direction)
        else:
            tip = [tip[a] + model.axes[i][a] * theta[i] for a in range(3)]  # eq. 3
    tip = np.broadcast_arrays(*tip)
    direction = np.broadcast_arrays(*direction)
    return (
        np.stack(tip, axis=-1).reshape(batch + (3,)),
        np.stack(direction, axis=-1).reshape(batch + (3,)),
    )


def forward(q, model: RobotModel = SUNRAM7, *, check: bool = True):
    """Needle tip and direction of joint configurations (eq. 1-7).

    Parameters
    ----------
    q : array_like (..., 5)
        (θ1, θ2, θ3, θ4) in rad and d5 in mm.
    model : RobotModel
    check : bool
        Validate ``q`` (shape (..., 5), finite). ``check=False`` is the hot-loop path for
        callers that already hold a float (..., 5) array.

    Returns
    -------
    tip : ndarray (..., 3)
        Needle tip in RBF, mm.
    direction : ndarray (..., 3)
        Unit needle direction in RBF (the tool frame's +y, which is +y of RBF at q = 0).

    Examples
    --------
    >>> tip, d = forward([0, 0, 0, 0, 0])
    >>> tip.round(3).tolist(), d.tolist()
    ([13.5, 127.0, 41.0], [0.0, 1.0, 0.0])
    """
    if check:
        q = _check_q(q)
    q = np.asarray(q, dtype=float)
    if q.shape != (5,):
        return _forward_unchecked(q, model)
    # one configuration: the loop asks for the same few poses again and again (the nominal
    # needle of a set-point, the twin's true needle); kept per model, the values as computed
    key = q.tobytes()
    kept = _ONE_POSE.get(id(model))
    if kept is None or kept[0] is not model:
        if len(_ONE_POSE) >= 8:
            _ONE_POSE.clear()
        _ONE_POSE[id(model)] = kept = (model, {})  # the model held: its id stays its own
    out = kept[1].get(key)
    if out is None:
        out = _forward_unchecked(q, model)
        for a in out:
            a.setflags(write=False)
        if len(kept[1]) >= 4096:
            kept[1].clear()
        kept[1][key] = out
    return out[0].copy(), out[1].copy()


#: ``forward``'s single configurations already computed: {id(model): (model, {q bytes: out})}
_ONE_POSE: dict = {}


def forward_pose(q, model: RobotModel = SUNRAM7) -> np.ndarray:
    """The full tool pose ``rbf_from_tcp`` (..., 4, 4) of q (..., 5).

    eq. 1 written out with 4x4 twist exponentials (eq. 4-7), a second code path that the
    tests hold ``forward`` to.
    """
    q = _check_q(q)
    g = _twist_exponential(0, q[..., 0], model)
    for i in range(1, 5):
        g = g @ _twist_exponential(i, q[..., i], model)
    g0 = np.eye(4)
    g0[:3, 3] = model.p_ee_mm  # eq. 7
    return g @ g0


def direction_from_q(q) -> np.ndarray:
    """Needle direction (..., 3) from θ1..θ4 alone: Rz(θ1+θ2) Rx(θ3−θ4) ŷ (no position)."""
    q = np.asarray(q, dtype=float)
    yaw = q[..., 0] + q[..., 1]
    pitch = q[..., 2] - q[..., 3]
    return np.stack(
        [-np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), np.sin(pitch)], axis=-1
    )


def joint_points(q, model: RobotModel = SUNRAM7) -> np.ndarray:
    """RBF positions (..., 5, 3) of the chain for drawing: the axis points q1..q4 moved by
    the joints before them (eq. 9 for J3), then the needle tip (mm)."""
    q = _check_q(q)
    poses = [np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4))]
    for i in range(4):
        poses.append(poses[-1] @ _twist_exponential(i, q[..., i], model))
    points = [
        np.einsum("...ij,j->...i", poses[i][..., :3, :3], model.points_mm[i]) + poses[i][..., :3, 3]
        for i in range(4)
    ]
    tip, _ = _forward_unchecked(q, model)
    return np.stack(points + [tip], axis=-2)


class IKResult:
    """Configurations of a batch of IK problems with a reachability mask.

    Attributes
    ----------
    q : ndarray (..., 5), rad/mm; NaN where no configuration exists (``reason`` 1, 2 or 8);
        the computed (out-of-limit) values where only a joint limit failed.
    reachable : ndarray (...) bool
    reason : ndarray (...) int, index into ``REASONS`` (0 where reachable; the first failure).
    """

    __slots__ = ("q", "reachable", "reason")

    def __init__(self, q, reachable, reason):
        self.q = q
        self.reachable = reachable
        self.reason = reason

    def __repr__(self) -> str:
        n = self.reachable.size
        return f"IKResult({int(self.reachable.sum())} of {n} reachable)"


def _solve(tip: np.ndarray, direction: np.ndarray, model: RobotModel) -> IKResult:
    d = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    horiz = np.hypot(d[..., 0], d[..., 1])
    vertical = horiz < 1e-12
    yaw = np.arctan2(-d[..., 0], d[..., 1])  # θ1 + θ2
    pitch = np.arctan2(d[..., 2], horiz)  # θ3 − θ4
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    h = np.stack([-sy, cy], axis=-1)  # unit XY direction of the needle

    # eq. 8: p̂0 = p0 + R_EE (−13.5, 0, −15): the parallel line through the J2/J3/J4 axes.
    q2, q3, q4, q1 = model.points_mm[1], model.points_mm[2], model.points_mm[3], model.points_mm[0]
    off_x = q2[0] - model.p_ee_mm[0]
    off_z = q4[2] - model.p_ee_mm[2]
    # R_EE = Rz(yaw) Rx(pitch); its columns applied to (off_x, 0, off_z)
    p_hat = tip + np.stack(
        [off_x * cy - off_z * (-sy * sp), off_x * sy - off_z * (cy * sp), off_z * cp], axis=-1
    )

    # Fig. 6: the projected line a + λh meets the circle of radius |q2 − q1| about J1.
    r1 = np.hypot(*(q2[:2] - q1[:2]))
    a = p_hat[..., :2]
    w = a - q1[:2]
    hw = np.sum(h * w, axis=-1)
    disc1 = hw**2 - (np.sum(w * w, axis=-1) - r1**2)
    miss1 = disc1 < 0
    lam = -hw - np.sqrt(np.where(miss1, 0.0, disc1))  # the near (robot-side) intersection
    b = a + lam[..., None] * h  # axis of J2 in XY
    u = (b - q1[:2]) / r1
    u0 = (q2[:2] - q1[:2]) / r1
    theta1 = np.arctan2(u0[0] * u[..., 1] - u0[1] * u[..., 0], np.sum(u0 * u, axis=-1))
    theta2 = np.angle(np.exp(1j * (yaw - theta1)))

    # Fig. 7, in the vertical plane of the needle (s along h from the J2 axis, z up).
    # eq. 9: J3's axis lies on the projected line, |q3 − q2| behind the J2 axis (in XY).
    s3 = -np.hypot(*(q3[:2] - q2[:2]))
    z3 = q3[2]
    r3 = np.hypot(q4[1] - q3[1], q4[2] - q3[2])  # 60 mm: J3 axis to J4 axis
    s_a = -lam
    wz = np.stack([s_a - s3, p_hat[..., 2] - z3], axis=-1)
    e = np.stack([cp, sp], axis=-1)
    ew = np.sum(e * wz, axis=-1)
    disc3 = ew**2 - (np.sum(wz * wz, axis=-1) - r3**2)
    miss3 = disc3 < 0
    mu = -ew + np.sqrt(np.where(miss3, 0.0, disc3))  # the forward intersection (largest y)
    j4 = wz + mu[..., None] * e  # J4 axis relative to J3 axis, (s, z)
    theta3 = np.arctan2(j4[..., 1], j4[..., 0])
    theta4 = theta3 - pitch

    # J5: the remaining distance along the needle from the tip at d5 = 0.
    q = np.stack([theta1, theta2, theta3, theta4, np.zeros_like(theta1)], axis=-1)
    no_solution = miss1 | miss3 | vertical
    q = np.where(no_solution[..., None], 0.0, q)
    tip0, _ = _forward_unchecked(q, model)
    q[..., 4] = np.sum((tip - tip0) * d, axis=-1)

    reason = np.zeros(tip.shape[:-1], dtype=np.int64)
    outside = (q < model.lower - _LIMIT_TOL) | (q > model.upper + _LIMIT_TOL)
    for i in range(4, -1, -1):  # the first failing joint wins
        reason = np.where(outside[..., i], 3 + i, reason)
    reason = np.where(miss3, 2, reason)
    reason = np.where(miss1, 1, reason)
    reason = np.where(vertical, 8, reason)
    q = np.where(no_solution[..., None], np.nan, q)
    return IKResult(q=q, reachable=reason == 0, reason=reason)


def inverse_batch(tip, direction, model: RobotModel = SUNRAM7) -> IKResult:
    """IK of many (tip, direction) pairs without raising: configurations and a mask.

    Parameters
    ----------
    tip : array_like (..., 3), RBF mm
    direction : array_like (..., 3), RBF, any non-zero length (normalised here)

    Returns
    -------
    IKResult with ``q`` (..., 5), ``reachable`` (...) and ``reason`` (...).
    """
    tip = check_points(tip, "tip")
    direction = check_points(direction, "direction")
    tip, direction = np.broadcast_arrays(tip, direction)
    if np.any(np.linalg.norm(direction, axis=-1) < 1e-12):
        raise ValueError("direction: has zero length; pass a needle direction vector")
    return _solve(tip, direction, model)


def inverse(tip, direction, model: RobotModel = SUNRAM7) -> np.ndarray:
    """Joint configuration that puts the needle tip at ``tip`` pointing along ``direction``.

    The thesis's geometric IK (eq. 8-9, Fig. 6-7).

    Parameters
    ----------
    tip : array_like (..., 3)
        Target needle-tip position in RBF, mm.
    direction : array_like (..., 3)
        Needle direction in RBF (normalised here).

    Returns
    -------
    q : ndarray (..., 5), rad/mm

    Raises
    ------
    UnreachableError
        If any pair misses a helper circle or needs a joint beyond its limits; the message
        names the circle or the joint, its value and its limits. ``inverse_batch`` does not raise.
    ValueError
        On a wrong shape or non-finite input.

    Examples
    --------
    III-5's target (printed: 0.16, 0.05, 0.20, 0.52 rad, -35.64 mm, which is the discretised pose;
    see notebook 01):

    >>> import numpy as np
    >>> q = inverse([33.47, 94.32, 23.93], [-0.20, 0.93, -0.32])
    >>> np.round(q, 3).tolist()
    [0.162, 0.05, 0.205, 0.53, -35.607]
    """
    res = inverse_batch(tip, direction, model)
    if not np.all(res.reachable):
        idx = tuple(np.argwhere(~res.reachable)[0]) if res.reachable.ndim else ()
        code = int(res.reason[idx])
        t = np.broadcast_to(np.asarray(tip, float), res.q.shape[:-1] + (3,))[idx]
        dvec = np.broadcast_to(np.asarray(direction, float), res.q.shape[:-1] + (3,))[idx]
        where = f"tip {np.round(t, 2).tolist()} mm, direction {np.round(dvec, 3).tolist()}"
        n_bad = int((~res.reachable).sum())
        extra = (
            f" ({n_bad} of {res.reachable.size} pairs unreachable)" if res.reachable.ndim else ""
        )
        if 3 <= code <= 7:
            detail = model.limit_violation(code - 3, float(res.q[idx][code - 3]))
        else:
            detail = REASONS[code]
        raise UnreachableError(
            f"unreachable: {where}: {detail}{extra}. Choose another needle direction, or a "
            "target inside the robot's workspace.",
            reason=REASONS[code],
        )
    return res.q
