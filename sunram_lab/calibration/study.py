"""Calibration studies over simulated scans: Table III/IV in simulation (notebooks 02, 03)."""

from __future__ import annotations

import numpy as np

from .. import frames
from ..errors import CalibrationError
from .pipeline import calibrate, manual_pick_dcs_mm

__all__ = ["evaluate_scans"]


def evaluate_scans(recipes, robot=None):
    """Calibrate simulated scans and tabulate every marker (Table III/IV, in simulation).

    Parameters
    ----------
    recipes : ``sunram_lab.sim.scans.ScanRecipe`` objects.

    Returns (markers, scans): two pandas DataFrames. ``markers`` has one row per scan and
    marker: ``error_mm`` (refined centre vs truth), ``thesis_error_mm`` (the thesis's
    component centroid vs truth), ``vs_manual_mm`` (refined centre vs the manual pick),
    ``thesis_vs_manual_mm``,
    ``rbf_x/y/z_mm`` (fitted), ``residual_mm``. ``scans`` has one row per scan: found, FRE,
    expected and true TRE (mean over the lesions), threshold factor, seconds, or ``error``.
    """
    import time

    import pandas as pd

    from ..sim.scans import render_calibration_scan

    rows, scan_rows = [], []
    for recipe in recipes:
        volume, truth = render_calibration_scan(recipe)
        t0 = time.perf_counter()
        try:
            cal = calibrate(volume, robot=robot)
        except CalibrationError as exc:
            scan_rows.append({"scan": recipe.name, "calibrated": False, "error": str(exc)})
            continue
        seconds = time.perf_counter() - t0
        manual = manual_pick_dcs_mm(truth.markers_dcs_mm, volume.spacing_mm)
        fitted = frames.apply(cal.rbf_from_pcs, cal.markers_pcs_mm)
        coarse = np.full((len(cal.marker_names), 3), np.nan)
        idx = cal.correspondence.candidate_of_marker
        for m, i in enumerate(idx):
            if i >= 0:
                coarse[m] = cal.detection.candidates[i].centroid_dcs_mm
        residual = np.full(len(cal.marker_names), np.nan)
        residual[cal.found] = cal.registration.residuals_mm
        for m, name in enumerate(cal.marker_names):
            rows.append(
                {
                    "scan": recipe.name,
                    "marker": name,
                    "found": bool(cal.found[m]),
                    "error_mm": np.linalg.norm(cal.markers_dcs_mm[m] - truth.markers_dcs_mm[m]),
                    "thesis_error_mm": np.linalg.norm(coarse[m] - truth.markers_dcs_mm[m]),
                    "vs_manual_mm": np.linalg.norm(cal.markers_dcs_mm[m] - manual[m]),
                    "thesis_vs_manual_mm": np.linalg.norm(coarse[m] - manual[m]),
                    "rbf_x_mm": fitted[m, 0],
                    "rbf_y_mm": fitted[m, 1],
                    "rbf_z_mm": fitted[m, 2],
                    "residual_mm": residual[m],
                }
            )
        lesions_rbf = truth.lesions_rbf_mm
        scan_rows.append(
            {
                "scan": recipe.name,
                "calibrated": True,
                "found": int(cal.found.sum()),
                "fre_mm": cal.fre_mm,
                "expected_tre_mm": float(np.mean(cal.registration.expected_tre_mm(lesions_rbf))),
                "true_tre_mm": float(
                    np.mean(cal.registration.target_errors_mm(truth.lesions_pcs_mm, lesions_rbf))
                ),
                "threshold_factor": cal.detection.threshold_factor,
                "seconds": seconds,
                "warnings": "; ".join(cal.warnings),
            }
        )
    return pd.DataFrame(rows), pd.DataFrame(scan_rows)
