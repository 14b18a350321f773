"""Helpers of the session tests: the twin's settings for quick drills, a log that injects a fault
when a given event is written (a drill's trigger), the twin's target."""

from __future__ import annotations

import threading

import numpy as np

from sunram_lab.feedback import SliceSettings
from sunram_lab.session.lab import LabConfig
from sunram_lab.session.log import EventLog
from sunram_lab.session.session import SessionSettings
from sunram_lab.twin.lab import LabSettings, twin_lesion_pcs_mm
from sunram_lab.twin.process import FAST_FACTOR

SEED = 1
#: smaller real-time frames than the lab's (256 over 300 mm) keep the drills quick
MATRIX, FOV_MM = 128, 256.0


def lab_settings(tmp_path, matrix=MATRIX, fov_mm=FOV_MM) -> LabSettings:
    return LabSettings(
        serial_link=tmp_path / "sunram-tty",
        accessi_port=0,
        accessi_ws_port=0,
        igtl_port=0,
        preset="thesis",
        seed=SEED,
        stepper_hz=10.0 * FAST_FACTOR,
        matrix=matrix,
        fov_mm=fov_mm,
    )


def config_of(lab) -> LabConfig:
    e = lab.endpoints()
    return LabConfig(
        e["serial"],
        e["accessi"],
        e["accessi_ws"],
        e["accessi_certificate"],
        accessi_licence=e["accessi_licence"],
    )


class FaultLog(EventLog):
    """An ``EventLog`` that calls ``action()`` once, right after the first event for which
    ``when(event)`` is true has been written."""

    def __init__(self, folder, when=None, action=None):
        super().__init__(folder)
        self.when, self.action, self.fired = when, action, False

    def append(self, kind, *, sync=True, **fields):
        event = super().append(kind, sync=sync, **fields)
        if not self.fired and self.when is not None and self.when(event):
            self.fired = True
            self.action()
        return event


def nth_command(n: int, phase: str = "intraop"):
    """A trigger: the ``n``-th (0-based) command of ``phase``."""
    return lambda e: e["kind"] == "command" and e["phase"] == phase and e["command"] == n


def later(seconds: float, action):
    """``action`` in a thread after ``seconds`` (mid-move); the thread is joined by the test."""
    thread = threading.Thread(target=lambda: (threading.Event().wait(seconds), action()))

    def start():
        thread.start()

    start.thread = thread
    return start


def settings(**kw) -> SessionSettings:
    return SessionSettings(slice=SliceSettings(fov_mm=(FOV_MM, FOV_MM), matrix=(MATRIX, MATRIX)), **kw)


def target_pcs() -> np.ndarray:
    return twin_lesion_pcs_mm(SEED)
