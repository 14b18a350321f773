"""The pre-operative path (thesis II-D.3, Table II), its integer steps and a 10 Hz schedule.

The pose sequence of Table II, from the configurations at the entry and at the target (same
J1-J4, only J5 differs: the needle goes through tissue in a straight line, J5 last):

====  ==========================================================  ===========================
pose  move                                                        why (II-D.3)
====  ==========================================================  ===========================
0     home Q = (0, 0, 0, 0, −100 mm)                               the calibration's zero
1     J4 to 10°                                                    J3/J4 self-collision
2     J3 and J4 to the target's                                    the z-direction first
3     J1 and J2 to the target's                                    then the XY-plane
4     J5 to the entry                                              retracted until here
5..   J5 in stages of 10 mm                                        ...
last  J5 to the target (the remainder, < 10 mm)                    Table II: 7.88 mm
====  ==========================================================  ===========================

The text of II-D.3 says "Subsequently J1 and J4 can be moved"; Table II moves J1 and J2 in
pose 3 (J4 is already in place after pose 2). The table is followed here.

Every pose is checked against the joint limits (``PlanningError`` names the pose and joint).
``discretise_path`` turns the poses into integer steps (the target's by
``robot.discretise.optimal_steps`` or rounding; the entry and the stages share its J1-J4 steps
so the needle moves along one lattice line), and ``schedule`` into set-points at the
controller's 10 Hz: the pneumatic steppers move at most one step per 0.1 s tick and joint
(II-D.3: 7 m tubes), all joints of a pose segment together, linearly interpolated.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from ..errors import PlanningError, UnreachableError
from ..robot.kinematics import forward
from ..robot.model import SUNRAM7, RobotModel

__all__ = [
    "PathSettings",
    "PlannedPath",
    "DiscretePath",
    "Schedule",
    "plan_path",
    "plan_from_entry",
    "discretise_path",
    "schedule",
]

_JOINTS = ("J1", "J2", "J3", "J4", "J5")
_SAME_LINE_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class PathSettings:
    """Settings of the path (defaults: II-D.3).

    Attributes
    ----------
    j4_clearance_rad : J4's first move, before J3 (II-D.3: 10°).
    stage_mm : J5's stages from the entry to the target (II-D.3: 10 mm).
    stepper_hz : controller step rate per joint (II-D.3: 10 Hz, 7 m tubes).
    min_stage_mm : a remainder shorter than this is merged into the previous stage (so no
        zero-length pose appears when the depth is a multiple of ``stage_mm``).
    """

    j4_clearance_rad: float = np.radians(10.0)
    stage_mm: float = 10.0
    stepper_hz: float = 10.0
    min_stage_mm: float = 1e-6

    def __post_init__(self):
        if not self.stage_mm > 0 or not self.stepper_hz > 0:
            raise ValueError(
                f"stage_mm and stepper_hz must be positive, got stage_mm={self.stage_mm}, "
                f"stepper_hz={self.stepper_hz}"
            )


@dataclasses.dataclass(frozen=True, eq=False)
class PlannedPath:
    """A planned path: poses in joint space and what each does.

    Attributes
    ----------
    q : (P, 5) poses, rad/mm (pose 0 = home).
    labels : (P,) what each pose does.
    entry_pose : index of the entry pose (4 in Table II).
    """

    q: np.ndarray
    labels: tuple[str, ...]
    entry_pose: int

    @property
    def q_entry(self) -> np.ndarray:
        return self.q[self.entry_pose]

    @property
    def q_target(self) -> np.ndarray:
        return self.q[-1]

    def tips_mm(self, model: RobotModel = SUNRAM7) -> np.ndarray:
        """(P, 3) needle tip of each pose, RBF mm (FK)."""
        return forward(self.q, model)[0]

    def table(self) -> pd.DataFrame:
        """The poses in Table II's layout: J1-J4 in degrees, J5 in mm (rounded to 0.01)."""
        deg = np.degrees(self.q[:, :4])
        frame = pd.DataFrame(
            {
                "j1_deg": deg[:, 0],
                "j2_deg": deg[:, 1],
                "j3_deg": deg[:, 2],
                "j4_deg": deg[:, 3],
                "j5_mm": self.q[:, 4],
                "move": list(self.labels),
            },
            index=pd.RangeIndex(len(self.q), name="pose"),
        )
        return frame.round(2)


