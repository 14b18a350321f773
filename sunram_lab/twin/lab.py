"""The whole digital lab in one process: the board on a pty, the scanner over Access-i and
OpenIGTLink, one phantom and one robot behind all three (thesis Fig. 3).

``DigitalLab`` wires the twins together: the simulated controller (``twin.board``) moves
the twin robot through the error model; both scanner front ends image the phantom scene
(``world.scene``) with the robot's *physical* needle (``world.robot_error.true_needle``, so the
frames show where the needle really is, not where it was commanded) at the commanded plane
(``world.realtime``). The twin's PCS -> RBF transform is the nominal scanner pose of the
calibration scans (``world.scans.nominal_pcs_from_rbf``).

Presets: ``"thesis"`` (``RobotErrorModel.thesis()``, the random parts drawn from ``seed``) or
``"ideal"`` (no robot error), or a ``world``. Randomness comes from ``seed`` alone
(``lab_physics``): the robot's draw and the "stream" image noise from
``np.random.default_rng(seed)``, the world's values from ``[seed, 18]``, the "state" image
noise from ``[seed, 19]``, the Access-i frames' latencies and losses from ``[seed, 20]``.

The same lab in this process: ``in_process_devices(settings)`` gives the loop's ports
(``procedure.ports``) over the same physics and draws, on a simulated clock; with
``frame_noise="state"`` one procedure through it and through ``DigitalLab(settings)`` (the
session's adapters over the wire) commands the same set-points and ends at the same tip
(``tests/twin/test_wire_agrees.py``).

For a session on the twin (``twin.process.TwinProcess``, or ``DigitalLab`` itself):
``twin_calibration_scan`` writes the twin's calibration scan (the phantom at
the twin's pose, DICOM through ``world.scans.write_scan``), ``twin_lesion_pcs_mm`` a lesion to
target (picked with the world's scatter), ``twin_needle_calibration`` the needle held in a
calibration phantom (the artefact calibration's frames), and ``twin_truth`` the physical needle
tip, rebuilt from a session log's wire frames (every DONE is one set-point the twin's board
reached) through the twin's error model drawn from its seed, as ``DigitalLab`` does.
"""

from __future__ import annotations

import dataclasses
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from .. import frames
from ..errors import ControllerError
from ..feedback.scanplane import SliceSettings
from ..procedure.needle_calibration import NeedleCalibration, calibration_pose
from ..hardware.controller import home_steps, steps_from_wire
from ..robot.model import SUNRAM7
from ..world.realtime import RealtimeSettings, render_frame
from ..world.robot_error import ErrorDraw, RobotErrorModel, draw_errors, true_needle
from ..world.scans import ScanRecipe, nominal_pcs_from_rbf, write_scan
from ..world.execution import in_tissue_history
from ..world.robot_error import insertion_index
from ..world.needle_phantom import needle_in_phantom
from ..world.scene import default_scene
from ..world.spec import World
from .accessi import PIXEL_SCALE, AccessiTwin, AccessiTwinSettings, new_licence_hash
from .board import SimControllerSettings, SimulatedController, board_reached_q
from .devices import SimClock, SimulatedRobot, SimulatedScanner, frame_noise_rng
from .igtl import IgtlTwin, IgtlTwinSettings

__all__ = [
    "PRESETS",
    "FRAME_NOISE",
    "LabSettings",
    "LabPhysics",
    "lab_physics",
    "LabDevices",
    "in_process_devices",
    "DigitalLab",
    "twin_calibration_scan",
    "twin_lesion_pcs_mm",
    "twin_truth",
    "twin_needle_calibration",
]

PRESETS = ("thesis", "ideal")
#: how a lab's frames draw their noise (``LabSettings.frame_noise``)
FRAME_NOISE = ("stream", "state")


