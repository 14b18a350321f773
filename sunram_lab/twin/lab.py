"""The whole digital lab in one process: the board on a pty, the scanner over Access-i and
OpenIGTLink, one phantom and one robot behind all three (thesis Fig. 3).

``DigitalLab`` wires the twins together: the simulated controller (``twin.board``) moves
the twin robot through the error model; both scanner front ends image the phantom scene
(``world.scene``) with the robot's *physical* needle (``world.robot_error.true_needle``, so the
frames show where the needle really is, not where it was commanded) at the commanded plane
(``world.realtime``). The twin's PCS -> RBF transform is the nominal scanner pose of the
calibration scans (``world.scans.nominal_pcs_from_rbf``).

Presets: ``"thesis"`` (``RobotErrorModel.thesis()``, the random parts drawn from ``seed``) or
``"ideal"`` (no robot error). Randomness (error draw, image noise) comes from one
``np.random.default_rng(seed)``.

For a session on the twin (``twin.process.TwinProcess``, or ``DigitalLab`` itself):
``twin_calibration_scan`` writes the twin's calibration scan (the phantom at
the twin's pose, DICOM through ``world.scans.write_scan``), ``twin_lesion_pcs_mm`` a lesion to
target, and ``twin_truth`` the physical needle tip, rebuilt from a session log's wire frames
(every DONE is one set-point the twin's board reached) through the twin's error model drawn
from its seed, as ``DigitalLab`` does.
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
from ..hardware.controller import home_steps, steps_from_wire
from ..robot.model import SUNRAM7
from ..world.realtime import RealtimeSettings, render_frame
from ..world.robot_error import ErrorDraw, RobotErrorModel, draw_errors, true_needle
from ..world.scans import ScanRecipe, nominal_pcs_from_rbf, write_scan
from ..world.execution import in_tissue_history
from ..world.robot_error import insertion_index
from ..world.scene import default_scene
from ..world.spec import World
from .accessi import AccessiTwin, AccessiTwinSettings, new_licence_hash
from .board import SimControllerSettings, SimulatedController, board_reached_q
from .igtl import IgtlTwin, IgtlTwinSettings

__all__ = [
    "PRESETS",
    "LabSettings",
    "DigitalLab",
    "twin_calibration_scan",
    "twin_lesion_pcs_mm",
    "twin_truth",
]

PRESETS = ("thesis", "ideal")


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
        world of ``preset``. It sets the robot's errors, the frames (SNR, artefact, latency
        on top of ``realtime``), the Access-i twin's reported plane and the table shift of
        the live frames; its per-procedure ranges are drawn from ``[seed, 18]`` (the robot's
        draw stays the lab's first draw from ``seed``). The session picks its own target, and
        the wire twin drops no frames: ``target_pick_sd_mm`` and ``drop_rate`` apply to the
        in-process twin (``studies.closed_loop``) only.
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

    def the_world(self) -> World:
        """The world the lab runs (``world``, else ``preset``'s), checked as modelled."""
        w = World.preset(self.preset) if self.world is None else World.named(self.world)
        return w.require_modelled()


def _lab_draw(settings: LabSettings):
    """The world's draw of a lab (seeded by ``[seed, 18]``)."""
    return settings.the_world().draw(np.random.default_rng([int(settings.seed), 18]))


class DigitalLab:
    """The three twins on real links; ``start()`` / ``close()`` or a ``with`` block."""

    def __init__(self, settings: LabSettings = LabSettings()):
        if settings.preset not in PRESETS:
            raise ControllerError(f"preset: expected one of {PRESETS}, got {settings.preset!r}")
        self.settings = settings
        self.rng = np.random.default_rng(settings.seed)
        self.scene = default_scene()
        self.drawn = _lab_draw(settings)
        self.world = self.drawn.world
        # the live frames' PCS -> RBF (the table shift moves them off the calibration scan's)
        self.rbf_from_pcs = self.drawn.live_rbf_from_pcs(frames.invert(nominal_pcs_from_rbf()))
        if settings.preset == "thesis":
            errors, draw = RobotErrorModel.thesis(), draw_errors(self.rng)
        else:
            errors, draw = RobotErrorModel(), ErrorDraw.nominal()
        if settings.world is not None:
            errors = self.drawn.robot_errors(calibration_from=errors)
        self.realtime = self.drawn.realtime_settings(settings.realtime)
        self.tissue = self.drawn.tissue(self.scene, settings.seed)  # world.tissue; None: neutral
        self.controller = SimulatedController(
            settings.serial_link,
            SimControllerSettings(stepper_hz=settings.stepper_hz),
            errors=errors,
            draw=draw,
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
            ),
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
        q = self.controller.true_q()
        cached = self._needle_cache
        if cached is not None and np.array_equal(cached[0], q):
            return cached[1]
        needle = self.controller.true_needle(self.scene)
        self._needle_cache = (q, needle)
        return needle

    def render(self, plane) -> np.ndarray:
        """(rows, cols) float32: the phantom and the needle at ``plane`` (thread-safe)."""
        with self._render_lock:
            needle, scene, air, c = self.needle(), self.scene, None, self.controller
            if self.tissue is not None:  # world.tissue: the bent needle, the lesion, air
                needle, scene, air = self.tissue.on_board(list(c._history), c.errors, c.draw, scene)
            frame = render_frame(
                scene,
                plane,
                self.rbf_from_pcs,
                needle,
                self.rng,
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


def twin_lesion_pcs_mm(seed: int = 0) -> np.ndarray:
    """(3,) a lesion of the twin's phantom (drawn by ``seed``) at the twin's pose, PCS mm: the
    target a radiologist would pick in the twin's scan."""

    scene = default_scene()
    lesions = np.asarray(scene.lesions.centres_rbf_mm, float)
    k = int(np.random.default_rng([int(seed), 7]).integers(len(lesions)))
    return frames.apply(nominal_pcs_from_rbf(), lesions[k])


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
    if preset == "thesis":
        rng = np.random.default_rng(seed)  # the lab's first draw from its seed
        errors, draw = RobotErrorModel.thesis(), draw_errors(rng)
    else:
        errors, draw = RobotErrorModel(), ErrorDraw.nominal()
    if world is not None:
        drawn = _lab_draw(LabSettings(preset=preset, seed=seed, world=world))
        errors = drawn.robot_errors(calibration_from=errors)
    scene = default_scene()
    q = board_reached_q(history, scene, errors, draw, model)
    in_tissue = in_tissue_history(history, scene, model, tissue_signal=0.0)
    k = int(insertion_index(in_tissue)[-1])
    tissue = None if world is None else drawn.tissue(scene, seed)  # world.tissue: bending
    if tissue is not None:
        return tissue.on_board(history, errors, draw, scene, model)[0].tip_rbf_mm
    return true_needle(q, scene, errors, model, draw=draw, insertion=k).tip_rbf_mm
