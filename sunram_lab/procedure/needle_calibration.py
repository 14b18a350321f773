"""The needle's artefact calibration before the procedure (issue 19.4): frames of the needle at a
known depth in air-free tissue, and the segmenter calibrated on them.

A needle's artefact (its signal void and the susceptibility bloom at the tip) is not where the
needle is: the thesis found the tip offset along the shaft (III-6, the needle in the phantom) and
the lab's needles differ in it. Measured on the twin's ``lab`` world (tuning seeds), a loop whose
segmenter is not calibrated to its needle verifies procedures whose tip is 2-3 mm off (the
README's world section). So before the procedure the needle is held still at a known pose in a
calibration phantom (gel, no air): the tip at ``ARTEFACT_DEPTH_MM`` along the planned line (the
procedure's orientation, so that an artefact that depends on the angle to B0 is the
procedure's), ``ARTEFACT_FRAMES`` frames through the slice along it, and
``NeedleFinder.calibrate`` on them with the known tip.

``NeedleCalibration`` holds such an acquisition (frames, the known tip in PCS, the hint) and is
saved to / loaded from one ``.npz`` file (the lab's recording; the twin writes its own,
``twin.lab.twin_needle_calibration``). ``calibration_pose`` is where the needle is held;
``calibrate_segmenter`` calibrates a segmenter on an acquisition (the session's and the
studies' one way).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from .. import frames
from ..errors import FeedbackError, SessionError
from ..feedback.needle_finder import ArtefactCalibration
from ..feedback.scanplane import ScanPlane

__all__ = [
    "ARTEFACT_FRAMES",
    "ARTEFACT_DEPTH_MM",
    "StillFrame",
    "NeedleCalibration",
    "calibration_pose",
    "calibrate_segmenter",
    "artefact_fields",
    "artefact_from_fields",
    "takes_calibration",
]

#: frames of the still needle, and its tip's depth past the planned entry (at most half the way
#: to the target), mm
ARTEFACT_FRAMES = 6
ARTEFACT_DEPTH_MM = 20.0


@dataclasses.dataclass(frozen=True, eq=False)
class StillFrame:
    """One frame of the acquisition: ``pixels`` (rows, cols) and its ``plane`` (``ScanPlane``),
    what a segmenter reads."""

    pixels: np.ndarray
    plane: ScanPlane


def calibration_pose(entry_rbf_mm, target_rbf_mm, depth_mm: float = ARTEFACT_DEPTH_MM):
    """``(tip, direction)`` (RBF mm, unit) of the needle held for the calibration: on the planned
    line from the entry towards the target, the tip ``depth_mm`` past the entry (at most half
    the way)."""
    entry, target = np.asarray(entry_rbf_mm, float), np.asarray(target_rbf_mm, float)
    d = frames.unit(target - entry)
    return entry + min(float(depth_mm), 0.5 * float(np.linalg.norm(target - entry))) * d, d


@dataclasses.dataclass(frozen=True, eq=False)
class NeedleCalibration:
    """An artefact-calibration acquisition: the still needle's frames and where its tip is.

    Attributes
    ----------
    frames : tuple of ``StillFrame`` (or any frame with ``pixels`` and a ``ScanPlane`` ``plane``).
    tip_pcs_mm : (3,) the needle's known tip, PCS mm.
    hint : ``(tip_px, base_px)`` of the needle in the frames (row, col), or None (the finder
        then looks without one).
    """

    frames: tuple
    tip_pcs_mm: np.ndarray
    hint: tuple | None = None

    def __post_init__(self):
        if not len(self.frames):
            raise SessionError("needle calibration: no frames; image the still needle first")
        tip = np.asarray(self.tip_pcs_mm, float).reshape(-1)
        if tip.shape != (3,) or not np.all(np.isfinite(tip)):
            raise SessionError(
                f"needle calibration: tip_pcs_mm: expected a finite (3,) PCS point, got {tip}"
            )
        object.__setattr__(self, "frames", tuple(self.frames))
        object.__setattr__(self, "tip_pcs_mm", tip)

    def save(self, path) -> Path:
        """Write the acquisition to ``path`` (``.npz``: the pixels, each frame's plane, the tip,
        the hint)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        p = [f.plane for f in self.frames]
        hint = np.full((2, 2), np.nan) if self.hint is None else np.asarray(self.hint, float)
        with open(path, "wb") as fh:
            np.savez_compressed(
                fh,
                pixels=np.stack([np.asarray(f.pixels, np.float32) for f in self.frames]),
                centre_pcs_mm=np.stack([q.centre_pcs_mm for q in p]),
                read=np.stack([q.read for q in p]),
                phase=np.stack([q.phase for q in p]),
                normal=np.stack([q.normal for q in p]),
                pixel_spacing_mm=np.stack([q.pixel_spacing_mm for q in p]),
                thickness_mm=np.array([q.thickness_mm for q in p]),
                tip_pcs_mm=self.tip_pcs_mm,
                hint=hint,
            )
        return path

    @classmethod
    def load(cls, path) -> NeedleCalibration:
        """The acquisition in ``path`` (``save``'s format); a ``SessionError`` naming what is
        wrong with it otherwise."""
        path = Path(path)
        keys = ("pixels", "centre_pcs_mm", "read", "phase", "normal", "pixel_spacing_mm",
                "thickness_mm", "tip_pcs_mm", "hint")  # fmt: skip
        try:
            with np.load(path) as z:
                missing = [k for k in keys if k not in z]
                if missing:
                    raise SessionError(
                        f"needle calibration {path}: missing {missing}; expected the arrays "
                        f"{list(keys)} (NeedleCalibration.save writes them)"
                    )
                d = {k: z[k] for k in keys}
        except SessionError:
            raise
        except Exception as err:  # noqa: BLE001 - empty, truncated, not a zip, not numpy
            raise SessionError(
                f"needle calibration {path}: not readable ({err}); expected the .npz that "
                "NeedleCalibration.save writes"
            ) from err
        pixels = d["pixels"]
        if pixels.ndim != 3:
            raise SessionError(
                f"needle calibration {path}: pixels: expected (frames, rows, cols), got "
                f"shape {pixels.shape}"
            )
        try:
            shots = tuple(
                StillFrame(
                    pixels[i],
                    ScanPlane(d["centre_pcs_mm"][i], d["read"][i], d["phase"][i],
                              d["normal"][i], d["pixel_spacing_mm"][i], pixels[i].shape,
                              float(d["thickness_mm"][i])),  # fmt: skip
                )
                for i in range(len(pixels))
            )
        except (FeedbackError, IndexError) as err:
            raise SessionError(f"needle calibration {path}: a frame's plane: {err}") from err
        hint = np.asarray(d["hint"], float)
        if hint.shape != (2, 2):
            raise SessionError(
                f"needle calibration {path}: hint: expected (2, 2) pixels (the tip's and a "
                f"base's row, col; NaN for none), got shape {hint.shape}"
            )
        return cls(shots, d["tip_pcs_mm"], None if np.isnan(hint).any() else (hint[0], hint[1]))


