"""The session: the whole procedure over real or simulated devices, with its event log.

``session`` (``Session``: pre-op, intra-op, post-op, resume and replay), ``lab``
(``LabConfig`` and ``open_devices``: the lab's devices, or the twin's), ``devices`` (the
logged adapters the loop calls) and ``log`` (the ``EventLog``).
"""

from __future__ import annotations

from .. import lazy_exports

#: each public name and its module (imported when the name is first used, so importing one
#: module of the package does not import the others)
_WHERE = {
    "Session": "session",
    "SessionSettings": "session",
    "Plan": "session",
    "Replay": "session",
    "PHASES": "session",
    "phase_times": "session",
    "needle_track": "session",
    "LabConfig": "lab",
    "Devices": "lab",
    "open_devices": "lab",
    "controller_settings": "lab",
    "DeviceFault": "devices",
    "Interrupted": "devices",
    "Replayer": "devices",
    "EventLog": "log",
    "read_events": "log",
    "LOG_NAME": "log",
}
__all__, __getattr__ = lazy_exports(__name__, _WHERE)
