"""The procedure's spine, between the methods and the world: the devices' ports
(``ports``), the pre-operative plan (``preop``) and the evaluation (``evaluate``) (II-A's
envisioned procedure, II-G.5)."""

from . import evaluate, ports, preop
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
from .preop import (
    LOGGED,
    Plan,
    PreopSettings,
    calibrate_scan,
    plan,
    residual_refusal,
    workspace_map,
)

__all__ = [*ports.__all__, *preop.__all__, *evaluate.__all__]
