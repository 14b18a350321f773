"""Calibration studies over simulated scans: Table III/IV in simulation (notebooks 02, 03)."""

from __future__ import annotations

import numpy as np

from .. import frames
from ..errors import CalibrationError
from .markers import DetectionSettings, detect_markers
from .pipeline import calibrate, manual_pick_dcs_mm

__all__ = ["evaluate_scans", "otsu_alone_study", "calibrate_series", "THESIS_DETECTION"]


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


#: The thesis's detection as printed (II-C.1, III-2): Otsu's threshold alone, the literal
#: template (+1 sphere, −1 margin), component centroids, and labelling that needs exactly six.
THESIS_DETECTION = DetectionSettings(threshold_factors=(1.0,), shell_weight=-1.0, refine=False)


def otsu_alone_study(recipes, robot=None):
    """III-2's "Otsu worked for 27 of 32 scans", rerun: the thesis's detection beside ours.

    For each recipe, the thesis's detection (``THESIS_DETECTION``) counts its candidates. Otsu's
    threshold "worked" when no marker was lost (at least six candidates: the thesis lowered the
    threshold by hand otherwise); the labelling then needs exactly six (debris made more, and
    the thesis failed on those two scans). III-2's 27 of 32 counts the first; five failed it.
    Our ``calibrate`` runs with its defaults: automatic threshold recovery, geometric
    correspondence.

    Returns a pandas DataFrame, one row per scan: ``thesis_candidates``, ``thesis_otsu_ok``,
    ``thesis_ok`` (Otsu and labelling),
    ``ours_calibrated``, ``ours_found``, ``ours_error_mm`` (mean localisation error vs truth),
    ``ours_threshold_factor``, ``ours_error`` (the message when it failed).
    """
    import pandas as pd

    from ..sim.scans import render_calibration_scan

    n_markers = 6 if robot is None else len(robot.marker_names)
    rows = []
    for recipe in recipes:
        volume, truth = render_calibration_scan(recipe)
        n_thesis = len(detect_markers(volume, THESIS_DETECTION).candidates)
        row = {
            "scan": recipe.name,
            "thesis_candidates": n_thesis,
            "thesis_otsu_ok": n_thesis >= n_markers,
            "thesis_ok": n_thesis == n_markers,
        }
        try:
            cal = calibrate(volume, robot=robot)
        except CalibrationError as exc:
            row.update(ours_calibrated=False, ours_error=str(exc))
        else:
            err = np.linalg.norm(cal.markers_dcs_mm - truth.markers_dcs_mm, axis=1)
            row.update(
                ours_calibrated=True,
                ours_found=int(cal.found.sum()),
                ours_error_mm=float(np.nanmean(err)),
                ours_threshold_factor=cal.detection.threshold_factor,
                ours_error="",
            )
        rows.append(row)
    return pd.DataFrame(rows)


def calibrate_series(paths, robot=None):
    """Calibrate real scans (folders or files of DICOM series): one row per marker and scan.

    The live half of notebooks 02 and 03: columns ``scan``, ``marker``, ``found``, ``dcs_*``,
    ``rbf_*`` (fitted, mm), ``residual_mm``, ``fre_mm`` and ``expected_tre_mm`` (at the
    phantom's centre). A scan that fails gives one row with its ``error``.
    """
    import pandas as pd

    from ..imaging.dicom import read_series

    rows = []
    for path in paths:
        try:
            cal = calibrate(read_series(path), robot=robot)
        except Exception as exc:  # a bad scan is a row of the table, not the end of the run
            rows.append({"scan": str(path), "error": f"{type(exc).__name__}: {exc}"})
            continue
        for m in cal.markers_table():
            rows.append(
                {
                    "scan": str(path),
                    "marker": m["name"],
                    **{f"dcs_{a}_mm": v for a, v in zip("xyz", m["dcs_mm"], strict=True)},
                    **{f"rbf_{a}_mm": v for a, v in zip("xyz", m["rbf_mm"], strict=True)},
                    "residual_mm": m["residual_mm"],
                    "fre_mm": cal.fre_mm,
                    "expected_tre_mm": cal.expected_tre_at_phantom_mm,
                    "error": "",
                }
            )
    return pd.DataFrame(rows)
