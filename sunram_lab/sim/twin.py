"""The whole digital lab in one process: the board on a pty, the scanner over Access-i and
OpenIGTLink, one phantom and one robot behind all three (thesis Fig. 3).

``DigitalLab`` wires the twins together: the simulated controller (``sim.controller``) moves
the twin robot through the error model; both scanner front ends image the phantom scene
(``sim.scene``) with the robot's *physical* needle (``sim.robot_error.true_needle``, so the
frames show where the needle really is, not where it was commanded) at the commanded plane
(``sim.realtime``). The twin's PCS -> RBF transform is the nominal scanner pose of the
calibration scans (``sim.scans.nominal_pcs_from_rbf``).

Presets: ``"thesis"`` (``RobotErrorModel.thesis()``, the random parts drawn from ``seed``) or
``"perfect"`` (no robot error). Randomness (error draw, image noise) comes from one
``np.random.default_rng(seed)``.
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
from .accessi_twin import AccessiTwin, AccessiTwinSettings, new_licence_hash
from .controller import SimControllerSettings, SimulatedController
from .igtl_twin import IgtlTwin, IgtlTwinSettings
from .realtime import RealtimeSettings, render_frame
from .robot_error import ErrorDraw, RobotErrorModel, draw_errors
from .scans import nominal_pcs_from_rbf
from .scene import default_scene

__all__ = ["PRESETS", "LabSettings", "DigitalLab"]

PRESETS = ("thesis", "perfect")


@dataclasses.dataclass(frozen=True)
class LabSettings:
    """Attributes
    ----------
    serial_link : where the board's tty appears (a symlink).
    accessi_port, accessi_ws_port, igtl_port : the scanner's ports (0: any free one).
    host : where the scanner services listen (loopback).
    preset : "thesis" or "perfect" robot.
    seed : the one seed of the lab's randomness.
    stepper_hz : the board's step rate (10 Hz, II-D.3).
    realtime : how frames look (``sim.realtime.RealtimeSettings``).
    matrix, fov_mm : the OpenIGTLink slice size.
    accessi_licence : the licence hash the Access-i twin accepts (None: a fresh random one,
        in ``endpoints()["accessi_licence"]``).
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


class DigitalLab:
    """The three twins on real links; ``start()`` / ``close()`` or a ``with`` block."""

    def __init__(self, settings: LabSettings = LabSettings()):
        if settings.preset not in PRESETS:
            raise ControllerError(f"preset: expected one of {PRESETS}, got {settings.preset!r}")
        self.settings = settings
        self.rng = np.random.default_rng(settings.seed)
        self.scene = default_scene()
        self.rbf_from_pcs = frames.invert(nominal_pcs_from_rbf())
        if settings.preset == "thesis":
            errors, draw = RobotErrorModel.thesis(), draw_errors(self.rng)
        else:
            errors, draw = RobotErrorModel(), ErrorDraw.nominal()
        self.controller = SimulatedController(
            settings.serial_link,
            SimControllerSettings(stepper_hz=settings.stepper_hz),
            errors=errors,
            draw=draw,
            scene=self.scene,
        )
        self._render_lock = threading.Lock()
        self._needle_cache = None
        seq = settings.realtime.sequence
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
            frame = render_frame(
                self.scene,
                plane,
                self.rbf_from_pcs,
                self.needle(),
                self.rng,
                self.settings.realtime,
                with_truth=False,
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
