"""The devices a procedure drives, as protocols: what the loop (``procedure.intraop.run_loop``)
and the session (``session.session.Session``) call on them, and nothing else.

Two families implement them: the in-process twin (``twin.devices``: ``SimulatedRobot``,
``SimulatedScanner``, ``SimClock``, and ``feedback.needle.classical_segmenter``) and the session's
adapters over the wire (``session.devices``: ``ControllerRobot``, ``AccessiScanner``,
``LoggedSegmenter``, ``LoggedClock``). The loop needs ``Robot``, ``Scanner``, ``Segmenter`` and
``Clock``; the session also opens and stops its links (``LinkedRobot``, ``LinkedScanner``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Robot", "LinkedRobot", "Scanner", "LinkedScanner", "Segmenter", "Clock"]


@runtime_checkable
class Robot(Protocol):
    """The robot as the loop sees it."""

    def move_to(self, steps) -> np.ndarray:
        """Send one set-point, (5,) integer library steps, and return once it is reached: the
        steps as acknowledged (the loop keeps them as the command history). A set-point
        outside the joint limits is refused before anything moves (``ControllerError`` on the
        twin, a ``DeviceFault`` from the session's adapter), a lost link raises."""
        ...


@runtime_checkable
class LinkedRobot(Robot, Protocol):
    """The robot as the session sees it: the loop's ``Robot`` over a link it opens and stops."""

    def connect(self) -> np.ndarray:
        """Open the link, re-synchronise, and return the position read, (5,) steps."""
        ...

    def stop(self) -> None:
        """STOP: the robot holds where it is. Best effort, never raises on a dead link."""
        ...


@runtime_checkable
class Scanner(Protocol):
    """The real-time scanner as the loop sees it."""

    def acquire(self, plane):
        """Ask for real-time frames at ``plane`` (a ``feedback.ScanPlane``) and return the
        first one delivered after the call, or None when none came in time (dropped, stalled).
        A frame has ``pixels`` (rows, cols), ``plane`` (the geometry it was acquired at, which
        may be an older request's) and ``acquired_s`` on the ``Clock``'s time base."""
        ...


@runtime_checkable
class LinkedScanner(Scanner, Protocol):
    """The scanner as the session sees it: started before the loop's first ``acquire``."""

    def start(self) -> None:
        """Start the real-time template and the image stream (``ScannerError`` if it cannot)."""
        ...


@runtime_checkable
class Segmenter(Protocol):
    """The needle segmenter: ``segmenter(frame, hint=(tip_px, base_px))``."""

    def __call__(self, frame, hint=None):
        """The needle in ``frame`` as a ``feedback.NeedleSegment`` (pixels of the frame), or
        None when no needle is found; ``hint`` is the expected tip and base in pixels. A
        service that fails counts as no needle (None), never as an exception to the loop."""
        ...


@runtime_checkable
class Clock(Protocol):
    """The time base of the frames' ``acquired_s``: ``clock() -> seconds``, never decreasing
    (the twin's simulated seconds, or the session's monotonic clock)."""

    def __call__(self) -> float:
        """Now, in seconds on the frames' time base."""
        ...
