"""The procedure's spine, between the methods and the world: the devices' ports
(``ports``), the pre-operative plan (``preop``), the needle's artefact calibration before the
procedure (``needle_calibration``), the loop's driver (``intraop``) and the evaluation
(``evaluate``) (II-A's envisioned procedure, II-F, II-G.5, issue 19.4)."""

from . import evaluate, intraop, needle_calibration, ports, preop
from .evaluate import (
    angle_deg,
    evaluation_line,
    fit_line,
    in_tissue_points,
    orthogonal_distances_mm,
    path_error_mm,
    tip_error_mm,
)
from .intraop import run_loop
from .needle_calibration import (
    NeedleCalibration,
    calibrate_segmenter,
    calibration_pose,
    takes_calibration,
)
from .ports import Clock, LinkedRobot, LinkedScanner, Robot, Scanner, Segmenter
from .preop import (
    LOGGED,
    Plan,
    PreopSettings,
    calibrate_scan,
    plan,
    residual_refusal,
    workspace_map,
)

__all__ = [
    *ports.__all__,
    *preop.__all__,
    "NeedleCalibration",
    "calibration_pose",
    "calibrate_segmenter",
    "takes_calibration",
    "run_loop",
    *evaluate.__all__,
]
