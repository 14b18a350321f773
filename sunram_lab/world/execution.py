"""A plan run open loop on the simulated robot, written once (III-5's feed-forward run, the
closed-loop study's open-loop arm, the twin's truth behind a session).

``reached_history`` is the robot error model (``robot_error.reached_q``) over a history of
set-points, each in tissue where the nominal tip's signal in the phantom is above a threshold:
the in-process robot (``twin.devices.SimulatedRobot``, every 10 Hz tick), the board
(``twin.board``, every set-point reached) and ``twin.lab.twin_truth`` call it.

``open_loop`` runs a ``procedure.Plan``'s steps as 10 Hz ticks (``planning.schedule``,
II-D.3) from a start (home, or the plan's first pose) and returns the reached configuration of
every tick and the physical needle at the end. Which ticks load J5 in tissue (term (d)) is one
of two rules: ``"scene"`` (the nominal tip's signal above ``TISSUE_SIGNAL``, as the in-process
robot decides) or ``"plan"`` (ticks past the plan's entry pose with the nominal tip beyond the
planned entry along the planned direction: III-5's run, to which the ``thesis`` preset is
fitted; the two differ at the tick that reaches the entry, one missed step on some draws).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..planning.path import Schedule, schedule
from ..robot.kinematics import forward
from ..robot.model import SUNRAM7, RobotModel
from .realtime import Needle
from .robot_error import ErrorDraw, RobotErrorModel, reached_q, true_needle
from .scene import Scene, intensity_rbf

__all__ = [
    "TISSUE_SIGNAL",
    "TISSUE_RULES",
    "reached_history",
    "in_tissue_history", "OpenLoopRun", "open_loop"]

#: a set-point whose nominal tip has at least this signal is "in tissue" (PVC = 1, air = 0)
TISSUE_SIGNAL = 0.35
TISSUE_RULES = ("scene", "plan")


def reached_history(
    setpoints,
    scene: Scene,
    errors: RobotErrorModel,
    draw: ErrorDraw,
    model: RobotModel = SUNRAM7,
    tissue_signal: float = TISSUE_SIGNAL,
) -> np.ndarray:
    """(T, 5) rad/mm reached along a history of set-points (T, 5) int, each in tissue where
    its nominal tip's signal exceeds ``tissue_signal``."""
    history = np.asarray(setpoints, dtype=np.int64).reshape(-1, 5)
    in_tissue = in_tissue_history(history, scene, model, tissue_signal)
    return reached_q(history, errors, draw, in_tissue, model)


def in_tissue_history(
    setpoints, scene: Scene, model: RobotModel = SUNRAM7, tissue_signal: float = TISSUE_SIGNAL
) -> np.ndarray:
    """(T,) bool: which set-points of a history (T, 5) int have their nominal tip in tissue
    (its signal in ``scene`` above ``tissue_signal``)."""
    history = np.asarray(setpoints, dtype=np.int64).reshape(-1, 5)
    tips = forward(model.q_from_steps(history), model, check=False)[0]
    return intensity_rbf(scene, tips) > tissue_signal


@dataclasses.dataclass(frozen=True, eq=False)
class OpenLoopRun:
    """Attributes
    ----------
    schedule : the ticks run (``planning.Schedule``; its ``pose`` counts the start as pose 0
        when a start was given).
    first_pose : the schedule's pose index of the plan's first pose (1 with a start, else 0).
    q_reached : (T, 5) the configuration reached at every tick, rad/mm.
    pose_tick : (P,) the last tick of each plan pose.
    needle : the physical needle at the last tick (RBF, true frame).
    seconds : the run's duration at the schedule's rate, s.
    """

    schedule: Schedule
    first_pose: int
    q_reached: np.ndarray
    pose_tick: np.ndarray
    needle: Needle
    seconds: float

    @property
    def q_poses(self) -> np.ndarray:
        """(P, 5) the configuration reached at each plan pose."""
        return self.q_reached[self.pose_tick]


def open_loop(
    plan,
    scene: Scene,
    errors: RobotErrorModel,
    draw: ErrorDraw,
    *,
    model: RobotModel = SUNRAM7,
    stepper_hz: float = 10.0,
    start_steps=None,
    tissue: str = "scene",
) -> OpenLoopRun:
    """Run ``plan.path_steps`` (a ``procedure.Plan``) open loop (module docstring).

    Parameters
    ----------
    start_steps : (5,) int where the robot starts (home for a whole procedure); None: at the
        plan's first pose.
    tissue : the in-tissue rule, ``"scene"`` or ``"plan"`` (``TISSUE_RULES``).
    """
    if tissue not in TISSUE_RULES:
        raise ValueError(f"tissue: expected one of {TISSUE_RULES}, got {tissue!r}")
    steps = np.asarray(plan.path_steps, dtype=np.int64)
    first = 0 if start_steps is None else 1
    seq = steps if start_steps is None else np.vstack([np.asarray(start_steps, np.int64), steps])
    sched = schedule(seq, stepper_hz)
    if tissue == "scene":
        q_true = reached_history(sched.setpoints, scene, errors, draw, model)
    else:
        tips = forward(model.q_from_steps(sched.setpoints), model)[0]
        planned_tips, planned_dirs = forward(model.q_from_steps(steps), model)
        depth = (tips - planned_tips[plan.entry_pose]) @ planned_dirs[-1]
        in_tissue = (sched.pose > plan.entry_pose + first) & (depth > 0)
        q_true = reached_q(sched.setpoints, errors, draw, in_tissue, model)
    # the last tick at or before each pose (a pose equal to the one before takes no tick)
    pose_tick = np.searchsorted(sched.pose, np.arange(first, len(seq)), side="right") - 1
    seconds = 0.0
    for n in sched.pose_ticks[1:]:  # move by move, as the robot's clock advances
        seconds = seconds + int(n) / float(stepper_hz)
    return OpenLoopRun(
        schedule=sched,
        first_pose=first,
        q_reached=q_true,
        pose_tick=pose_tick,
        needle=true_needle(q_true[-1], scene, errors, model),
        seconds=seconds,
    )
