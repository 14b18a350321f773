"""The calibration's error budget in the lab (III-2, III-3, IV-B, IV-C): fit and predictions.

The ``lab`` preset (``world.calibration_lab``) gives the twin the lab's physical error sources.
This module

1. evaluates scans under a preset the way the thesis measured them — its pipeline (Otsu,
   the literal ±1 template, component centroids; ``marker_detection.THESIS_DETECTION``)
   against simulated manual picks (Table III) and through the similarity fit against the
   nominal marker positions (Table IV) — and our pipeline (``calibration.calibrate``)
   against the truth (``evaluate_lab_scans``);
2. fits the preset's two free parameters to the thesis's two overall means only
   (``fit_lab_preset``): the as-built offset SD to Table IV's 0.67 mm, the pick's hand/eye
   jitter to Table III's 3.03 mm; everything else (per-marker values, SDs, the ANOVA) is then
   a prediction;
3. predicts what a researcher needs before booking the scanner: our pipeline's localisation
   error, FRE and true TRE at the lesions, per marker, and which terms the calibration
   cannot remove (``error_terms``), with the effect of measuring the holder once
   (``holder_measured_tre``).

What the lab preset's numbers say beside the thesis (``report.Comparison`` lists):
``lab_table_iii_comparisons``, ``lab_table_iv_comparisons`` and ``lab_prediction_comparisons``.

``CalibrationBudgetSettings`` is the experiment's settings (the fit's targets and bracket, the
holder scan's accuracy, the scans of the fit and of the budget); the lab itself is the world's
``LabPreset``, passed beside them.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from .. import frames, thesis
from ..calibration.markers import detect_markers
from ..calibration.pipeline import calibrate
from ..calibration.registration import procrustes, residuals_mm
from ..errors import CalibrationError
from ..report import Comparison
from ..robot.model import SUNRAM7
from ..world.calibration_lab import LAB_PRESET, LabPreset, clean_recipe, lab_recipe, manual_picks
from ..world.scans import render_calibration_scan
from .marker_detection import THESIS_DETECTION
from .procrustes import residual_anova, tukey_p

__all__ = [
    "CalibrationBudgetSettings",
    "LabScan",
    "render_lab_scan",
    "evaluate_lab_scan",
    "evaluate_lab_scans",
    "thesis_pipeline_markers",
    "FitResult",
    "fit_lab_preset",
    "error_terms",
    "lab_table_iii_comparisons",
    "lab_table_iv_comparisons",
    "lab_prediction_comparisons",
    "HOLDER_SCAN_SD_MM",
]

#: Per-axis SD of a one-off high-resolution scan of the holder (e.g. 0.3 mm voxels, the
#: markers' centres fitted to 0.05 mm).
HOLDER_SCAN_SD_MM = 0.05


@dataclasses.dataclass(frozen=True)
class CalibrationBudgetSettings:
    """The error budget's experiment (notebooks 02 and 03; defaults: the thesis's two means and
    the notebooks' scan counts). The lab is not here: it is the world's ``LabPreset``.

    Attributes
    ----------
    table_iii_mean_mm : the fit's target for the pick's click jitter: Table III's mean, thesis
        pipeline vs manual pick (3.03), mm.
    table_iv_mean_mm : the fit's target for the as-built offset SD: Table IV's mean Procrustes
        residual (0.67), mm.
    click_range_vox : the bracket the click jitter is bisected in, voxels.
    iterations : bisection steps of the click jitter.
    holder_scan_sd_mm : per-axis SD of a one-off high-resolution scan of the holder
        (``HOLDER_SCAN_SD_MM``), mm: ``holder_measured_tre``'s ``sd_mm``.
    fit_scans : the Table IV trials the fit is rerun on in notebook 02 (the preset was fitted
        on 6).
    budget_scans : the Table IV trials of the error-budget table (``error_terms``, notebook 03).
    """

    table_iii_mean_mm: float = 3.03
    table_iv_mean_mm: float = 0.67
    click_range_vox: tuple = (0.0, 2.0)
    iterations: int = 14
    holder_scan_sd_mm: float = HOLDER_SCAN_SD_MM
    fit_scans: int = 4
    budget_scans: int = 5


@dataclasses.dataclass(frozen=True, eq=False)
class LabScan:
    """One rendered scan with the thesis pipeline's centroids (what the fit reuses).

    Attributes
    ----------
    recipe : the rendered ``ScanRecipe``.
    volume, truth : the scan and its ``ScanTruth``.
    seen_dcs_mm : (6, 3) where each sphere's centre appears in the image, DCS mm.
    thesis_dcs_mm : (6, 3) the thesis pipeline's centroid of each marker (labelled by the
        nearest candidate, as a correct labelling would), DCS mm.
    """

    recipe: object
    volume: object
    truth: object
    seen_dcs_mm: np.ndarray
    thesis_dcs_mm: np.ndarray


def render_lab_scan(recipe) -> LabScan:
    """Render ``recipe`` and run the thesis's detection on it."""
    volume, truth = render_calibration_scan(recipe)
    seen = frames.apply(frames.invert(truth.pcs_from_dcs), truth.markers_seen_pcs_mm)
    cands = detect_markers(volume, THESIS_DETECTION).centroids_dcs_mm
    if len(cands) == 0:
        thesis = np.full_like(seen, np.nan)
    else:
        d = np.linalg.norm(cands[None] - seen[:, None], axis=-1)
        thesis = cands[np.argmin(d, axis=1)]
        thesis[d.min(axis=1) > truth.scene.markers.radius_mm] = np.nan
    return LabScan(recipe, volume, truth, seen, thesis)


