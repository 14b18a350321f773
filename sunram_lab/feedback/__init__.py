"""Image-based feedback (thesis II-F): the scan plane that holds the needle (eq. 23), needle
segmentation in a real-time slice (eq. 24), the needle-state Kalman filter (eq. 25-31), and the
closed loop over them (``run_loop``, ``LoopPolicy``)."""

# the needle filter (issue 10)
from .kalman import (
    GateDecision,
    GatingSettings,
    KalmanSettings,
    KalmanUpdate,
    NeedleTracker,
    kalman_step,
    measurement_from_segment,
    normalised_direction,
)

# the closed loop (issue 11)
from .loop import LOOP_KALMAN, LoopPolicy, LoopResult, LoopStage, classical_segmenter, run_loop

# scan plane and needle segmentation (issue 9)
from .needle import NeedleSegment, SegmenterSettings, segment_needle
from .scanplane import PREFERRED_AXES_PCS, ScanPlane, plane_through_needle, scan_plane

__all__ = [
    "ScanPlane",
    "scan_plane",
    "plane_through_needle",
    "PREFERRED_AXES_PCS",
    "NeedleSegment",
    "SegmenterSettings",
    "segment_needle",
    "KalmanSettings",
    "GatingSettings",
    "GateDecision",
    "KalmanUpdate",
    "kalman_step",
    "measurement_from_segment",
    "normalised_direction",
    "NeedleTracker",
    "LoopPolicy",
    "LoopStage",
    "LoopResult",
    "LOOP_KALMAN",
    "classical_segmenter",
    "run_loop",
]
