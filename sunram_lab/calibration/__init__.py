"""System calibration (thesis II-C): markers in a scan -> ``rbf_from_pcs``.

``calibrate(volume)`` runs the whole chain and returns a ``Calibration``:

1. ``markers.detect_markers``: the thesis's Gaussian / Otsu / FFT template matching /
   connected components / centroids, then a sub-voxel refinement of each centre from the
   marker's outer edge, with the threshold lowered automatically when markers are missing.
2. ``correspondence.match_markers``: candidates paired with the six markers of Table III by
   the constellation's distances (debris and one missing marker tolerated).
3. ``registration.register``: the least-squares similarity (eq. 11, with a reflection guard)
   in PCS, residuals, FRE, FLE and the expected TRE at any target (Fitzpatrick 1998).

If the matched markers do not fit (a residual above ``max_residual_mm``), the next, lower
threshold is tried and the best calibration kept: no hand tuning.
"""

from .correspondence import Correspondence, match_markers
from .markers import (
    Candidate,
    Detection,
    DetectionSettings,
    detect_markers,
    refine_centre,
    refine_detection,
)
from .pipeline import Calibration, calibrate, manual_pick_dcs_mm
from .registration import (
    Registration,
    expected_tre_fitzpatrick_mm,
    expected_tre_mm,
    fre_mm,
    procrustes,
    procrustes_thesis,
    register,
    residuals_mm,
)
from .study import (
    THESIS_DETECTION,
    ScanEvaluation,
    calibrate_series,
    evaluate_scan,
    evaluate_scans,
    found_per_case,
    otsu_alone_study,
    residual_anova,
    table_iii,
    table_iv,
    tabulate_evaluations,
)

__all__ = [
    "Calibration",
    "Candidate",
    "DetectionSettings",
    "Detection",
    "Correspondence",
    "Registration",
    "calibrate",
    "detect_markers",
    "refine_centre",
    "refine_detection",
    "match_markers",
    "register",
    "procrustes",
    "procrustes_thesis",
    "residuals_mm",
    "fre_mm",
    "expected_tre_mm",
    "expected_tre_fitzpatrick_mm",
    "manual_pick_dcs_mm",
    "evaluate_scans",
    "evaluate_scan",
    "tabulate_evaluations",
    "ScanEvaluation",
    "found_per_case",
    "table_iii",
    "table_iv",
    "residual_anova",
    "otsu_alone_study",
    "calibrate_series",
    "THESIS_DETECTION",
]