def plan_path(
    q_entry,
    q_target,
    settings: PathSettings = PathSettings(),
    model: RobotModel = SUNRAM7,
) -> PlannedPath:
    """The Table II pose sequence from the entry and target configurations (II-D.3).

    Parameters
    ----------
    q_entry, q_target : (5,) rad/mm, equal in J1-J4 (one needle line), J5 at the entry
        not beyond the target's.

    Raises
    ------
    PlanningError
        Configurations not on one needle line, entry beyond the target, or a pose outside the
        joint limits (the message names the pose and the joint).

    Examples
    --------
    >>> import numpy as np
    >>> qt = np.array([*np.radians([-12.37, -12.49, 16.67, 37.34]), -31.58])
    >>> qe = qt.copy(); qe[4] = -69.46
    >>> plan_path(qe, qt).table()["j5_mm"].tolist()
    [-100.0, -100.0, -100.0, -100.0, -69.46, -59.46, -49.46, -39.46, -31.58]
    """
    qe = np.asarray(q_entry, dtype=float).reshape(5)
    qt = np.asarray(q_target, dtype=float).reshape(5)
    if not (np.all(np.isfinite(qe)) and np.all(np.isfinite(qt))):
        raise PlanningError("q_entry, q_target: must be finite (rad, mm); solve the IK first")
    if np.max(np.abs(qe[:4] - qt[:4])) > _SAME_LINE_TOL:
        raise PlanningError(
            "q_entry and q_target differ in J1-J4: the needle must enter and reach the target "
            "along one line (only J5 moves in tissue); plan both ends with the same direction"
        )
    if qe[4] > qt[4] + 1e-9:
        raise PlanningError(
            f"the entry (J5 = {qe[4]:.2f} mm) lies beyond the target (J5 = {qt[4]:.2f} mm): "
            "the entry must be before the target along the needle"
        )
    home = np.asarray(model.home_q, dtype=float)
    poses, labels = [home.copy()], ["home"]
    p = home.copy()
    p[3] = settings.j4_clearance_rad
    poses.append(p.copy())
    labels.append(f"J4 to {np.degrees(settings.j4_clearance_rad):g}°")
    p[2:4] = qt[2:4]
    poses.append(p.copy())
    labels.append("J3, J4")
    p[0:2] = qt[0:2]
    poses.append(p.copy())
    labels.append("J1, J2")
    p[4] = qe[4]
    poses.append(p.copy())
    labels.append("J5 to the entry")
    entry_pose = len(poses) - 1
    d5 = qe[4]
    while qt[4] - d5 > settings.stage_mm + settings.min_stage_mm:
        d5 += settings.stage_mm
        p[4] = d5
        poses.append(p.copy())
        labels.append(f"J5 +{settings.stage_mm:g} mm")
    if qt[4] - d5 > settings.min_stage_mm:
        p[4] = qt[4]
        poses.append(p.copy())
        labels.append(f"J5 to the target (+{qt[4] - d5:.2f} mm)")
    else:
        labels[-1] += " (target)"
    q = np.array(poses)
    ok = model.within_limits(q)
    if not ok.all():
        n = int(np.argmin(ok))
        j = int(np.argmax((q[n] < model.lower - 1e-9) | (q[n] > model.upper + 1e-9)))
        raise PlanningError(
            f"pose {n} ({labels[n]}): {model.limit_violation(j, q[n][j])}: choose another "
            "direction or entry"
        )
    return PlannedPath(q=q, labels=tuple(labels), entry_pose=entry_pose)


