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
``frame_noise_rng``
    the noise of a frame keyed by what it shows instead of when it was taken: the lab's seed,
    the robot's state (how many set-points it has reached) and the plane. The wire twin
    (``twin.lab.DigitalLab`` with ``frame_noise="state"``) and the in-process twin of the same
    lab (``twin.lab.in_process_devices``) draw it so: whichever frame of a stream the loop
    takes after a move (a wall clock decides that on the wire), it holds the same pixels.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from ..errors import ControllerError
from ..feedback.scanplane import ScanPlane
from ..hardware.controller import split_move
from ..planning.path import schedule
from ..robot.model import SUNRAM7, RobotModel
from ..world.execution import in_tissue_history
from ..world.realtime import (
    Needle,
    RealtimeSettings,
    render_frame,
    rounded_plane,
    tissue_image,
)
from ..world.robot_error import ErrorDraw, RobotErrorModel, insertion_index, reached_q, true_needle
from ..world.scene import Scene

__all__ = [
    "SimClock",
    "SimulatedRobot",
    "SimulatedScanner",
    "SimFrame",
    "frame_noise_rng",
    "raw16_pixels",
]


def _plane_key(plane: ScanPlane) -> list[int]:
    """The plane as integers (its geometry to 1 nm / 1e-9): the same plane after a JSON
    round trip and the scanner's re-normalisation of its axes gives the same key."""
    import hashlib

    values = np.concatenate(
        [
            np.round(np.asarray(plane.centre_pcs_mm, float), 6),
            np.round(np.asarray(plane.normal, float), 9),
            np.round(np.asarray(plane.read, float), 9),
            np.round(np.asarray(plane.pixel_spacing_mm, float), 9),
            np.asarray(plane.shape, float),
            [round(float(plane.thickness_mm), 6)],
        ]
    )
    values = values + 0.0  # -0.0 and 0.0 alike
    digest = hashlib.blake2b(values.tobytes(), digest_size=16).digest()
    return [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4)]


def _same_plane(a: ScanPlane, b: ScanPlane) -> bool:
    return all(
        np.array_equal(getattr(a, f), getattr(b, f))
        for f in ("centre_pcs_mm", "normal", "read", "phase", "pixel_spacing_mm", "shape")
    )


def raw16_pixels(pixels, scale: float) -> np.ndarray:
    """(rows, cols) float32: ``pixels`` through a scanner's raw 16-bit image at ``scale``
    (what ``hardware.accessi`` reads from the Access-i twin's image messages)."""
    raw = np.clip(np.rint(np.asarray(pixels, dtype=float) * scale), 0, 65535).astype("<u2")
    return raw.astype(np.float32) / np.float32(scale)


