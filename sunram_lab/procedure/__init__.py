"""The procedure's spine, between the methods and the world: the devices' ports, the
pre-operative plan and the evaluation (II-A's envisioned procedure, II-G.5)."""

from .evaluate import (
    angle_deg,
    evaluation_line,
    fit_line,
    in_tissue_points,
    orthogonal_distances_mm,
    path_error_mm,
    tip_error_mm,
)
from .ports import Clock, LinkedRobot, LinkedScanner, Robot, Scanner, Segmenter
from .preop import LOGGED, Plan, PreopSettings, calibrate_scan, plan, workspace_map

__all__ = [
    "Robot",
    "LinkedRobot",
    "Scanner",
    "LinkedScanner",
    "Segmenter",
    "Clock",
    "PreopSettings",
    "Plan",
    "LOGGED",
    "workspace_map",
    "calibrate_scan",
    "plan",
    "angle_deg",
    "fit_line",
    "orthogonal_distances_mm",
    "tip_error_mm",
    "in_tissue_points",
    "evaluation_line",
    "path_error_mm",
]