def plan_from_entry(entry, settings: PathSettings = PathSettings(), model: RobotModel = SUNRAM7):
    """``plan_path`` of an ``entry.Entry`` (its IK at the entry and at the target)."""
    return plan_path(entry.q_entry, entry.q_target, settings, model)


# ------------------------------------------------------------------------------ steps


@dataclasses.dataclass(frozen=True, eq=False)
class DiscretePath:
    """A path as integer step set-points.

    Attributes
    ----------
    steps : (P, 5) int, one row per pose of the ``PlannedPath``.
    q : (P, 5) the configurations they realise, rad/mm.
    target : the ``robot.discretise.Discretisation`` of the target pose.
    tips_rbf_mm : (P, 3) FK of each row, RBF mm.
    planned_tips_rbf_mm : (P, 3) FK of the continuous poses, RBF mm.
    """

    steps: np.ndarray
    q: np.ndarray
    target: object
    tips_rbf_mm: np.ndarray
    planned_tips_rbf_mm: np.ndarray

    @property
    def tip_error_mm(self) -> float:
        """Distance of the last pose's tip from the planned target, mm."""
        return float(self.target.tip_error_mm)

    @property
    def angle_deg(self) -> float:
        return float(self.target.angle_deg)

    def table(self) -> pd.DataFrame:
        """Steps per pose (s1..s5) and the tip deviation from the continuous pose, mm."""
        frame = pd.DataFrame(self.steps, columns=[f"s{i + 1}" for i in range(5)])
        frame.index.name = "pose"
        frame["tip_dev_mm"] = np.linalg.norm(self.tips_rbf_mm - self.planned_tips_rbf_mm, axis=1)
        return frame.round(3)


def discretise_path(
    path: PlannedPath,
    method: str = "optimal",
    max_angle_deg: float = 2.0,
    model: RobotModel = SUNRAM7,
) -> DiscretePath:
    """Integer steps for every pose of a path.

    The target pose is discretised for the planned tip and needle direction by
    ``robot.discretise.optimal_steps`` (``method="optimal"``, within ``max_angle_deg``) or
    ``round_steps`` (``"rounding"``, Table V's baseline). Poses 2-3 take its J1-J4 steps; the
    entry and the stages keep its J1-J4 and step J5 back by the rounded planned distance, so
    the last pose is exactly the discretised target. Home and the 10° J4 pose are rounded
    (home's J5 = −100 mm is not on the fitted J5 lattice: it rounds to the nearest step).

    Raises
    ------
    PlanningError
        No step vector within the limits and tolerance, or a pose's steps outside the limits.
    """
    from ..robot import discretise as disc

    tips, dirs = forward(path.q, model)
    target_tip, target_dir = tips[-1], dirs[-1]
    try:
        if method == "optimal":
            res = disc.optimal_steps(target_tip, target_dir, max_angle_deg, model=model)
        elif method == "rounding":
            res = disc.round_steps(target_tip, target_dir, model=model)
        else:
            raise ValueError(f"method: expected 'optimal' or 'rounding', got {method!r}")
    except UnreachableError as err:
        raise PlanningError(
            f"the target pose cannot be discretised ({err}): widen max_angle_deg or choose "
            "another direction"
        ) from err
    s_t = np.asarray(res.steps, dtype=np.int64)
    steps = np.asarray(model.steps_from_q(path.q), dtype=np.int64)  # home and J4-10° poses
    steps[2:, 2:4] = s_t[2:4]  # J3, J4 from pose 2 on
    steps[3:, 0:2] = s_t[0:2]  # J1, J2 from pose 3 on
    d5_back = np.rint((path.q_target[4] - path.q[path.entry_pose :, 4]) / model.step_size[4])
    steps[path.entry_pose :, 4] = s_t[4] - d5_back.astype(np.int64)
    steps[-1] = s_t
    inside = np.all((steps >= model.step_lower) & (steps <= model.step_upper), axis=1)
    if not inside.all():
        n = int(np.argmin(inside))
        raise PlanningError(
            f"pose {n} ({path.labels[n]}): steps {steps[n].tolist()} outside the joint limits "
            f"[{model.step_lower.tolist()}, {model.step_upper.tolist()}]: choose another entry"
        )
    q = model.q_from_steps(steps)
    return DiscretePath(
        steps=steps,
        q=q,
        target=res,
        tips_rbf_mm=forward(q, model)[0],
        planned_tips_rbf_mm=tips,
    )


