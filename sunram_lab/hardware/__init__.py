"""Device links: one interface per device (the twin serves the same protocols on loopback).

``controller`` (the pneumatic board over pyserial, frames in ``wire``, every set-point through
the one pure ``guard``), ``accessi`` (the scanner: Access-i REST + image websocket), ``igtl``
(OpenIGTLink to the scanner bridge and 3D Slicer), ``segmenter_client`` (the needle-segmentation
service). ``from sunram_lab.hardware import Controller`` imports ``controller`` alone.
"""

from __future__ import annotations

from .. import lazy_exports

#: each public name and its module (imported when the name is first used, so importing one
#: module of the package does not import the others)
_WHERE = {
    "Controller": "controller",
    "ControllerSettings": "controller",
    "LinkError": "controller",
    "MoveResult": "controller",
    "home_steps": "controller",
    "home_residual_q": "controller",
    "steps_from_wire": "controller",
    "wire_from_steps": "controller",
    "GuardLimits": "guard",
    "guard_target": "guard",
    "guard_setpoint": "guard",
    "AccessiClient": "accessi",
    "AccessiSettings": "accessi",
    "ImageFrame": "accessi",
    "ImageMessageError": "accessi",
    "check_plane": "accessi",
    "DEFAULT_LICENCE": "accessi",
    "IgtlClient": "igtl",
    "SegmenterClient": "segmenter_client",
}
__all__, __getattr__ = lazy_exports(__name__, _WHERE)