def _pick_rng(recipe) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(recipe.seed), 7]))


def _thesis_fit(scan: LabScan, nominal_rbf):
    """The thesis's Procrustes fit of its centroids to the nominal markers: (fitted, residuals)."""
    pcs = frames.apply(scan.truth.pcs_from_dcs, scan.thesis_dcs_mm)
    ok = np.all(np.isfinite(pcs), axis=1)
    fitted = np.full_like(pcs, np.nan)
    res = np.full(len(pcs), np.nan)
    rbf_from_pcs = procrustes(pcs[ok], nominal_rbf[ok])
    fitted[ok] = frames.apply(rbf_from_pcs, pcs[ok])
    res[ok] = residuals_mm(rbf_from_pcs, pcs[ok], nominal_rbf[ok])
    return fitted, res, rbf_from_pcs


def evaluate_lab_scan(
    scan: LabScan,
    pick,
    robot=None,
    rng=None,
    settings: CalibrationBudgetSettings = CalibrationBudgetSettings(),  # noqa: B008 (frozen)
):
    """Rows (per marker) and one scan row for a rendered ``LabScan`` (``evaluate_lab_scans``);
    the holder is measured to ``settings.holder_scan_sd_mm``."""
    robot = SUNRAM7 if robot is None else robot
    nominal = np.asarray(robot.markers_rbf_mm, float)
    truth, volume = scan.truth, scan.volume
    rng = _pick_rng(scan.recipe) if rng is None else rng
    picks = manual_picks(volume, scan.seen_dcs_mm, pick, rng)
    t_fit, t_res, t_rbf_from_pcs = _thesis_fit(scan, nominal)
    lesions_seen = truth.lesions_seen_pcs_mm
    t_tre = np.linalg.norm(
        frames.apply(t_rbf_from_pcs, lesions_seen) - truth.lesions_rbf_mm, axis=1
    )
    try:
        cal = calibrate(volume, robot=robot)
    except CalibrationError:
        cal = None
    names = list(robot.marker_names)
    rows = []
    ours = np.full((len(names), 3), np.nan) if cal is None else cal.markers_dcs_mm
    fitted = (
        np.full((len(names), 3), np.nan)
        if cal is None
        else frames.apply(cal.rbf_from_pcs, cal.markers_pcs_mm)
    )
    residual = np.full(len(names), np.nan)
    if cal is not None:
        residual[cal.found] = cal.registration.residuals_mm
    asbuilt = truth.markers_rbf_mm - nominal
    for m, name in enumerate(names):
        rows.append(
            {
                "scan": scan.recipe.name,
                "marker": name,
                "found": bool(cal is not None and cal.found[m]),
                "expected": True,
                "error_mm": np.linalg.norm(ours[m] - truth.markers_dcs_mm[m]),
                "error_vs_image_mm": np.linalg.norm(ours[m] - scan.seen_dcs_mm[m]),
                "thesis_error_mm": np.linalg.norm(scan.thesis_dcs_mm[m] - truth.markers_dcs_mm[m]),
                "vs_manual_mm": np.linalg.norm(ours[m] - picks[m]),
                "thesis_vs_manual_mm": np.linalg.norm(scan.thesis_dcs_mm[m] - picks[m]),
                "pick_vs_truth_mm": np.linalg.norm(picks[m] - truth.markers_dcs_mm[m]),
                **{f"rbf_{a}_mm": fitted[m, i] for i, a in enumerate("xyz")},
                "residual_mm": residual[m],
                **{f"thesis_rbf_{a}_mm": t_fit[m, i] for i, a in enumerate("xyz")},
                "thesis_residual_mm": t_res[m],
                "asbuilt_offset_mm": float(np.linalg.norm(asbuilt[m])),
            }
        )
    scan_row = {"scan": scan.recipe.name, "calibrated": cal is not None}
    scan_row["thesis_fre_mm"] = float(np.sqrt(np.nanmean(t_res**2)))
    scan_row["thesis_true_tre_mm"] = float(np.mean(t_tre))
    if cal is not None:
        reg = cal.registration
        tre = np.linalg.norm(
            frames.apply(cal.rbf_from_pcs, lesions_seen) - truth.lesions_rbf_mm, axis=1
        )
        scan_row.update(
            fre_mm=cal.fre_mm,
            expected_tre_mm=float(np.mean(reg.expected_tre_mm(truth.lesions_rbf_mm))),
            true_tre_mm=float(np.mean(tre)),
            holder_measured_tre_mm=holder_measured_tre(
                cal, truth, sd_mm=settings.holder_scan_sd_mm, rng=_pick_rng(scan.recipe)
            ),
        )
    return rows, scan_row


