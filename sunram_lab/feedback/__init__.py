"""Image-based feedback (thesis II-F): the needle-state Kalman filter of eq. 24-31."""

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

__all__ = [
    "GateDecision",
    "GatingSettings",
    "KalmanSettings",
    "KalmanUpdate",
    "NeedleTracker",
    "kalman_step",
    "measurement_from_segment",
    "normalised_direction",
]