def takes_calibration(segmenter) -> bool:
    """Whether ``segmenter`` can be calibrated to the needle and keep it: a callable
    ``calibrate`` and an ``artefact`` (``NeedleFinder``; not the classical segmenter or a
    remote service)."""
    return callable(getattr(segmenter, "calibrate", None)) and hasattr(segmenter, "artefact")


def calibrate_segmenter(segmenter, acquisition: NeedleCalibration) -> ArtefactCalibration:
    """``segmenter.calibrate`` (``NeedleFinder``'s) on the acquisition's frames with its known
    tip: the ``ArtefactCalibration`` it keeps. A frame it cannot read is left out; with none
    read it raises ``FeedbackError`` (the segmenter keeps what it had). A segmenter with no
    ``calibrate`` (the classical one, a remote service) raises ``SessionError``."""
    if not takes_calibration(segmenter):
        raise SessionError(
            f"needle calibration: the segmenter ({type(segmenter).__name__}) cannot be "
            "calibrated to its needle; use feedback.needle_finder.NeedleFinder"
        )
    return segmenter.calibrate(list(acquisition.frames), acquisition.tip_pcs_mm, acquisition.hint)


def artefact_fields(cal: ArtefactCalibration) -> dict:
    """A calibration as a log event's fields."""
    return dataclasses.asdict(cal)


def artefact_from_fields(d: dict) -> ArtefactCalibration:
    """``artefact_fields``' inverse (unknown keys left out)."""
    names = {f.name for f in dataclasses.fields(ArtefactCalibration)}
    return ArtefactCalibration(**{k: v for k, v in d.items() if k in names})