def holder_measured_tre(cal, truth, sd_mm: float = HOLDER_SCAN_SD_MM, rng=None) -> float:
    """Mean true TRE at the lesions when the holder was measured once (a high-resolution scan):
    the fit of the same detections to the as-built marker positions, known to ``sd_mm``."""
    rng = np.random.default_rng(0) if rng is None else rng
    measured = truth.markers_rbf_mm + rng.normal(0.0, sd_mm, truth.markers_rbf_mm.shape)
    found = cal.found
    rbf_from_pcs = procrustes(cal.markers_pcs_mm[found], measured[found])
    lesions = frames.apply(rbf_from_pcs, truth.lesions_seen_pcs_mm)
    return float(np.mean(np.linalg.norm(lesions - truth.lesions_rbf_mm, axis=1)))


def evaluate_lab_scans(
    recipes,
    preset: LabPreset | None = LAB_PRESET,
    robot=None,
    scans=None,
    settings: CalibrationBudgetSettings = CalibrationBudgetSettings(),  # noqa: B008 (frozen)
):
    """Calibrate scans under ``preset`` (``None``: the clean twin) both ways; two tables.

    Parameters
    ----------
    recipes : ``ScanRecipe`` objects (e.g. ``load_recipes("table_iv_trials")``); the preset's
        terms are put on them (``lab_recipe``), or taken off (``clean_recipe``).
    preset : the ``LabPreset``, or None for the clean twin (picks = truth snapped to voxels).
    scans : already rendered ``LabScan`` objects (skips rendering).
    settings : ``CalibrationBudgetSettings`` (the holder scan's ``holder_scan_sd_mm``).

    Returns (markers, scans) DataFrames. ``markers``, per scan and marker: ``error_mm`` (our
    centre vs the sphere's true centre), ``error_vs_image_mm`` (vs where it appears, after
    distortion and chemical shift: the detector's own error), ``thesis_error_mm``,
    ``vs_manual_mm``, ``thesis_vs_manual_mm`` (Table III's quantity), ``pick_vs_truth_mm``,
    ``rbf_*``/``residual_mm`` (ours), ``thesis_rbf_*``/``thesis_residual_mm`` (Table IV's
    quantity), ``asbuilt_offset_mm``. ``scans``: ``fre_mm``, ``expected_tre_mm``,
    ``true_tre_mm`` (ours, at the lesions where they appear), ``holder_measured_tre_mm``,
    ``thesis_fre_mm``, ``thesis_true_tre_mm``.
    """
    if scans is None:
        make = clean_recipe if preset is None else (lambda r: lab_recipe(r, preset))
        scans = [render_lab_scan(make(r)) for r in recipes]
    pick = None if preset is None else preset.pick
    rows, scan_rows = [], []
    for s in scans:
        r, sr = evaluate_lab_scan(s, pick, robot=robot, settings=settings)
        rows.extend(r)
        scan_rows.append(sr)
    return pd.DataFrame(rows), pd.DataFrame(scan_rows)


