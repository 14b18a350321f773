"""System calibration (thesis II-C): markers in a scan -> ``rbf_from_pcs``.

``calibrate(volume)`` (``pipeline``) runs the chain and returns a ``Calibration``: detection
(``markers``), pairing with the six markers (``correspondence``), the similarity fit in PCS
with FRE and expected TRE (``registration``). The Table III/IV experiments are in
``sunram_lab.studies.marker_detection`` and ``sunram_lab.studies.procrustes``.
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
]