@dataclasses.dataclass(frozen=True)
class LabSettings:
    """Attributes
    ----------
    serial_link : where the board's tty appears (a symlink).
    accessi_port, accessi_ws_port, igtl_port : the scanner's ports (0: any free one).
    host : where the scanner services listen (loopback).
    preset : "thesis" or "ideal" robot (``PRESETS``).
    seed : the one seed of the lab's randomness.
    stepper_hz : the board's step rate (10 Hz, II-D.3).
    realtime : how frames look (``world.realtime.RealtimeSettings``).
    matrix, fov_mm : the OpenIGTLink slice size.
    accessi_licence : the licence hash the Access-i twin accepts (None: a fresh random one,
        in ``endpoints()["accessi_licence"]``).
    world : the twin's ``world.spec.World`` (or a preset name / world file); None: the
        world of ``preset``. It sets the robot's errors, the frames (SNR, artefact, the
        latency of every Access-i frame, the frames lost at ``drop_rate``), the Access-i
        twin's reported plane, the table shift of the live frames and the scatter of the
        target the session picks (``twin_lesion_pcs_mm``); its per-procedure ranges are drawn
        from ``[seed, 18]`` (the robot's draw stays the lab's first draw from ``seed``), the
        frames' latencies and losses from ``[seed, 20]``.
    frame_noise : "stream": every frame rendered has noise of its own (the lab's generator,
        in the order frames are rendered); "state": a frame's noise is keyed by the robot's
        state and the plane (``twin.devices.frame_noise_rng``, seeded by ``[seed, 19]``), so
        the frames the loop uses do not depend on the wall clock (the wire twin then agrees
        with its in-process twin, ``in_process_devices``, frame for frame).
    """

    serial_link: Path = Path("sunram-tty")
    accessi_port: int = 7787
    accessi_ws_port: int = 7788
    igtl_port: int = 18944
    host: str = "127.0.0.1"
    preset: str = "thesis"
    seed: int = 0
    stepper_hz: float = 10.0
    realtime: RealtimeSettings = RealtimeSettings()
    matrix: int = 256
    fov_mm: float = 300.0
    accessi_licence: str | None = None
    world: World | str | None = None
    frame_noise: str = "stream"

    def __post_init__(self):
        if self.frame_noise not in FRAME_NOISE:
            raise ControllerError(
                f"frame_noise: expected one of {FRAME_NOISE}, got {self.frame_noise!r}"
            )

    def the_world(self) -> World:
        """The world the lab runs (``world``, else ``preset``'s), checked as modelled."""
        w = World.preset(self.preset) if self.world is None else World.named(self.world)
        return w.require_modelled()


def _lab_draw(settings: LabSettings):
    """The world's draw of a lab (seeded by ``[seed, 18]``)."""
    return settings.the_world().draw(np.random.default_rng([int(settings.seed), 18]))


@dataclasses.dataclass(frozen=True, eq=False)
class LabPhysics:
    """What one lab's settings and seed make of the world: the same for the wire twin
    (``DigitalLab``) and its in-process twin (``in_process_devices``).

    Attributes
    ----------
    scene : the phantom.
    drawn : the world's draw (``world.spec.Drawn``), ``world`` its ``World``.
    errors, draw : the robot's error model and its random parts.
    rbf_from_pcs : (4, 4) the live frames' true PCS -> RBF (the table shift applied).
    realtime : the frames' ``RealtimeSettings``.
    rng : the lab's generator after the robot's draw (the "stream" frame noise).
    noise_seed : the "state" frame noise's seed (``twin.devices.frame_noise_rng``).
    frames_rng : the frames' latencies and losses.
    """

    scene: object
    drawn: object
    errors: RobotErrorModel
    draw: ErrorDraw
    rbf_from_pcs: np.ndarray
    realtime: RealtimeSettings
    rng: np.random.Generator
    noise_seed: int
    frames_rng: np.random.Generator

    @property
    def world(self) -> World:
        return self.drawn.world

    @property
    def drop_rate(self) -> float:
        return self.drawn.drop_rate