def thesis_pipeline_markers(markers: pd.DataFrame) -> pd.DataFrame:
    """``markers`` with the thesis pipeline's fitted positions and residuals as ``rbf_*`` and
    ``residual_mm`` (so ``procrustes.table_iv`` and ``residual_anova`` read them)."""
    out = markers.drop(columns=["rbf_x_mm", "rbf_y_mm", "rbf_z_mm", "residual_mm"])
    return out.rename(
        columns={
            "thesis_rbf_x_mm": "rbf_x_mm",
            "thesis_rbf_y_mm": "rbf_y_mm",
            "thesis_rbf_z_mm": "rbf_z_mm",
            "thesis_residual_mm": "residual_mm",
        }
    )


# ------------------------------------------------------------------------------ the fit


@dataclasses.dataclass(frozen=True)
class FitResult:
    """The two fitted parameters and every evaluation the fit made.

    Attributes
    ----------
    preset : the fitted ``LabPreset``.
    table_iii_mean_mm, table_iv_mean_mm : the two statistics at the fitted values (on the
        scans of the fit).
    steps : DataFrame, one row per evaluation: parameter, value, Table III mean, Table IV mean.
    """

    preset: LabPreset
    table_iii_mean_mm: float
    table_iv_mean_mm: float
    steps: pd.DataFrame


def _iv_mean(scans) -> float:
    nominal = SUNRAM7.markers_rbf_mm
    return float(np.nanmean([_thesis_fit(s, nominal)[1] for s in scans]))


def _iii_mean(scans, pick) -> float:
    d = [
        np.linalg.norm(
            s.thesis_dcs_mm - manual_picks(s.volume, s.seen_dcs_mm, pick, _pick_rng(s.recipe)),
            axis=1,
        )
        for s in scans
    ]
    return float(np.nanmean(d))


