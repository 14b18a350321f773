"""The devices' twins, on the world: ``devices`` (in-process stand-ins for the robot, the
scanner and the clock, as the loop calls them), ``board`` (the controller on a pty),
``accessi`` and ``igtl`` (the scanner's two front ends), ``segmenter_service``, and ``lab``
(``DigitalLab``: all of them on real loopback transports in one process) and ``process``
(``TwinProcess``: ``sunram-lab twin`` as a process of its own). ``from sunram_lab.twin import
TwinProcess`` starts no server and imports none.
"""

from __future__ import annotations

from .. import lazy_exports

#: each public name and its module (imported when the name is first used, so importing one
#: module of the package does not import the others)
_WHERE = {
    "SimClock": "devices",
    "SimulatedRobot": "devices",
    "SimulatedScanner": "devices",
    "frame_noise_rng": "devices",
    "SimulatedController": "board",
    "SimControllerSettings": "board",
    "AccessiTwin": "accessi",
    "AccessiTwinSettings": "accessi",
    "IgtlTwin": "igtl",
    "IgtlTwinSettings": "igtl",
    "SegmenterService": "segmenter_service",
    "PRESETS": "lab",
    "DigitalLab": "lab",
    "LabSettings": "lab",
    "LabPhysics": "lab",
    "lab_physics": "lab",
    "LabDevices": "lab",
    "in_process_devices": "lab",
    "twin_calibration_scan": "lab",
    "twin_lesion_pcs_mm": "lab",
    "twin_truth": "lab",
    "PACES": "process",
    "TwinProcess": "process",
}
__all__, __getattr__ = lazy_exports(__name__, _WHERE)