def lab_physics(settings: LabSettings) -> LabPhysics:
    """The world of ``settings`` drawn from its seed (``LabPhysics``)."""
    if settings.preset not in PRESETS:
        raise ControllerError(f"preset: expected one of {PRESETS}, got {settings.preset!r}")
    seed = int(settings.seed)
    rng = np.random.default_rng(seed)
    drawn = _lab_draw(settings)
    if settings.preset == "thesis":
        errors, draw = RobotErrorModel.thesis(), draw_errors(rng)
    else:
        errors, draw = RobotErrorModel(), ErrorDraw.nominal()
    if settings.world is not None:
        errors = drawn.robot_errors(calibration_from=errors)
    return LabPhysics(
        scene=default_scene(),
        drawn=drawn,
        errors=errors,
        draw=draw,
        # the live frames' PCS -> RBF (the table shift moves them off the calibration scan's)
        rbf_from_pcs=drawn.live_rbf_from_pcs(frames.invert(nominal_pcs_from_rbf())),
        realtime=drawn.realtime_settings(settings.realtime),
        rng=rng,
        noise_seed=int(np.random.SeedSequence([seed, 19]).generate_state(1)[0]),
        frames_rng=np.random.default_rng([seed, 20]),
    )


class DigitalLab:
    """The three twins on real links; ``start()`` / ``close()`` or a ``with`` block."""

    def __init__(self, settings: LabSettings = LabSettings()):
        self.settings = settings
        self.physics = physics = lab_physics(settings)
        self.rng = physics.rng
        self.scene = physics.scene
        self.drawn = physics.drawn
        self.world = physics.world
        self.rbf_from_pcs = physics.rbf_from_pcs
        self.realtime = physics.realtime
        self.tissue = self.drawn.tissue(self.scene, settings.seed)  # world.tissue; None: neutral
        self.controller = SimulatedController(
            settings.serial_link,
            SimControllerSettings(stepper_hz=settings.stepper_hz),
            errors=physics.errors,
            draw=physics.draw,
            scene=self.scene,
        )
        self._render_lock = threading.Lock()
        self._needle_cache = None
        seq = self.realtime.sequence
        self.accessi = AccessiTwin(
            self.render,
            AccessiTwinSettings(
                host=settings.host,
                port=settings.accessi_port,
                ws_port=settings.accessi_ws_port,
                sequence=seq,
                fov_mm=settings.fov_mm,
                base_resolution=settings.matrix,
                licence_hash=settings.accessi_licence or new_licence_hash(),
                reported_plane_decimals=self.drawn.reported_plane_decimals,
                latency=True,
                drop_rate=physics.drop_rate,
            ),
            rng=physics.frames_rng,
        )
        self.igtl = IgtlTwin(
            self.render,
            IgtlTwinSettings(
                host=settings.host,
                port=settings.igtl_port,
                fov_mm=settings.fov_mm,
                matrix=settings.matrix,
                sequence=seq,
            ),
        )
        self._started = []

    def needle(self):
        """The physical needle now (RBF), recomputed only after the robot moved."""
        return self._state()[1]

    def _state(self):
        """``(state, needle, scene, air)``: the board's set-points reached, the physical needle
        (bent by ``world.tissue`` where the world bends it), the scene with the lesion where it
        is and the frame's air (None in a still phantom); recomputed only after the robot
        moved."""
        state = self.controller.state
        cached = self._needle_cache
        if cached is not None and cached[0] == state:
            return cached
        state, needle = self.controller.true_state(self.scene)
        scene, air = self.scene, None
        if self.tissue is not None:  # world.tissue: the bent needle, the lesion, air
            needle, scene, air = self.tissue.on_board(
                self.controller.history, self.physics.errors, self.physics.draw, self.scene
            )
        self._needle_cache = (state, needle, scene, air)
        return self._needle_cache

    def render(self, plane) -> np.ndarray:
        """(rows, cols) float32: the phantom and the needle at ``plane`` (thread-safe); the
        noise as ``settings.frame_noise`` says."""
        with self._render_lock:
            state, needle, scene, air = self._state()
            rng = self.rng
            if self.settings.frame_noise == "state":
                rng = frame_noise_rng(self.physics.noise_seed, state, plane)
            frame = render_frame(
                scene,
                plane,
                self.rbf_from_pcs,
                needle,
                rng,
                self.realtime,
                with_truth=False,
                air=air,
            )
        return frame.pixels

    def start(self) -> DigitalLab:
        try:
            for part in (self.controller, self.accessi, self.igtl):
                part.start()
                self._started.append(part)
        except BaseException:
            self.close()
            raise
        return self

    def endpoints(self) -> dict:
        """Where each device listens: the one JSON line ``sunram-lab twin`` prints."""
        return {
            "serial": str(self.controller.link_path),
            "accessi": self.accessi.url,
            "accessi_ws": self.accessi.ws_url,
            "igtl": self.igtl.address,
            "accessi_certificate": str(self.accessi.cert_path),
            "accessi_licence": self.accessi.licence_hash,
        }

    def close(self, timeout_s: float = 2.0) -> list[str]:
        """Close every port and thread (idempotent) within ``timeout_s`` whatever the clients
        do: the parts close side by side, and one whose close has not returned by then is left
        to the process's exit and named in the list returned (empty: all closed). The lab's
        files (the pty symlink, the certificate folder) are removed in any case."""
        deadline = time.monotonic() + timeout_s
        errors = []

        def close(part):
            try:
                part.close()
            except Exception as err:  # raised below, once every part had its turn
                errors.append(err)

        parts, self._started = self._started[::-1], []
        closing = [
            threading.Thread(target=close, args=(p,), name=f"close-{type(p).__name__}", daemon=True)
            for p in parts
        ]
        try:
            for t in closing:
                t.start()
            for t in closing:
                t.join(max(deadline - time.monotonic(), 0.0))
        finally:
            self.remove_files()
        if errors:
            raise errors[0]
        return [type(p).__name__ for p, t in zip(parts, closing, strict=True) if t.is_alive()]

    def remove_files(self) -> None:
        """Remove the pty symlink and the Access-i certificate folder (idempotent; safe from
        any thread, even while the parts still run)."""
        link = self.controller.link_path
        if link.is_symlink():
            link.unlink(missing_ok=True)
        cert = getattr(self.accessi, "cert_path", None)
        if cert is not None and Path(cert).parent.name.startswith("sunram-accessi-"):
            shutil.rmtree(Path(cert).parent, ignore_errors=True)

    def __enter__(self) -> DigitalLab:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------- the twin seen from a session