@dataclasses.dataclass(frozen=True, eq=False)
class Schedule:
    """Step set-points per controller tick.

    Attributes
    ----------
    setpoints : (T + 1, 5) int; row 0 is the first pose, row t the set-point sent at tick t.
    pose : (T + 1,) int, the pose each row is heading to (reached at its segment's end).
    stepper_hz : ticks per second (II-D.3: 10 Hz).
    pose_ticks : (P,) ticks each pose segment takes (0 for pose 0): its largest joint move.
    """

    setpoints: np.ndarray
    pose: np.ndarray
    stepper_hz: float
    pose_ticks: np.ndarray

    @property
    def tick_s(self) -> float:
        """Seconds per tick."""
        return 1.0 / self.stepper_hz

    @property
    def pose_seconds(self) -> np.ndarray:
        """(P,) seconds each pose takes to reach from the one before."""
        return self.pose_ticks / self.stepper_hz

    @property
    def seconds(self) -> float:
        """Total duration, s."""
        return float(self.pose_ticks.sum() / self.stepper_hz)

    @property
    def times_s(self) -> np.ndarray:
        """(T + 1,) time of each row, s."""
        return np.arange(len(self.setpoints)) / self.stepper_hz

    def table(self) -> pd.DataFrame:
        """Per pose: ticks, seconds, and the cumulative time at which it is reached."""
        return pd.DataFrame(
            {
                "ticks": self.pose_ticks,
                "seconds": self.pose_seconds,
                "reached_at_s": np.cumsum(self.pose_seconds),
            },
            index=pd.RangeIndex(len(self.pose_ticks), name="pose"),
        ).round(2)


def schedule(steps, stepper_hz: float = 10.0) -> Schedule:
    """Set-points at ``stepper_hz`` that visit each pose's steps in turn.

    Within a segment every joint moves together, linearly interpolated and rounded half up
    (``floor(x + 0.5)``, which keeps every per-tick change at most one step); the segment
    takes as many ticks as its largest joint move.

    Parameters
    ----------
    steps : (P, 5) int step vectors (``DiscretePath.steps``).
    stepper_hz : ticks per second (II-D.3: 10 Hz).

    Examples
    --------
    >>> s = schedule([[0, 0, 0, 0, 0], [3, 1, 0, 0, -2]])
    >>> s.setpoints[:, [0, 1, 4]].tolist(), s.seconds
    ([[0, 0, 0], [1, 0, -1], [2, 1, -1], [3, 1, -2]], 0.3)
    """
    s = np.asarray(steps)
    if s.ndim != 2 or s.shape[1] != 5 or not np.issubdtype(s.dtype, np.integer):
        raise ValueError(f"steps: expected (P, 5) integers, got {s.shape} {s.dtype}")
    if not stepper_hz > 0:
        raise ValueError(f"stepper_hz: must be positive, got {stepper_hz}")
    rows, pose, ticks = [s[0]], [0], [0]
    for n in range(1, len(s)):
        delta = s[n] - s[n - 1]
        t_n = int(np.abs(delta).max())
        ticks.append(t_n)
        for t in range(1, t_n + 1):
            rows.append(s[n - 1] + np.floor(delta * t / t_n + 0.5).astype(np.int64))
            pose.append(n)
    return Schedule(
        setpoints=np.array(rows, dtype=np.int64),
        pose=np.array(pose),
        stepper_hz=float(stepper_hz),
        pose_ticks=np.array(ticks),
    )
