"""The needle held still in a calibration phantom, imaged (issue 19.4's artefact calibration,
``procedure.needle_calibration``): the world's real-time imaging of the phantom's tissue with no
lesion, no marker debris, no bubble and no track (a gel block: air-free tissue), the needle
straight at a known pose, a few frames through the slice along it."""

from __future__ import annotations

import numpy as np

from .. import frames
from ..feedback.scanplane import SliceSettings, plane_through_needle
from ..procedure.needle_calibration import ARTEFACT_FRAMES, NeedleCalibration
from .realtime import Needle, RealtimeSettings, render_frame
from .scene import Lesions, Scene

__all__ = ["HINT_LENGTH_MM", "needle_in_phantom"]

#: the hint given with the frames: the known tip and a point this far back along the needle, mm
HINT_LENGTH_MM = 20.0


def needle_in_phantom(
    scene: Scene,
    rbf_from_pcs,
    realtime: RealtimeSettings,
    tip_rbf_mm,
    direction_rbf,
    rng: np.random.Generator,
    slice_settings: SliceSettings = SliceSettings(),  # noqa: B008 (frozen)
    n_frames: int = ARTEFACT_FRAMES,
) -> NeedleCalibration:
    """``n_frames`` frames of a straight needle with its tip at ``tip_rbf_mm`` along
    ``direction_rbf`` (RBF) in ``scene``'s tissue without lesions or debris, through the slice
    along the needle (``plane_through_needle`` with ``slice_settings``), imaged as
    ``realtime`` says (the world's SNR and artefact) with the scanner at ``rbf_from_pcs`` (the
    live frames' true PCS -> RBF); the known tip in PCS and the hint (the tip and a point
    ``HINT_LENGTH_MM`` back). Noise from ``rng``."""
    t_live = np.asarray(rbf_from_pcs, float)
    tip = np.asarray(tip_rbf_mm, float)
    d = frames.unit(np.asarray(direction_rbf, float))
    pcs_from_rbf = frames.invert(t_live)
    tip_pcs = frames.apply(pcs_from_rbf, tip)
    d_pcs = frames.apply_direction(pcs_from_rbf, d)
    plane = plane_through_needle(tip_pcs, d_pcs, **slice_settings.keywords())
    hint = (
        plane.pixel_from_pcs(tip_pcs)[0],
        plane.pixel_from_pcs(tip_pcs - HINT_LENGTH_MM * d_pcs)[0],
    )
    needle = Needle.straight(tip, d)
    empty = Lesions(np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    phantom = scene.replace(lesions=empty, debris=())
    shots = [
        render_frame(phantom, plane, t_live, needle, rng, realtime, with_truth=False)
        for _ in range(int(n_frames))
    ]
    return NeedleCalibration(tuple(shots), tip_pcs, hint)
