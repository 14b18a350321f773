"""Experiment III-2 (Table III): marker localisation over simulated scans, and live scans.

``evaluate_scans`` renders and calibrates a set of recipes; ``table_iii`` tabulates the
localisation errors beside the thesis's; ``otsu_alone_study`` reruns "Otsu worked for 27 of
32 scans"; ``calibrate_series`` calibrates real DICOM series (the live half of notebooks 02
and 03). Table IV and the ANOVA are in ``procrustes``; the lab preset's Table III in
``calibration_budget``.

What each set's numbers say beside the thesis (``report.Comparison`` lists, with their
verdicts and reasons) is here too: ``clean_comparisons``, ``stress_comparisons``,
``uneven_comparisons``, ``otsu_comparisons``, ``fre_tre_comparisons`` (notebook 03's clean FRE
and true TRE); ``MarkerTargets`` holds the accuracy targets
they are held to (``meets_targets`` says what a table misses). ``MarkerDetectionSettings`` is
the experiment's settings: the recipe sets it runs and the targets.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from .. import frames, thesis
from ..calibration.markers import DetectionSettings, detect_markers
from ..calibration.pipeline import calibrate, manual_pick_dcs_mm
from ..errors import CalibrationError, SunramError
from ..imaging.dicom import read_series
from ..report import Comparison
from ..robot.model import SUNRAM7
from ..world.scans import render_calibration_scan

__all__ = [
    "MarkerDetectionSettings",
    "ScanEvaluation",
    "evaluate_scan",
    "tabulate_evaluations",
    "evaluate_scans",
    "found_per_case",
    "table_iii",
    "marker_names_or_default",
    "otsu_alone_study",
    "calibrate_series",
    "THESIS_DETECTION",
    "MarkerTargets",
    "CLEAN_TWIN_REASON",
    "clean_comparisons",
    "fre_tre_comparisons",
    "stress_comparisons",
    "uneven_comparisons",
    "otsu_summary",
    "otsu_comparisons",
    "meets_targets",
]


@dataclasses.dataclass(frozen=True)
class MarkerTargets:
    """The localisation accuracy the automatic calibration is held to (ours vs the true
    sphere centre, simulated scans; the thesis has no such numbers).

    Attributes
    ----------
    clean_mm : mean error on clean scans (the Table IV trials), mm.
    noisy_mm : mean error per scan at SNR 8 with uneven markers, mm.
    worst_mm : no marker further off, mm.
    """

    clean_mm: float = 0.1
    noisy_mm: float = 0.3
    worst_mm: float = 0.6


@dataclasses.dataclass(frozen=True)
class MarkerDetectionSettings:
    """III-2's experiment (notebook 02): the recipe sets it runs and the targets it holds them to.

    Attributes
    ----------
    trials : the clean trials (``world.datasets.load_recipes`` name): Table IV's 15.
    stress : the stress set, every case run with the defaults (no hand tuning).
    uneven : every marker uneven, at SNR 8 and 1.5 mm voxels.
    otsu_scans : the 32 scans of III-2's "Otsu worked for 27 of 32" (``otsu_alone_study``).
    targets : the localisation accuracy targets (``MarkerTargets``: 0.1 mm mean on clean scans,
        0.3 mm at SNR 8 with uneven markers, 0.6 mm for any marker).
    """

    trials: str = "table_iv_trials"
    stress: str = "stress"
    uneven: str = "uneven"
    otsu_scans: str = "calibration_32"
    targets: MarkerTargets = MarkerTargets()


@dataclasses.dataclass(frozen=True, eq=False)
class ScanEvaluation:
    """One simulated scan, calibrated: what ``tabulate_evaluations`` needs.

    Attributes
    ----------
    name : the recipe's name.
    truth : the scan's ``ScanTruth``.
    manual_pick_dcs_mm : (6, 3) the truth snapped to the voxel grid (the thesis's reference).
    calibration : the ``Calibration``, None when it failed.
    seconds : detection plus registration time.
    error : the ``CalibrationError`` message when it failed, else ''.
    """

    name: str
    truth: object
    manual_pick_dcs_mm: np.ndarray
    calibration: object
    seconds: float
    error: str = ""


def evaluate_scan(recipe, robot=None) -> ScanEvaluation:
    """Render one ``ScanRecipe``, calibrate it with the defaults and time the calibration."""
    volume, truth = render_calibration_scan(recipe)
    manual = manual_pick_dcs_mm(truth.markers_dcs_mm, volume.spacing_mm)
    t0 = time.perf_counter()
    try:
        cal = calibrate(volume, robot=robot)
    except CalibrationError as exc:
        return ScanEvaluation(recipe.name, truth, manual, None, time.perf_counter() - t0, str(exc))
    return ScanEvaluation(recipe.name, truth, manual, cal, time.perf_counter() - t0)


def _marker_rows(ev: ScanEvaluation) -> list[dict]:
    cal, truth, manual = ev.calibration, ev.truth, ev.manual_pick_dcs_mm
    fitted = frames.apply(cal.rbf_from_pcs, cal.markers_pcs_mm)
    coarse = np.full((len(cal.marker_names), 3), np.nan)
    for m, i in enumerate(cal.correspondence.candidate_of_marker):
        if i >= 0:
            coarse[m] = cal.detection.candidates[i].centroid_dcs_mm
    residual = np.full(len(cal.marker_names), np.nan)
    residual[cal.found] = cal.registration.residuals_mm
    expected = np.asarray(truth.markers_in_fov, dtype=bool)
    rows = []
    for m, name in enumerate(cal.marker_names):
        rows.append(
            {
                "scan": ev.name,
                "marker": name,
                "found": bool(cal.found[m]),
                "expected": bool(expected[m]),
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
    return rows


def tabulate_evaluations(evaluations):
    """The (markers, scans) tables of ``evaluate_scans`` from ``ScanEvaluation`` objects."""
    import pandas as pd

    rows, scan_rows = [], []
    for ev in evaluations:
        cal, truth = ev.calibration, ev.truth
        if cal is None:
            scan_rows.append({"scan": ev.name, "calibrated": False, "error": ev.error})
            continue
        rows.extend(_marker_rows(ev))
        lesions_rbf = truth.lesions_rbf_mm
        scan_rows.append(
            {
                "scan": ev.name,
                "calibrated": True,
                "found": int(cal.found.sum()),
                "expected": int(np.sum(truth.markers_in_fov)),
                "ok": bool(cal.ok),
                "fre_mm": cal.fre_mm,
                "expected_tre_mm": float(np.mean(cal.registration.expected_tre_mm(lesions_rbf))),
                "true_tre_mm": float(
                    np.mean(cal.registration.target_errors_mm(truth.lesions_pcs_mm, lesions_rbf))
                ),
                "threshold_factor": cal.detection.threshold_factor,
                "seconds": ev.seconds,
                "warnings": "; ".join(cal.warnings),
            }
        )
    return pd.DataFrame(rows), pd.DataFrame(scan_rows)


def evaluate_scans(recipes, robot=None):
    """Calibrate simulated scans and tabulate every marker (Table III/IV, in simulation).

    ``evaluate_scan`` per recipe, then ``tabulate_evaluations``.

    Parameters
    ----------
    recipes : ``sunram_lab.world.scans.ScanRecipe`` objects.

    Returns (markers, scans): two pandas DataFrames. ``markers`` has one row per scan and
    marker: ``found``, ``expected`` (wholly inside the field of view and present, so it must
    be found), ``error_mm`` (refined centre vs truth), ``thesis_error_mm`` (the thesis's
    component centroid vs truth), ``vs_manual_mm`` (refined centre vs the manual pick),
    ``thesis_vs_manual_mm``,
    ``rbf_x/y/z_mm`` (fitted), ``residual_mm``. ``scans`` has one row per scan: found,
    expected, ok, FRE, expected and true TRE (mean over the lesions), threshold factor,
    seconds, or ``error``.
    """
    return tabulate_evaluations([evaluate_scan(r, robot=robot) for r in recipes])


def found_per_case(markers, scans):
    """Per scan: markers found of those expected, which expected ones are missing, which
    were allowed to be missing (hidden, or cut by the field of view), and the errors.

    A NaN error (a marker not found) would drop silently out of a mean; this table says how
    many markers each mean is over. Columns ``found``, ``expected``, ``missing`` (expected
    but not found: must be empty), ``may_be_missing`` (not expected; found or not),
    ``mean_error_mm``, ``max_error_mm`` (over the markers found), ``fre_mm``,
    ``true_tre_mm``, ``threshold_factor``.
    """
    import pandas as pd

    rows = []
    for scan, g in markers.groupby("scan", sort=False):
        rows.append(
            {
                "scan": scan,
                "found": int(g.found.sum()),
                "expected": int(g.expected.sum()),
                "missing": ", ".join(g.marker[g.expected & ~g.found]),
                "may_be_missing": ", ".join(g.marker[~g.expected]),
                "mean_error_mm": g.error_mm[g.found].mean(),
                "max_error_mm": g.error_mm[g.found].max(),
            }
        )
    table = pd.DataFrame(rows).set_index("scan")
    cols = ["fre_mm", "true_tre_mm", "threshold_factor"]
    return table.join(scans.set_index("scan")[cols])


TABLE_III_COLUMNS = {
    "error_mm": "ours vs truth",
    "thesis_error_mm": "thesis pipeline vs truth",
    "vs_manual_mm": "ours vs manual pick",
    "thesis_vs_manual_mm": "thesis pipeline vs manual pick",
}


def table_iii(markers, published=None, marker_names=None):
    """Table III: per-marker mean and SD of the localisation errors, and over all markers.

    ``markers`` is ``evaluate_scans``'s first table; ``published`` the thesis's Table III
    (``thesis.load("table_iii")``: columns marker, mean_mm, sd_mm), added as ("thesis",
    "mean"/"SD"). Rows in ``marker_names`` order (default SUNRAM7's), then "all".
    """
    import pandas as pd

    names = marker_names_or_default(marker_names)
    cols = list(TABLE_III_COLUMNS)
    g = markers.groupby("marker")[cols]
    table = pd.concat({"mean": g.mean(), "SD": g.std()}, axis=1).reindex(names)
    table = table.rename(columns=TABLE_III_COLUMNS, level=1)
    table.index.name = "marker"
    overall = pd.concat({"mean": markers[cols].mean(), "SD": markers[cols].std()})
    table.loc["all"] = overall.rename(index=TABLE_III_COLUMNS, level=1)
    if published is not None:
        published = published.set_index("marker")
        table[("thesis", "mean")] = published["mean_mm"]
        table[("thesis", "SD")] = published["sd_mm"]
    return table


def marker_names_or_default(marker_names=None) -> list[str]:
    """``marker_names`` as a list, or the Sunram 7's six (Table III order) when None."""
    return list(SUNRAM7.marker_names if marker_names is None else marker_names)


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
    ``ours_threshold_factor`` (below 1: our automatic recovery lowered Otsu's threshold),
    ``ours_candidates`` (more than six: debris, resolved by the correspondence), ``ours_error``
    (the message when it failed).
    """
    import pandas as pd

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
                ours_candidates=len(cal.detection.candidates),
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

    rows = []
    for path in paths:
        try:
            cal = calibrate(read_series(path), robot=robot)
        except (SunramError, OSError) as exc:  # a bad scan is a row, not the end of the run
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


# -- what the numbers say beside the thesis --------------------------------------------------

#: why the clean twin's Table III/IV numbers cannot be the thesis's
CLEAN_TWIN_REASON = (
    "the clean twin: ideal spheres at nominal positions, manual pick = truth snapped to "
    "voxels; the lab's marker build and picks are not printed"
)


def clean_comparisons(
    markers,
    thesis_mean_mm: float,
    settings: MarkerDetectionSettings = MarkerDetectionSettings(),  # noqa: B008 (frozen)
):
    """The clean trials (``evaluate_scans`` of the Table IV recipes) beside Table III's mean;
    the reason quotes ``settings.targets.clean_mm``."""
    targets = settings.targets
    return [
        Comparison(
            "clean: localisation error, all markers (vs manual pick)",
            thesis_mean_mm,
            markers.vs_manual_mm.mean(),
            "mm",
            "Table III",
            verdict="not reproducible",
            reason=CLEAN_TWIN_REASON,
        ),
        Comparison(
            "clean: localisation error, all markers (vs truth)",
            None,
            markers.error_mm.mean(),
            "mm",
            "Table III, simulated truth",
            verdict="beyond the thesis",
            reason=f"target < {targets.clean_mm:g} mm mean on clean scans",
        ),
    ]


def fre_tre_comparisons(scans):
    """The clean trials' FRE beside the thesis's "TRE", and their true TRE at the lesions.

    Parameters
    ----------
    scans : ``evaluate_scans``' scan table (columns ``fre_mm``, ``true_tre_mm``).

    Returns
    -------
    comparisons : list of ``report.Comparison``.
    """
    return [
        Comparison(
            "clean: FRE (RMS over markers), mean of trials",
            thesis.value("calib_tre_mean"),
            scans.fre_mm.mean(),
            "mm",
            "Table IV",
            verdict="not reproducible",
            reason=CLEAN_TWIN_REASON,
        ),
        Comparison(
            "clean: true TRE at the lesions, mean of trials",
            None,
            scans.true_tre_mm.mean(),
            "mm",
            "simulation",
            verdict="beyond the thesis",
        ),
    ]


def stress_comparisons(
    markers,
    scans,
    otsu_ok_scans: float,
    n_scans: float,
    settings: MarkerDetectionSettings = MarkerDetectionSettings(),  # noqa: B008 (frozen)
):
    """The stress set: how many scans calibrate without hand tuning, and the error of the
    markers found (III-2 prints only how often Otsu alone worked); the reason quotes
    ``settings.targets.noisy_mm``."""
    targets = settings.targets
    return [
        Comparison(
            "stress set calibrated without hand tuning",
            None,
            100 * scans.calibrated.mean(),
            "%",
            f"III-2 (thesis: {otsu_ok_scans:g} of {n_scans:g} with Otsu alone)",
            verdict="beyond the thesis",
        ),
        Comparison(
            "stress set mean localisation error (markers found)",
            None,
            markers[markers.found].error_mm.mean(),
            "mm",
            "stress set",
            verdict="beyond the thesis",
            reason=f"target < {targets.noisy_mm:g} mm at SNR 8 with uneven markers",
        ),
    ]


def uneven_comparisons(
    markers,
    settings: MarkerDetectionSettings = MarkerDetectionSettings(),  # noqa: B008 (frozen)
):
    """Every marker uneven at SNR 8: the mean and worst error against ``settings.targets``."""
    targets = settings.targets
    mean, worst = markers.error_mm.mean(), markers.error_mm.max()
    return [
        Comparison(
            "uneven markers at SNR 8: mean localisation error",
            None,
            mean,
            "mm",
            "uneven set",
            verdict="beyond the thesis",
            reason=f"target < {targets.clean_mm:g} mm "
            f"({'met' if mean < targets.clean_mm else 'missed'})",
        ),
        Comparison(
            "uneven markers at SNR 8: worst localisation error",
            None,
            worst,
            "mm",
            "uneven set",
            verdict="beyond the thesis",
            reason=f"target < {targets.noisy_mm:g} mm "
            f"({'met' if worst < targets.noisy_mm else 'missed'})",
        ),
    ]


def otsu_summary(otsu, thesis_ok_scans: float, n_scans: float, thesis_debris: float):
    """III-2's counts of the 32-scan run (``otsu_alone_study``): the thesis's, its pipeline's
    on the simulated scans, and ours."""
    import pandas as pd

    return pd.DataFrame(
        {
            "thesis": [thesis_ok_scans, n_scans - thesis_ok_scans, thesis_debris, None],
            "thesis pipeline, simulated": [
                int(otsu.thesis_otsu_ok.sum()),
                int((~otsu.thesis_otsu_ok).sum()),
                int((otsu.thesis_candidates > 6).sum()),
                int(otsu.thesis_ok.sum()),
            ],
            "ours": [
                int((otsu.ours_threshold_factor == 1.0).sum()),
                int((otsu.ours_threshold_factor < 1.0).sum()),
                int((otsu.ours_candidates > 6).sum()),
                int(otsu.ours_calibrated.sum()),
            ],
        },
        index=[
            f"Otsu's threshold worked (of {n_scans:g})",
            "needed a lower threshold",
            "more than six candidates (debris)",
            "calibrated without hand tuning",
        ],
    )


def otsu_comparisons(otsu, thesis_ok_scans: float):
    """The 32-scan run beside III-2's "27 of 32": by construction (the set is built as 25
    plain + 5 dim + 2 debris scans to rerun it), and what ours calibrates."""
    return [
        Comparison(
            "scans where Otsu alone worked (of 32)",
            thesis_ok_scans,
            otsu.thesis_otsu_ok.sum(),
            "scans",
            "III-2",
            "thesis pipeline on the 32 simulated scans",
            verdict="consistent by construction",
            tolerance=0,
            reason="the 32-scan set is built as 25 plain + 5 dim + 2 debris to rerun III-2",
        ),
        Comparison(
            "scans calibrated without hand tuning (of 32)",
            None,
            otsu.ours_calibrated.sum(),
            "scans",
            "III-2",
            "ours",
            verdict="beyond the thesis",
            reason="automatic threshold recovery and geometric correspondence",
        ),
    ]


def meets_targets(markers, mean_below_mm: float, worst_below_mm: float) -> list:
    """What a marker table misses of its targets (empty: all met): every marker found, the
    mean error under ``mean_below_mm``, none at or over ``worst_below_mm``."""
    missed = []
    if not markers.found.all():
        missed.append(f"{int((~markers.found).sum())} marker(s) not found")
    if not markers.error_mm.mean() < mean_below_mm:
        missed.append(f"mean {markers.error_mm.mean():.3f} mm >= {mean_below_mm:g} mm")
    if not markers.error_mm.max() < worst_below_mm:
        missed.append(f"worst {markers.error_mm.max():.3f} mm >= {worst_below_mm:g} mm")
    return missed