def fit_lab_preset(
    recipes,
    preset: LabPreset = LAB_PRESET,
    settings: CalibrationBudgetSettings = CalibrationBudgetSettings(),  # noqa: B008 (frozen)
) -> FitResult:
    """Fit the preset's two free parameters to the thesis's two overall means, nothing else.

    1. ``asbuilt_sd_mm`` to Table IV's mean residual: the residual grows in quadrature with
       the offsets, ``m(σ)² ≈ m₀² + k²σ²``; m is evaluated at σ = 0 and at the preset's σ
       (renders with common random numbers: one holder), the model solved for the target,
       and the solution evaluated again (one secant step if it misses by > 0.01 mm).
    2. ``pick.click_sd_vox`` (the hand/eye jitter of a click, voxels) to Table III's mean
       (thesis pipeline vs manual picks) by bisection on the final renders: the jitter does
       not change the image, only the picks (same random draws at every value).

    Parameters
    ----------
    recipes : the scans of the fit (the notebooks use a subset of the 15 trials).
    preset : starting values and every fixed term.
    settings : ``CalibrationBudgetSettings``: the two targets (``table_iii_mean_mm``,
        ``table_iv_mean_mm``), the click jitter's bracket and bisection steps.

    Returns a ``FitResult``.
    """
    table_iii_mean_mm, table_iv_mean_mm = settings.table_iii_mean_mm, settings.table_iv_mean_mm
    steps = []

    def render(sd):
        p = preset.with_(asbuilt_sd_mm=sd)
        return [render_lab_scan(lab_recipe(r, p)) for r in recipes]

    def record(param, value, scans, pick):
        iv = _iv_mean(scans)
        iii = _iii_mean(scans, pick)
        steps.append({"parameter": param, "value": value, "Table III mean (mm)": iii,
                      "Table IV mean (mm)": iv})  # fmt: skip
        return iii, iv

    s1 = max(preset.asbuilt_sd_mm, 0.2)
    _, m0 = record("asbuilt_sd_mm", 0.0, render(0.0), preset.pick)
    scans = render(s1)
    _, m1 = record("asbuilt_sd_mm", s1, scans, preset.pick)
    k2 = max((m1**2 - m0**2) / s1**2, 1e-9)
    sd = float(min(np.sqrt(max(table_iv_mean_mm**2 - m0**2, 0.0) / k2), 3.0))
    scans = render(sd)
    _, m = record("asbuilt_sd_mm", sd, scans, preset.pick)
    if abs(m - table_iv_mean_mm) > 0.01:  # one secant step on m(σ)
        lo_s, lo_m = (s1, m1) if abs(s1 - sd) > 1e-6 else (0.0, m0)
        sd = float(np.clip(sd + (table_iv_mean_mm - m) * (sd - lo_s) / (m - lo_m), 0.0, 3.0))
        scans = render(sd)
        _, m = record("asbuilt_sd_mm", sd, scans, preset.pick)
    lo, hi = settings.click_range_vox
    pick = preset.pick
    for _ in range(settings.iterations):
        mid = 0.5 * (lo + hi)
        iii, _ = record(
            "pick.click_sd_vox", mid, scans, dataclasses.replace(pick, click_sd_vox=mid)
        )
        lo, hi = (mid, hi) if iii < table_iii_mean_mm else (lo, mid)
    click = round(0.5 * (lo + hi), 3)
    pick = dataclasses.replace(pick, click_sd_vox=click)
    fitted = preset.with_(asbuilt_sd_mm=round(sd, 3), pick=pick)
    iii, iv = record("fitted", np.nan, scans, pick)
    return FitResult(fitted, iii, iv, pd.DataFrame(steps))


# ------------------------------------------------------------------------------ the budget


def error_terms(
    recipes,
    preset: LabPreset = LAB_PRESET,
    robot=None,
    settings: CalibrationBudgetSettings = CalibrationBudgetSettings(),  # noqa: B008 (frozen)
) -> pd.DataFrame:
    """Our pipeline's true TRE at the lesions with the lab's terms switched on one at a time.

    Rows: the clean twin, each term alone (as-built offsets, partial fills, distortion,
    chemical shift, when the preset has it), the whole preset, and the whole preset with the
    holder measured once (``holder_measured_tre``, to ``settings.holder_scan_sd_mm``).
    Columns: mean localisation error vs the sphere's centre, FRE, true TRE (mean over scans),
    and whether the calibration can remove the term.
    """
    none = preset.with_(
        asbuilt_sd_mm=0.0,
        air_fraction_mean=0.0,
        distortion_mm_at_150mm=0.0,
        chemical_shift_px=0.0,
    )
    cases = [("clean twin (no term)", none, "—")]
    cases.append(("as-built offsets alone", none.with_(asbuilt_sd_mm=preset.asbuilt_sd_mm),
                  "no: fixed in RBF, the fit spreads them over the markers"))  # fmt: skip
    cases.append(("partial fills alone", none.with_(air_fraction_mean=preset.air_fraction_mean),
                  "yes: our refinement fits the sphere's outer edge"))  # fmt: skip
    cases.append(("distortion alone",
                  none.with_(distortion_mm_at_150mm=preset.distortion_mm_at_150mm),
                  "partly: the similarity absorbs its mean scale, not its curvature"))  # fmt: skip
    if preset.chemical_shift_px:
        shift = none.with_(chemical_shift_px=preset.chemical_shift_px)
        cases.append(("chemical shift alone", shift,
                      "no: moves the markers, not the lesions"))  # fmt: skip
    cases.append(("lab preset (all terms)", preset, "—"))
    rows = []
    for label, p, removable in cases:
        markers, scans = evaluate_lab_scans(
            recipes, p.with_(pick=preset.pick), robot=robot, settings=settings
        )
        rows.append(
            {
                "terms": label,
                "localisation vs truth (mm)": markers.error_mm.mean(),
                "FRE (mm)": scans.fre_mm.mean(),
                "true TRE (mm)": scans.true_tre_mm.mean(),
                "holder measured: true TRE (mm)": scans.holder_measured_tre_mm.mean(),
                "calibration removes it": removable,
            }
        )
    return pd.DataFrame(rows).set_index("terms")