def frame_noise_rng(seed: int, state: int, plane: ScanPlane) -> np.random.Generator:
    """The noise generator of a frame of ``plane`` taken while the robot stands at its
    ``state``-th reached set-point (0: the start), for the lab's noise ``seed`` (module
    docstring)."""
    return np.random.default_rng([int(seed), int(state), *_plane_key(plane)])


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
    offset_q : (5,) rad/mm added to every reached configuration (None: none); the board of
        the wire twin is homed through the wire's zero convention and stands off the step
        lattice by ``hardware.controller.home_residual_q`` (J5 +0.293 mm): the in-process twin
        of a lab (``twin.lab.in_process_devices``) passes it.
    ticks : how a move is cut into ticks: "schedule" (``planning.schedule``: every joint
        interpolated, rounded half up) or "controller" (``hardware.controller.split_move`` at
        one step per cycle, rounded towards the start: the set-points the controller sends the
        board, so the tick history is the board's).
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
        offset_q=None,
        ticks: str = "schedule",
        tissue=None,
    ):
        if ticks not in ("schedule", "controller"):
            raise ControllerError(f"ticks: expected 'schedule' or 'controller', got {ticks!r}")
        self.ticks = ticks
        self.offset_q = None if offset_q is None else np.asarray(offset_q, float).reshape(5)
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
        self._arrays = None  # (tick_steps, tick_times_s) as arrays, until the next move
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
        if self.ticks == "schedule":
            rows = schedule(np.stack([self._ticks[-1], s.astype(np.int64)]), self.stepper_hz)
            rows = rows.setpoints[1:]
        else:
            rows = split_move(s.astype(np.int64), self._ticks[-1], 1)
        t0 = self.clock()
        for k, row in enumerate(rows, start=1):
            self._ticks.append(np.asarray(row, dtype=np.int64))
            self._times.append(t0 + k / self.stepper_hz)
        self._q_true = None
        self._arrays = None
        self.clock.advance_to(t0 + len(rows) / self.stepper_hz)
        return s.astype(np.int64).copy()

    def _history_arrays(self) -> tuple:
        """(tick_steps, tick_times_s), read-only, made once per move (every frame reads them)."""
        if self._arrays is None:
            steps, times = np.array(self._ticks, dtype=np.int64), np.array(self._times)
            steps.setflags(write=False)
            times.setflags(write=False)
            self._arrays = (steps, times)
        return self._arrays

    @property
    def tick_steps(self) -> np.ndarray:
        """(T, 5) int: every tick's set-point so far (read-only)."""
        return self._history_arrays()[0]

    @property
    def tick_times_s(self) -> np.ndarray:
        """(T,) s: every tick's time (read-only)."""
        return self._history_arrays()[1]

    def reached_q(self) -> np.ndarray:
        """(T, 5) rad/mm: the configuration really reached at every tick (the error model over
        the whole command history)."""
        if self._q_true is None:
            ticks = self.tick_steps
            in_tissue = in_tissue_history(ticks, self.scene, self.model)
            q = reached_q(ticks, self.errors, self.draw, in_tissue, self.model)
            self._q_true = q if self.offset_q is None else q + self.offset_q
            self._insertion = insertion_index(in_tissue)
        return self._q_true

    def state_at(self, t_s: float) -> int:
        """How many set-points (ticks) the robot had reached at time ``t_s`` (0: the start)."""
        return max(int(np.searchsorted(self.tick_times_s, t_s, side="right")) - 1, 0)

    def q_at(self, t_s: float) -> np.ndarray:
        """(5,) the reached configuration at time ``t_s`` (the last tick at or before it)."""
        return self.reached_q()[self.state_at(t_s)]

    def needle_at(self, t_s: float) -> Needle:
        """The physical needle (RBF, true frame) at time ``t_s`` (its deflection that of the
        insertion it belongs to, when the error model draws it per insertion)."""
        q = tuple(self.q_at(t_s))
        k = 0
        e = self.errors
        if e.deflection_per_insertion is not None or e.deflection_azimuth_sd_deg > 0:
            i = int(np.searchsorted(self.tick_times_s, t_s, side="right")) - 1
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
    needle : the physical needle at acquisition (twin only, never given to the loop's logic),
        or a callable giving it (``SimulatedRobot.needle_at`` at the acquisition time: made on
        first access, the robot's history up to then being fixed; most frames a loop receives
        while the robot settles are discarded unseen).
    acquired_plane : where it was really acquired, when ``plane`` (the reported one) is
        rounded (twin only; None: ``plane``).
    """

    plane: ScanPlane
    acquired_s: float
    delivered_s: float
    index: int
    _needle: object = dataclasses.field(repr=False)
    _render: object = dataclasses.field(repr=False, default=None)
    acquired_plane: ScanPlane | None = dataclasses.field(repr=False, default=None)
    _pixels: np.ndarray | None = dataclasses.field(repr=False, default=None)

    @property
    def needle(self) -> Needle:
        if callable(self._needle):
            self._needle = self._needle()
        return self._needle

    @property
    def pixels(self) -> np.ndarray:
        if self._pixels is None:
            self._pixels = self._render(self)
        return self._pixels

    @property
    def spacing_mm(self) -> np.ndarray:
        return self.plane.pixel_spacing_mm


#: tissue images a ``SimulatedScanner`` keeps (``_tissue``): 256² float64 each, 0.5 MiB
TISSUE_IMAGES_KEPT = 8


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
    noise_seed : None: each frame's noise is its own (keyed by the frame's index and a seed
        drawn from ``rng``); a seed: keyed by what the frame shows (``frame_noise_rng``: the
        seed, the robot's state at acquisition, the plane), as the wire twin draws it.
    skip_in_flight : True: when a request changes the plane, the frames acquired before it
        (in flight: the old plane, arriving late) are skipped, as the session's scanner
        adapter skips them on the wire (``session.devices.AccessiScanner``); False: they are
        returned, and the loop discards them.
    pixel_scale : None: the rendered signal as it is; a scale: the pixels as a scanner
        delivers them in raw 16-bit at that scale (``round(scale · signal)`` clipped to
        0-65535, then / scale in float32: Access-i's, ``twin.accessi.PIXEL_SCALE``).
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
        noise_seed: int | None = None,
        pixel_scale: float | None = None,
        skip_in_flight: bool = False,
    ):
        self.skip_in_flight = bool(skip_in_flight)
        self._plane_set_s = -math.inf
        self.noise_seed = noise_seed
        self.pixel_scale = pixel_scale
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
        self._reported = (None, None)  # (the last plane acquired at, as reported)
        self._tissues: dict = {}  # the last frames' tissue images (``_tissue``)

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
        plane = frame.plane if frame.acquired_plane is None else frame.acquired_plane
        if self.noise_seed is None:
            rng = np.random.default_rng([frame.index, self._seed])
        else:
            rng = frame_noise_rng(self.noise_seed, self.robot.state_at(frame.acquired_s), plane)
        scene, air, tissue = self.scene, None, getattr(self.robot, "tissue", None)
        if tissue is not None:  # world.tissue: the lesion where it is then, bubbles, tracks
            scene, air = tissue.frame_world(self.robot, frame.acquired_s, frame.needle)
        out = render_frame(
            scene,
            plane,
            self.t_true,
            frame.needle,
            rng,
            self.settings,
            acquired_s=frame.acquired_s,
            delivered_s=frame.delivered_s,
            with_truth=False,
            air=air,
            tissue=self._tissue(scene, plane, air),
        )
        if self.pixel_scale is None:
            return out.pixels
        return raw16_pixels(out.pixels, self.pixel_scale)

    def _tissue(self, scene: Scene, plane: ScanPlane, air) -> np.ndarray:
        """``world.realtime.tissue_image`` of this frame, kept for the next frames through the
        same plane of the same tissue (the needle still at the target, re-imaged: about a third
        of a procedure's frames): keyed by everything it depends on (the plane's pixels, the
        lesions where they are, the tracks), so a kept image is the one it would compute."""
        les = scene.lesions
        key = (
            plane.pcs_from_ics.tobytes(), plane.pixel_spacing_mm.tobytes(), plane.shape,
            plane.thickness_mm, les.centres_rbf_mm.tobytes(), les.radii_mm.tobytes(),
            les.signals.tobytes(), id(scene.breast), id(scene.markers), id(scene.debris),
            None if air is None else (id(air.bubbles), air.track_radius_mm,
                                      tuple(np.asarray(t).tobytes() for t in air.tracks)),
        )  # fmt: skip
        kept = self._tissues.get(key)
        if kept is None:
            kept = tissue_image(scene, plane, self.t_true, self.settings, air)
            kept.setflags(write=False)
            self._tissues[key] = kept
            while len(self._tissues) > TISSUE_IMAGES_KEPT:
                self._tissues.pop(next(iter(self._tissues)))
        return kept

    @functools.cached_property
    def _seed(self) -> int:
        return int(self.rng.integers(2**31))

    def acquire(self, plane: ScanPlane):
        """The first frame delivered after now (acquired at the plane in force then), or None
        when none arrives within ``timeout_s`` (the clock then stands at the timeout)."""
        now = self.clock()
        _ = self._seed
        if not self._requests or not _same_plane(self._requests[-1][1], plane):
            self._plane_set_s = now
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
            if self.skip_in_flight and acquired < self._plane_set_s:
                continue  # the old plane's, in flight: skipped (never the loop's)
            if delivered <= now or lost:
                if lost and delivered > now:
                    self.dropped += 1
                continue
            self._last_delivered = delivered
            self._next = k
            self.clock.advance_to(delivered)
            self.delivered += 1
            plane = self._plane_at(acquired)
            if self._reported[0] is not plane:  # the plane as reported, once per plane asked for
                self._reported = (plane, rounded_plane(plane, self.reported_plane_decimals))
            reported = self._reported[1]
            return SimFrame(
                plane=reported,
                acquired_plane=None if reported is plane else plane,
                acquired_s=acquired,
                delivered_s=delivered,
                index=k - 1,
                _needle=functools.partial(self.robot.needle_at, acquired),
                _render=self._render,
            )

