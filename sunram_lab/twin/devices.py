"""The twin's robot and scanner behind the calls the closed loop makes (``procedure.intraop``).

``SimClock``
    the simulated time base: the robot's moves and the scanner's frames advance it; the loop
    reads it as its ``clock``.
``SimulatedRobot``
    ``move_to(steps) -> acknowledged steps``: refuses set-points outside the joint limits (as the
    controller does), runs the move as 10 Hz ticks (``planning.schedule``), and keeps the tick
    history so that the *reached* configuration of every tick follows from the whole command
    history through the error model (``world.robot_error.reached_q``: zero offsets, J4 sag, J3
    short of its set-point on the side it came from, J5 steps missed in tissue);
    ``needle_at(t)`` is the physical needle (with deflection, ``true_needle``) at time t.
``SimulatedScanner``
    ``acquire(plane) -> frame | None``: real-time frames every ``frame_interval_s`` (30 Hz), each
    acquired at the plane last asked for *before its acquisition* with the needle as it was
    *then*, and delivered ``latency`` later (``RealtimeSequence``): so the first frames after a
    request or a move are stale, as on the scanner. Frames can be dropped (``drop`` a
    probability, or a callable of the frame index, e.g. every other frame); when none arrives
    within ``timeout_s`` the call returns None. Frames are rendered lazily (``SimFrame``): a
    frame the loop discards by its timestamp costs no rendering.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from ..errors import ControllerError
from ..feedback.scanplane import ScanPlane
from ..planning.path import schedule
from ..robot.model import SUNRAM7, RobotModel
from ..world.execution import in_tissue_history
from ..world.realtime import Needle, RealtimeSettings, render_frame, rounded_plane
from ..world.robot_error import ErrorDraw, RobotErrorModel, insertion_index, reached_q, true_needle
from ..world.scene import Scene

__all__ = ["SimClock", "SimulatedRobot", "SimulatedScanner", "SimFrame"]

class SimClock:
    """Simulated seconds; ``clock()`` reads it, ``advance_to`` moves it forward only."""

    def __init__(self, start_s: float = 0.0):
        self.now_s = float(start_s)

    def __call__(self) -> float:
        return self.now_s

    def advance_to(self, t_s: float) -> None:
        self.now_s = max(self.now_s, float(t_s))


class SimulatedRobot:
    """The Sunram 7 of the twin behind ``move_to`` (module docstring).

    Parameters
    ----------
    scene : the phantom (decides which ticks are in tissue, and the needle's deflection).
    errors, draw : the ``RobotErrorModel`` and its random parts.
    clock : the ``SimClock``.
    model : the robot.
    start_steps : (5,) int where the robot starts (default: home).
    stepper_hz : set-point ticks per second (II-D.3: 10 Hz).
    tissue : ``world.tissue.Tissue`` (bending in tissue, the lesion's motion, tracks, bubbles);
        None: a rigid needle in a still phantom.
    """

    def __init__(
        self,
        scene: Scene,
        errors: RobotErrorModel,
        draw: ErrorDraw,
        clock: SimClock,
        model: RobotModel = SUNRAM7,
        start_steps=None,
        stepper_hz: float = 10.0,
        tissue=None,
    ):
        self.tissue = tissue
        self.scene, self.errors, self.draw, self.clock, self.model = (
            scene,
            errors,
            draw,
            clock,
            model,
        )
        self.stepper_hz = float(stepper_hz)
        s0 = model.steps_from_q(model.home_q) if start_steps is None else np.asarray(start_steps)
        self._ticks = [np.asarray(s0, dtype=np.int64).reshape(5)]
        self._times = [clock()]
        self._q_true = None
        self.sent: list[np.ndarray] = []

    def move_to(self, steps) -> np.ndarray:
        """Run to the set-point ``steps`` (5,) int at 10 Hz; return it as acknowledged.

        Raises
        ------
        ControllerError
            when the set-point is not 5 integers within the joint limits (nothing moves).
        """
        s = np.asarray(steps)
        if s.shape != (5,) or not np.issubdtype(s.dtype, np.integer):
            raise ControllerError(f"set-point: expected 5 integer steps, got {s!r}")
        if np.any(s < self.model.step_lower) or np.any(s > self.model.step_upper):
            raise ControllerError(
                f"set-point {s.tolist()} outside the joint limits "
                f"[{self.model.step_lower.tolist()}, {self.model.step_upper.tolist()}]: refused"
            )
        self.sent.append(s.astype(np.int64).copy())
        sched = schedule(np.stack([self._ticks[-1], s.astype(np.int64)]), self.stepper_hz)
        t0 = self.clock()
        for k, row in enumerate(sched.setpoints[1:], start=1):
            self._ticks.append(row)
            self._times.append(t0 + k / self.stepper_hz)
        self._q_true = None
        self.clock.advance_to(t0 + (len(sched.setpoints) - 1) / self.stepper_hz)
        return s.astype(np.int64).copy()

    @property
    def tick_steps(self) -> np.ndarray:
        """(T, 5) int: every tick's set-point so far."""
        return np.array(self._ticks, dtype=np.int64)

    @property
    def tick_times_s(self) -> np.ndarray:
        return np.array(self._times)

    def reached_q(self) -> np.ndarray:
        """(T, 5) rad/mm: the configuration really reached at every tick (the error model over
        the whole command history)."""
        if self._q_true is None:
            ticks = self.tick_steps
            in_tissue = in_tissue_history(ticks, self.scene, self.model)
            self._q_true = reached_q(ticks, self.errors, self.draw, in_tissue, self.model)
            self._insertion = insertion_index(in_tissue)
        return self._q_true

    def q_at(self, t_s: float) -> np.ndarray:
        """(5,) the reached configuration at time ``t_s`` (the last tick at or before it)."""
        i = int(np.searchsorted(self._times, t_s, side="right")) - 1
        return self.reached_q()[max(i, 0)]

    def needle_at(self, t_s: float) -> Needle:
        """The physical needle (RBF, true frame) at time ``t_s`` (its deflection that of the
        insertion it belongs to, when the error model draws it per insertion)."""
        q = tuple(self.q_at(t_s))
        k = 0
        e = self.errors
        if e.deflection_per_insertion is not None or e.deflection_azimuth_sd_deg > 0:
            i = int(np.searchsorted(self._times, t_s, side="right")) - 1
            k = int(self._insertion[max(i, 0)])
        if self.tissue is not None:  # world.tissue: the shaft bends under in-tissue moves
            return self.tissue.needle_at(self, t_s, _needle(self, q, k))
        return _needle(self, q, k)


def _needle(robot: SimulatedRobot, q: tuple, insertion: int = 0) -> Needle:
    cache = robot.__dict__.setdefault("_needles", {})
    if (q, insertion) not in cache:
        cache[(q, insertion)] = true_needle(
            np.array(q), robot.scene, robot.errors, robot.model,
            draw=robot.draw, insertion=insertion,
        )
    return cache[(q, insertion)]


@dataclasses.dataclass(eq=False)
class SimFrame:
    """A real-time frame of the twin, rendered on first access to ``pixels``.

    Attributes
    ----------
    plane : the ``ScanPlane`` it was acquired at.
    acquired_s, delivered_s : timestamps on the ``SimClock``, s.
    index : the frame's number in the sequence.
    needle : the physical needle at acquisition (twin only, never given to the loop's logic).
    acquired_plane : where it was really acquired, when ``plane`` (the reported one) is
        rounded (twin only; None: ``plane``).
    """

    plane: ScanPlane
    acquired_s: float
    delivered_s: float
    index: int
    needle: Needle
    _render: object = dataclasses.field(repr=False, default=None)
    acquired_plane: ScanPlane | None = dataclasses.field(repr=False, default=None)
    _pixels: np.ndarray | None = dataclasses.field(repr=False, default=None)

    @property
    def pixels(self) -> np.ndarray:
        if self._pixels is None:
            self._pixels = self._render(self)
        return self._pixels

    @property
    def spacing_mm(self) -> np.ndarray:
        return self.plane.pixel_spacing_mm


class SimulatedScanner:
    """The twin's real-time scanner behind ``acquire(plane)`` (module docstring).

    Parameters
    ----------
    scene : the phantom.
    rbf_from_pcs_true : (4, 4) the twin's true PCS -> RBF.
    robot : the ``SimulatedRobot`` (its ``needle_at``).
    clock : the shared ``SimClock``.
    rng : image noise and latencies.
    settings : ``RealtimeSettings`` (SNR, artefact, the sequence's frame interval and latency).
    drop : probability that a frame is lost, or a callable ``index -> bool``.
    timeout_s : how long ``acquire`` waits for a frame before returning None, s.
    reported_plane_decimals : the frame reports its slice position rounded to this many
        decimals of a mm (None: exact; world field ``imaging.reported_plane_decimals``).
    """

    def __init__(
        self,
        scene: Scene,
        rbf_from_pcs_true,
        robot: SimulatedRobot,
        clock: SimClock,
        rng: np.random.Generator,
        settings: RealtimeSettings = RealtimeSettings(),  # noqa: B008 (frozen)
        drop=0.0,
        timeout_s: float = 1.0,
        reported_plane_decimals: int | None = None,
    ):
        self.scene, self.t_true, self.robot, self.clock, self.rng = (
            scene,
            np.asarray(rbf_from_pcs_true, float),
            robot,
            clock,
            rng,
        )
        self.settings = settings
        self.drop = drop
        self.timeout_s = float(timeout_s)
        self.reported_plane_decimals = reported_plane_decimals
        self._requests: list[tuple[float, ScanPlane]] = []
        self._next = 0  # next frame index not yet handed out or skipped
        self._last_delivered = -math.inf
        self.delivered = 0
        self.dropped = 0
        self.rendered = 0

    def _dropped(self, k: int) -> bool:
        if callable(self.drop):
            return bool(self.drop(k))
        return bool(self.drop > 0 and self.rng.random() < self.drop)

    def _plane_at(self, t_s: float) -> ScanPlane:
        plane = self._requests[0][1]
        for t, p in self._requests:
            if t <= t_s:
                plane = p
            else:
                break
        return plane

    def _render(self, frame: SimFrame) -> np.ndarray:
        self.rendered += 1
        scene, air, tissue = self.scene, None, getattr(self.robot, "tissue", None)
        if tissue is not None:  # world.tissue: the lesion where it is then, bubbles, tracks
            scene, air = tissue.frame_world(self.robot, frame.acquired_s, frame.needle)
        out = render_frame(
            scene,
            frame.plane if frame.acquired_plane is None else frame.acquired_plane,
            self.t_true,
            frame.needle,
            np.random.default_rng([frame.index, self._seed]),
            self.settings,
            acquired_s=frame.acquired_s,
            delivered_s=frame.delivered_s,
            with_truth=False,
            air=air,
        )
        return out.pixels

    @functools.cached_property
    def _seed(self) -> int:
        return int(self.rng.integers(2**31))

    def acquire(self, plane: ScanPlane):
        """The first frame delivered after now (acquired at the plane in force then), or None
        when none arrives within ``timeout_s`` (the clock then stands at the timeout)."""
        now = self.clock()
        _ = self._seed
        self._requests.append((now, plane))
        seq = self.settings.sequence
        dt = seq.frame_interval_s
        deadline = now + self.timeout_s
        # the frames acquired since the last one handed out are in flight or delivered already
        k = max(self._next, int(math.floor((now - seq.latency_max_s) / dt)))
        while True:
            acquired = k * dt
            latency = self.rng.uniform(seq.latency_min_s, seq.latency_max_s)
            delivered = max(acquired + latency, self._last_delivered)
            if delivered > deadline:
                self._next = k
                self.clock.advance_to(deadline)
                return None
            lost = self._dropped(k)
            k += 1
            if delivered <= now or lost:
                if lost and delivered > now:
                    self.dropped += 1
                continue
            self._last_delivered = delivered
            self._next = k
            self.clock.advance_to(delivered)
            self.delivered += 1
            plane = self._plane_at(acquired)
            reported = rounded_plane(plane, self.reported_plane_decimals)
            return SimFrame(
                plane=reported,
                acquired_plane=None if reported is plane else plane,
                acquired_s=acquired,
                delivered_s=delivered,
                index=k - 1,
                needle=self.robot.needle_at(acquired),
                _render=self._render,
            )

