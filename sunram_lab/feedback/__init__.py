"""Image-based feedback (thesis II-F): the scan plane that holds the needle (eq. 23), needle
segmentation in a real-time slice (eq. 24), the needle-state Kalman filter (eq. 25-31), and the
closed loop's rules and decisions over them (``LoopPolicy`` and ``feedback.policy``'s pure
functions; the loop's driver, ``run_loop``, is ``procedure.intraop``'s)."""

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

# the lesion in the live frames, filtered (issue 19.3)
from .lesion import LesionSighting, LesionTracker, aim_target, find_lesion, search_lesion

# scan plane and needle segmentation (issue 9)
from .needle import NeedleSegment, SegmenterSettings, classical_segmenter, segment_needle

# the closed loop's rules and decisions (issue 11, 17)
from .policy import LOOP_KALMAN, Decision, LoopCommand, LoopPolicy, LoopResult, LoopStage
from .scanplane import (
    PREFERRED_AXES_PCS,
    ScanPlane,
    SliceSettings,
    plane_through_needle,
    scan_plane,
)

# a needle filter honest about a 2-D slice (issue 19.2; not the loop's yet)
from .slice_kalman import SliceKalmanSettings, SliceMeasurement, SliceTracker

__all__ = [
    "ScanPlane",
    "SliceSettings",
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
    "SliceTracker",
    "SliceKalmanSettings",
    "SliceMeasurement",
    "classical_segmenter",
    "LoopPolicy",
    "LoopCommand",
    "LoopStage",
    "LoopResult",
    "Decision",
    "LOOP_KALMAN",
    "find_lesion",
    "search_lesion",
    "LesionSighting",
    "LesionTracker",
    "aim_target",
]