def lab_table_iii_comparisons(markers: pd.DataFrame, published: pd.DataFrame) -> list:
    """The lab preset's Table III (``evaluate_lab_scans``' markers) beside the printed one.

    The click jitter of the manual pick is fitted to Table III's mean (by construction); the
    per-marker means and the SD are predictions (documented deviations: the lab's marker order
    is noise, and jittered voxel picks spread more than the printed SD allows); the ANOVA over
    markers reproduces "no significant difference" (p = 0.415 recomputed from Table III).
    """
    t3 = published.set_index("marker")
    overall = t3.loc["all"]
    per_marker = markers.groupby("marker").thesis_vs_manual_mm.mean().reindex(t3.index.drop("all"))
    anova, _ = residual_anova(markers.assign(residual_mm=markers.thesis_vs_manual_mm))
    return [
        Comparison(
            "lab: localisation error, thesis pipeline vs manual pick, all markers",
            overall.mean_mm,
            markers.thesis_vs_manual_mm.mean(),
            "mm",
            "Table III",
            verdict="consistent by construction",
            tolerance=0.1,
            reason="the pick's click jitter is fitted to this mean",
        ),
        Comparison(
            "lab: largest |per-marker mean - Table III| (thesis pipeline vs pick)",
            0.0,
            (per_marker - t3.mean_mm.drop("all")).abs().max(),
            "mm",
            "Table III",
            verdict="documented deviation",
            reason="a prediction: per-marker means within 0.35 mm, but the lab's marker order "
            "is noise, not the thesis's",
        ),
        Comparison(
            "lab: SD of the localisation error, thesis pipeline vs pick",
            overall.sd_mm,
            markers.thesis_vs_manual_mm.std(),
            "mm",
            "Table III",
            verdict="documented deviation",
            reason="a prediction: jittered voxel picks spread ~1.1 mm; the thesis's 0.65 mm "
            "needs steadier picks than its mean allows",
        ),
        Comparison(
            "lab: ANOVA p across markers of Table III's error",
            None,
            anova.pvalue,
            "p",
            "Table III (recomputed from its printed values: p = 0.415)",
            verdict="reproduced",
            tolerance=(0.05, 1.0),
            reason="a prediction: no significant marker difference, as Table III's printed "
            "per-marker values give",
        ),
        Comparison(
            "lab: our localisation error vs the true sphere centre",
            None,
            markers.error_mm.mean(),
            "mm",
            "lab preset",
            verdict="beyond the thesis",
            reason="what our pipeline does in the lab: distortion and chemical shift included",
        ),
    ]


