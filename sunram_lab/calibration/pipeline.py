"""The calibration pipeline (thesis II-C): detect, pair, register, with automatic recovery.

``calibrate(volume)`` runs the whole chain and returns a ``Calibration``:

1. ``markers.detect_markers``: the thesis's Gaussian / Otsu / FFT template matching /
   connected components / centroids, then a sub-voxel refinement of each centre from the
   marker's outer edge, with the threshold lowered automatically when markers are missing.
2. ``correspondence.match_markers``: candidates paired with the six markers of Table III by
   the constellation's distances (debris and one missing marker tolerated).
3. ``registration.register``: the least-squares similarity (eq. 11, with a reflection guard)
   in PCS, residuals, FRE, FLE and the expected TRE at any target: FLE propagated through the
   similarity fit (scale included), with Fitzpatrick, West & Maurer's (1998) rigid formula
   FLE²/N (1 + ⅓ Σ d_k²/f_k²) beside it.

If the matched markers do not fit (a residual above ``max_residual_mm``), the next, lower
threshold is tried and the best calibration kept: no hand tuning.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import frames
from ..errors import CalibrationError
from ..imaging.volume import Volume
from .correspondence import Correspondence, match_markers
from .markers import (
    Candidate,
    Detection,
    DetectionSettings,
    detect_markers,
    refine_centre,
    refine_detection,
)
from .registration import Registration, register

__all__ = ["Calibration", "calibrate", "check_calibration_limits", "manual_pick_dcs_mm"]


@dataclasses.dataclass(frozen=True, eq=False)
class Calibration:
    """A calibrated scan: detection, pairing and registration.

    Attributes
    ----------
    detection : every candidate found (``Detection``).
    correspondence : which candidate is which marker.
    registration : the fit (``rbf_from_pcs``, residuals, FRE, FLE).
    marker_names : all six names (Table III order).
    markers_dcs_mm : (6, 3) detected centres in DCS, NaN rows for markers not found.
    markers_pcs_mm : (6, 3) the same in PCS.
    phantom_centre_pcs_mm : (3,) centre of the phantom (largest foreground blob) or of the
        volume when there is none.
    warnings : what was unusual (a missing marker, a lowered threshold).
    max_residual_mm : the largest residual ``calibrate`` accepts (``ok``).
    """

    detection: Detection
    correspondence: Correspondence
    registration: Registration
    marker_names: tuple[str, ...]
    markers_dcs_mm: np.ndarray
    markers_pcs_mm: np.ndarray
    phantom_centre_pcs_mm: np.ndarray
    warnings: tuple[str, ...] = ()
    max_residual_mm: float = 1.5

    @property
    def max_residual_found_mm(self) -> float:
        """Largest residual over the fitted markers (mm)."""
        return float(np.max(self.registration.residuals_mm))

    @property
    def ok(self) -> bool:
        """No residual above ``max_residual_mm``: the fit can be trusted."""
        return self.max_residual_found_mm <= self.max_residual_mm

    @property
    def problem(self) -> str:
        """Why the calibration is not ``ok`` ('' when it is)."""
        if self.ok:
            return ""
        k = int(np.argmax(self.registration.residuals_mm))
        worst = self.marker_names[int(np.flatnonzero(self.found)[k])]
        return (
            f"largest residual {self.max_residual_found_mm:.2f} mm ({worst}) exceeds "
            f"{self.max_residual_mm} mm"
        )

    @property
    def rbf_from_pcs(self) -> np.ndarray:
        return self.registration.rbf_from_pcs

    @property
    def rbf_from_dcs(self) -> np.ndarray:
        return self.registration.rbf_from_dcs

    @property
    def fre_mm(self) -> float:
        return self.registration.fre_mm

    @property
    def found(self) -> np.ndarray:
        """(6,) bool: marker found and used in the fit."""
        return self.correspondence.matched

    @property
    def expected_tre_at_phantom_mm(self) -> float:
        """Expected RMS TRE at the phantom's centre (mm): FLE propagated to first order through
        the similarity fit, its scale included (``Registration.expected_tre_mm``)."""
        target = frames.apply(self.rbf_from_pcs, self.phantom_centre_pcs_mm)
        return float(self.registration.expected_tre_mm(target))

    @property
    def expected_tre_rigid_at_phantom_mm(self) -> float:
        """Fitzpatrick, West & Maurer's (1998) rigid formula FLE²/N (1 + ⅓ Σ d_k²/f_k²) at the
        phantom's centre (mm), same FLE: the reference the similarity value is compared with
        (``Registration.expected_tre_rigid_mm``)."""
        target = frames.apply(self.rbf_from_pcs, self.phantom_centre_pcs_mm)
        return float(self.registration.expected_tre_rigid_mm(target))

    def markers_table(self) -> list[dict]:
        """One dict per marker found: name, dcs_mm, pcs_mm, rbf_mm (fitted), residual_mm."""
        rows = []
        fitted = frames.apply(self.rbf_from_pcs, self.markers_pcs_mm)
        k = 0
        for m, name in enumerate(self.marker_names):
            if not self.found[m]:
                continue
            rows.append(
                {
                    "name": name,
                    "dcs_mm": self.markers_dcs_mm[m].tolist(),
                    "pcs_mm": self.markers_pcs_mm[m].tolist(),
                    "rbf_mm": fitted[m].tolist(),
                    "residual_mm": float(self.registration.residuals_mm[k]),
                }
            )
            k += 1
        return rows


def _one(volume, detection, names, truth, settings, min_matched, tolerance_mm, cache=None):
    """Pair the coarse centres, refine the paired ones only (``cache``: refinements of the
    passes before, by starting point), register."""
    coarse = frames.apply(volume.pcs_from_dcs, detection.centroids_dcs_mm)
    corr = match_markers(coarse, truth, names, tolerance_mm=tolerance_mm, min_matched=min_matched)
    idx = corr.candidate_of_marker
    ok = idx >= 0
    if settings.refine:
        detection = refine_detection(volume, detection, idx[ok], settings, cache)
    centres = detection.centres_dcs_mm
    pcs = frames.apply(volume.pcs_from_dcs, centres)
    reg = register(
        pcs[idx[ok]],
        truth[ok],
        [n for n, o in zip(names, ok, strict=True) if o],
        volume.pcs_from_dcs,
    )
    dcs = np.full((len(names), 3), np.nan)
    dcs[ok] = centres[idx[ok]]
    return detection, corr, reg, dcs


def _recover_missing(volume, detection, corr, reg, dcs, names, truth, settings, max_residual_mm):
    """Look for each missing marker where the fit predicts it (a dim or half-cut marker).

    The edge fit (``refine_centre``) is started at the predicted centre; the marker is
    accepted when a sphere of about the marker's radius is found within 3 mm of the
    prediction and the refit leaves no residual above max(0.75 mm, 4 x the FRE before) (nor
    above ``max_residual_mm``).
    """
    dcs_from_rbf = volume.dcs_from_pcs @ frames.invert(reg.rbf_from_pcs)
    extent = volume.extent_dcs_mm
    for m in np.flatnonzero(~corr.matched):
        guess = frames.apply(dcs_from_rbf, truth[m])
        if np.any(guess < -settings.radius_mm / 2) or np.any(
            guess > extent + settings.radius_mm / 2
        ):
            continue  # (more than) half outside the field of view
        centre, radius, n_pts, rms, ok = refine_centre(
            volume.voxels, volume.spacing_mm, guess, settings
        )
        if (
            not ok
            or np.linalg.norm(centre - guess) > 3.0
            or n_pts < 0.25 * settings.n_rays
            or abs(radius - settings.radius_mm) > 1.0
        ):
            continue
        trial_dcs = dcs.copy()
        trial_dcs[m] = centre
        found = ~np.isnan(trial_dcs[:, 0])
        pcs = frames.apply(volume.pcs_from_dcs, trial_dcs[found])
        trial = register(
            pcs,
            truth[found],
            [n for n, f in zip(names, found, strict=True) if f],
            volume.pcs_from_dcs,
        )
        if trial.residuals_mm.max() > min(max_residual_mm, max(0.75, 4 * reg.fre_mm)):
            continue
        cand = Candidate(
            centre,
            centre,
            float("nan"),
            0,
            peak_dcs_mm=guess,
            edge_points=n_pts,
            edge_rms_mm=rms,
            radius_mm=radius,
            refined=True,
        )
        detection = dataclasses.replace(detection, candidates=detection.candidates + (cand,))
        idx = corr.candidate_of_marker.copy()
        idx[m] = len(detection.candidates) - 1
        corr = dataclasses.replace(corr, candidate_of_marker=idx, rms_mm=trial.fre_mm)
        reg, dcs = trial, trial_dcs
    return detection, corr, reg, dcs


def check_calibration_limits(min_matched, max_residual_mm, n_markers: int = 6) -> None:
    """Validate ``calibrate``'s acceptance limits once, before any detection.

    ``min_matched`` must be an integer from 4 (a similarity has 7 degrees of freedom; 4 is the
    fewest markers that still check the fit) to ``n_markers``; ``max_residual_mm`` a finite
    positive length.

    Raises
    ------
    CalibrationError : one message naming the limit, what is expected and what arrived.
    """
    if isinstance(min_matched, bool) or not isinstance(min_matched, (int, np.integer)):
        raise CalibrationError(
            f"min_matched: expected an integer from 4 to {n_markers}, got {min_matched!r}"
        )
    if not 4 <= int(min_matched) <= n_markers:
        raise CalibrationError(
            f"min_matched: expected 4 to {n_markers} markers (the constellation has "
            f"{n_markers}; a similarity fit needs 4 to check itself), got {min_matched}"
        )
    try:
        value = float(max_residual_mm)
    except (TypeError, ValueError):
        value = float("nan")
    if not (np.isfinite(value) and value > 0):
        raise CalibrationError(
            "max_residual_mm: expected a finite length > 0 mm (default 1.5), got "
            f"{max_residual_mm!r}"
        )


def calibrate(
    volume: Volume,
    robot=None,
    settings: DetectionSettings | None = None,
    min_matched: int = 4,
    tolerance_mm: float = 3.0,
    max_residual_mm: float = 1.5,
    workers: int = -1,
) -> Calibration:
    """Detect the markers in ``volume``, pair them with the robot's, and register (II-C).

    Parameters
    ----------
    volume : the calibration scan.
    robot : ``RobotModel`` with ``marker_names`` and ``markers_rbf_mm`` (default: SUNRAM7).
    settings : ``DetectionSettings``.
    min_matched : fewest markers accepted (4).
    tolerance_mm : pair-distance tolerance of the correspondence.
    max_residual_mm : a fit with a larger residual (or fewer markers than six) makes the
        next lower threshold be tried; the best fit over the thresholds is kept. When even
        that one has a larger residual the calibration is returned with ``ok`` False (and a
        warning): check ``cal.ok`` before using it.
    workers : FFT threads.

    Raises
    ------
    CalibrationError : fewer than ``min_matched`` markers can be matched (the message names
        the candidates found), or a limit is out of range (``check_calibration_limits``).

    Examples
    --------
    >>> cal = calibrate(volume)                      # doctest: +SKIP
    >>> cal.fre_mm, cal.rbf_from_pcs.shape           # doctest: +SKIP
    (0.05, (4, 4))
    """
    if robot is None:
        from ..robot.model import SUNRAM7 as robot
    settings = settings or DetectionSettings()
    names = tuple(robot.marker_names)
    truth = np.asarray(robot.markers_rbf_mm, dtype=float)
    n_markers = len(names)
    check_calibration_limits(min_matched, max_residual_mm, n_markers)
    best = None
    errors = []
    refined = {}  # refine_centre by starting point, shared by the passes
    for factor in settings.threshold_factors:
        # one threshold per pass (the thesis's manual lowering, automated). A pass that finds
        # every marker with small residuals ends the search, and so does a pass that does no
        # better than the one before (a marker outside the field of view stays missing).
        trial = dataclasses.replace(
            settings, threshold_factors=(factor,), expected_count=n_markers, refine=False
        )
        detection = detect_markers(volume, trial, workers=workers)
        try:
            detection, corr, reg, dcs = _one(
                volume, detection, names, truth, settings, min_matched, tolerance_mm, refined
            )
        except CalibrationError as exc:
            errors.append(f"threshold factor {factor:g}: {exc}")
            continue
        key = (-corr.n_matched, float(reg.residuals_mm.max() > max_residual_mm), reg.fre_mm)
        if best is not None and key[:2] >= best[0][:2]:
            break
        if best is None or key < best[0]:
            best = (key, detection, corr, reg, dcs)
        if corr.n_matched == n_markers and reg.residuals_mm.max() <= max_residual_mm:
            break
    if best is None:
        raise CalibrationError("; ".join(errors) if errors else "no marker candidates found")
    _, detection, corr, reg, dcs = best
    if settings.refine and corr.n_matched < n_markers:
        detection, corr, reg, dcs = _recover_missing(
            volume, detection, corr, reg, dcs, names, truth, settings, max_residual_mm
        )
    warn = []
    missing = [n for n, ok in zip(names, corr.matched, strict=True) if not ok]
    recovered = [c for c in detection.candidates if np.isnan(c.score)]
    if recovered:
        warn.append(f"{len(recovered)} marker(s) found only by looking where the fit put them")
    if missing:
        warn.append(
            f"marker(s) not found: {', '.join(missing)}; registered with "
            f"{corr.n_matched} of {n_markers}"
        )
    if detection.threshold_factor != 1.0:
        warn.append(f"Otsu's threshold lowered by a factor {detection.threshold_factor:g}")
    if reg.residuals_mm.max() > max_residual_mm:
        worst = names[int(np.flatnonzero(corr.matched)[np.argmax(reg.residuals_mm)])]
        warn.append(
            f"largest residual {reg.residuals_mm.max():.2f} mm ({worst}) exceeds "
            f"{max_residual_mm} mm"
        )
    pcs = frames.apply(volume.pcs_from_dcs, dcs)
    centre_dcs = detection.phantom_centre_dcs_mm
    if centre_dcs is None:
        centre_dcs = volume.extent_dcs_mm / 2.0
    return Calibration(
        detection=detection,
        correspondence=corr,
        registration=reg,
        marker_names=names,
        markers_dcs_mm=dcs,
        markers_pcs_mm=pcs,
        phantom_centre_pcs_mm=frames.apply(volume.pcs_from_dcs, centre_dcs),
        warnings=tuple(warn),
        max_residual_mm=float(max_residual_mm),
    )


def manual_pick_dcs_mm(points_dcs_mm, spacing_mm) -> np.ndarray:
    """A simulated 'manual pick': DCS points (..., 3) snapped to the nearest voxel centre.

    The thesis's reference for Table III was a centre clicked on single voxels (IV-B: "the
    minimum step was 1.5 mm"); this is that reference, made from the truth.
    """
    spacing = np.asarray(spacing_mm, dtype=float)
    return np.round(np.asarray(points_dcs_mm, dtype=float) / spacing) * spacing