def twin_calibration_scan(folder, seed: int = 0, *, pace: str = "fast") -> Path:
    """The twin's calibration scan as a DICOM series in ``folder`` (the phantom at the twin's
    nominal pose); at "realtime" pace it takes the thesis's 1:32 min (III-5). The series
    folder."""
    from ..thesis import value

    t0 = time.monotonic()
    recipe = ScanRecipe(name=f"session-{seed}", seed=int(seed), tilt_max_deg=0.0, shift_max_mm=0.0)
    out, _ = write_scan(recipe, Path(folder))
    if pace == "realtime":
        left = value("path_calibration_scan_time") - (time.monotonic() - t0)
        if left > 0:
            time.sleep(left)
    return out / "dicom"


def twin_lesion_pcs_mm(seed: int = 0, world=None, preset: str = "thesis") -> np.ndarray:
    """(3,) a lesion of the twin's phantom (drawn by ``seed``) at the twin's pose, PCS mm: the
    target a radiologist would pick in the twin's scan; with a ``world`` (as
    ``LabSettings.world``) picked with its ``calibration.target_pick_sd_mm`` scatter, drawn
    as the lab draws its world."""

    scene = default_scene()
    lesions = np.asarray(scene.lesions.centres_rbf_mm, float)
    k = int(np.random.default_rng([int(seed), 7]).integers(len(lesions)))
    centre = frames.apply(nominal_pcs_from_rbf(), lesions[k])
    if world is None:
        return centre
    return _lab_draw(LabSettings(preset=preset, seed=seed, world=world)).picked_target_pcs(centre)