def lab_table_iv_comparisons(markers: pd.DataFrame, published: pd.DataFrame) -> list:
    """The lab preset's Table IV (thesis pipeline) beside the printed one, and its ANOVA.

    The as-built offset SD is fitted to Table IV's overall mean (by construction); the SD, the
    per-marker AAT, the ANOVA and the Tukey blue-red p are predictions (documented deviations).

    Parameters
    ----------
    markers : ``thesis_pipeline_markers`` of ``evaluate_lab_scans``' markers (``residual_mm``
        against the nominal marker positions).
    published : ``thesis.load("table_iv")``.

    Returns
    -------
    comparisons : list of ``report.Comparison``.
    """
    printed = published[published.marker != "AAM"].groupby("marker", sort=False)
    aat_printed = printed.aat_mean_mm.first()
    aat_lab = markers.groupby("marker").residual_mm.mean().reindex(aat_printed.index)
    anova, pairs = residual_anova(markers)
    return [
        Comparison(
            "lab: Procrustes residual over all markers and trials (thesis pipeline)",
            thesis.value("calib_tre_mean"),
            markers.residual_mm.mean(),
            "mm",
            "Table IV, III-3",
            verdict="consistent by construction",
            tolerance=0.05,
            reason="the as-built offset SD is fitted to this mean",
        ),
        Comparison(
            "lab: SD of the Procrustes residual (thesis pipeline)",
            thesis.value("calib_tre_sd"),
            markers.residual_mm.std(),
            "mm",
            "Table IV",
            verdict="documented deviation",
            reason="a prediction: fixed as-built offsets repeat from trial to trial; the "
            "thesis's trials vary more",
        ),
        Comparison(
            "lab: largest |per-marker AAT - Table IV|",
            0.0,
            (aat_lab - aat_printed).abs().max(),
            "mm",
            "Table IV",
            verdict="documented deviation",
            reason="a prediction: which marker is worst depends on the holder's draw, not on "
            "anything printed",
        ),
        Comparison(
            "lab: one-way ANOVA p across markers (thesis pipeline)",
            thesis.value("calib_anova_p"),
            anova.pvalue,
            "p",
            "III-3 (Table IV's printed values recomputed: p = 0.164)",
            verdict="documented deviation",
            reason="a prediction: offsets fixed per marker make the markers differ far more "
            "consistently than Table IV's per-marker SDs allow",
        ),
        Comparison(
            "lab: Tukey blue-red p (thesis pipeline)",
            thesis.value("calib_tukey_blue_red_p"),
            tukey_p(pairs, "blue", "red"),
            "p",
            "III-3 (Table IV recomputed: p = 1.00)",
            verdict="documented deviation",
            reason="a prediction: blue and red differ by the holder's draw",
        ),
    ]


def lab_prediction_comparisons(
    scans: pd.DataFrame,
    settings: CalibrationBudgetSettings = CalibrationBudgetSettings(),  # noqa: B008 (frozen)
) -> list:
    """What the lab preset predicts for our pipeline: FRE, true TRE, and it with the holder
    measured once (none has a thesis number).

    Parameters
    ----------
    scans : ``evaluate_lab_scans``' scan table (``fre_mm``, ``true_tre_mm``,
        ``holder_measured_tre_mm``).
    settings : ``CalibrationBudgetSettings`` (the holder scan's SD, quoted in the reason).

    Returns
    -------
    comparisons : list of ``report.Comparison``.
    """
    return [
        Comparison(
            "lab: our FRE, mean of trials",
            None,
            scans.fre_mm.mean(),
            "mm",
            "lab preset",
            verdict="beyond the thesis",
        ),
        Comparison(
            "lab: our true TRE at the lesions, mean of trials",
            None,
            scans.true_tre_mm.mean(),
            "mm",
            "lab preset",
            verdict="beyond the thesis",
            reason="what a researcher should expect before booking the scanner",
        ),
        Comparison(
            "lab: our true TRE with the holder measured once",
            None,
            scans.holder_measured_tre_mm.mean(),
            "mm",
            "lab preset",
            verdict="beyond the thesis",
            reason=f"the fit to the as-built positions from a high-resolution scan "
            f"({settings.holder_scan_sd_mm:g} mm)",
        ),
    ]