def twin_truth(events, seed: int, preset: str = "thesis", world=None) -> np.ndarray:
    """(3,) the twin's physical needle tip (RBF mm, true frame) after the logged session.

    Every DONE on the wire is one set-point the twin's board reached (its history); the
    twin's error model is drawn from its seed (and ``world``, as ``LabSettings.world``) as
    the digital lab draws it."""
    model = SUNRAM7
    rows = [home_steps(model)]
    for e in events:
        if e["kind"] == "wire" and e.get("direction") == "rx" and e.get("frame") == "DONE":
            rows.append(steps_from_wire(e["values"], model))
    history = np.array(rows, dtype=np.int64)
    physics = lab_physics(LabSettings(preset=preset, seed=seed, world=world))
    scene, errors, draw = physics.scene, physics.errors, physics.draw
    q = board_reached_q(history, scene, errors, draw, model)
    in_tissue = in_tissue_history(history, scene, model)
    k = int(insertion_index(in_tissue)[-1])
    tissue = physics.drawn.tissue(scene, seed)  # world.tissue: bending (None: neutral)
    if tissue is not None:
        return tissue.on_board(history, errors, draw, scene, model)[0].tip_rbf_mm
    return true_needle(q, scene, errors, model, draw=draw, insertion=k).tip_rbf_mm


def twin_needle_calibration(
    seed: int,
    plan,
    preset: str = "thesis",
    world=None,
    slice_settings: SliceSettings = SliceSettings(),  # noqa: B008 (frozen)
) -> NeedleCalibration:
    """The twin's needle held in a calibration phantom before the procedure, imaged (issue
    19.4; what the lab records, ``procedure.needle_calibration``): along ``plan``'s line (its
    entry and target, ``calibration_pose``), in the world of ``seed`` / ``preset`` / ``world``
    (as ``LabSettings``: its imaging, the live frames' pose), the frames' noise from the
    seed's own stream ``[seed, 21]``."""
    physics = lab_physics(LabSettings(preset=preset, seed=int(seed), world=world))
    tip, d = calibration_pose(plan.entry_rbf_mm, plan.target_rbf_mm)
    return needle_in_phantom(
        physics.scene,
        physics.rbf_from_pcs,
        physics.realtime,
        tip,
        d,
        np.random.default_rng([int(seed), 21]),
        slice_settings,
    )


# ------------------------------------------------------------- the same lab, in this process


@dataclasses.dataclass(frozen=True, eq=False)
class LabDevices:
    """The in-process twin of a lab (``in_process_devices``): the loop's four ports and the
    physics they share with the wire twin of the same settings."""

    robot: SimulatedRobot
    scanner: SimulatedScanner
    segmenter: object
    clock: SimClock
    physics: LabPhysics


def in_process_devices(settings: LabSettings = LabSettings()) -> LabDevices:
    """The devices of ``DigitalLab(settings)`` as in-process ports (``procedure.ports``): one
    world, one seed, one behaviour.

    The same draws (the robot's errors, the world's values, the frames' latencies and losses
    from the lab's streams), the same physics (the robot homed at the wire's zero, J5
    ``home_residual_q`` off the lattice, as the board; the in-tissue rule of
    ``world.execution``; the live frames' PCS -> RBF; the reported plane), on a simulated
    clock at the lab's 10 Hz (``settings.stepper_hz`` is the board's wall rate). With
    ``settings.frame_noise == "state"`` a frame's pixels are those the wire twin renders for
    the same robot state and plane; with "stream" each frame has noise of its own, in
    another order than on the wire. The frames' pixels come as the Access-i twin sends them
    (raw 16-bit at ``PIXEL_SCALE``); frames of the old plane still in flight after a slice
    change are skipped, as the session's adapter skips them."""
    from ..feedback.needle import classical_segmenter
    from ..hardware.controller import home_residual_q

    physics = lab_physics(settings)
    clock = SimClock()
    robot = SimulatedRobot(
        physics.scene,
        physics.errors,
        physics.draw,
        clock,
        SUNRAM7,
        start_steps=home_steps(SUNRAM7),
        offset_q=home_residual_q(SUNRAM7),
        ticks="controller",
        tissue=physics.drawn.tissue(physics.scene, settings.seed),  # as DigitalLab's
    )
    scanner = SimulatedScanner(
        physics.scene,
        physics.rbf_from_pcs,
        robot,
        clock,
        physics.frames_rng,
        physics.realtime,
        physics.drop_rate,
        reported_plane_decimals=physics.drawn.reported_plane_decimals,
        noise_seed=physics.noise_seed if settings.frame_noise == "state" else None,
        pixel_scale=PIXEL_SCALE,
        skip_in_flight=True,
    )
    return LabDevices(robot, scanner, classical_segmenter, clock, physics)
