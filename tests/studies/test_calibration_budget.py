"""The lab preset's statistics, pinned (seeded), its fit, and the holder measurement."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sunram_lab import thesis
from sunram_lab.report import Report
from sunram_lab.studies.calibration_budget import (
    HOLDER_SCAN_SD_MM,
    CalibrationBudgetSettings,
    evaluate_lab_scans,
    fit_lab_preset,
    lab_prediction_comparisons,
    lab_table_iv_comparisons,
    render_lab_scan,
    thesis_pipeline_markers,
)
from sunram_lab.world.calibration_lab import LAB_PRESET, lab_recipe
from sunram_lab.world.datasets import load_recipes

TRIALS = load_recipes("table_iv_trials")
#: the lab preset on Table IV trials 1-3 (seeded: these move only when the preset or the
#: renderer does; then refit, rerun notebooks 02/03 and update them together)
PINNED = {
    "table_iii_mean": 2.8585,
    "table_iv_mean": 0.6164,
    "ours_vs_truth": 0.1699,
    "fre": 0.7558,
    "true_tre": 0.4147,
}


@pytest.fixture(scope="module")
def lab():
    return evaluate_lab_scans(TRIALS[:3], LAB_PRESET)


@pytest.fixture(scope="module")
def clean():
    return evaluate_lab_scans(TRIALS[:3], None)


def test_lab_statistics_are_pinned(lab):
    markers, scans = lab
    assert markers.found.all() and scans.calibrated.all()
    stats = {
        "table_iii_mean": markers.thesis_vs_manual_mm.mean(),
        "table_iv_mean": markers.thesis_residual_mm.mean(),
        "ours_vs_truth": markers.error_mm.mean(),
        "fre": scans.fre_mm.mean(),
        "true_tre": scans.true_tre_mm.mean(),
    }
    for key, value in PINNED.items():
        assert stats[key] == pytest.approx(value, abs=0.01), (key, stats[key])


def test_lab_is_worse_than_clean_where_the_thesis_saw_it(lab, clean):
    lab_m, lab_s = lab
    clean_m, clean_s = clean
    assert lab_m.thesis_vs_manual_mm.mean() > 2.0 > 1.0 > clean_m.thesis_vs_manual_mm.mean()
    assert lab_m.thesis_residual_mm.mean() > 0.4 > 0.2 > clean_m.thesis_residual_mm.mean()
    assert lab_s.true_tre_mm.mean() > 3 * clean_s.true_tre_mm.mean()


def test_a_holder_scan_removes_the_asbuilt_offsets(lab):
    _, scans = lab
    assert (scans.holder_measured_tre_mm < scans.true_tre_mm).all()
    assert scans.holder_measured_tre_mm.mean() < 0.5 * scans.true_tre_mm.mean()


def test_thesis_pipeline_markers_feed_table_iv(lab):
    markers, _ = lab
    t = thesis_pipeline_markers(markers)
    np.testing.assert_array_equal(t.residual_mm, markers.thesis_residual_mm)
    assert "thesis_residual_mm" not in t


def test_the_preset_is_its_fit():
    """The shipped preset's two fitted values come out of ``fit_lab_preset`` on trials 1-6."""
    fit = fit_lab_preset(TRIALS[:6], LAB_PRESET)
    assert fit.preset.asbuilt_sd_mm == pytest.approx(LAB_PRESET.asbuilt_sd_mm, abs=0.02)
    assert fit.preset.pick.click_sd_vox == pytest.approx(LAB_PRESET.pick.click_sd_vox, abs=0.03)
    assert fit.table_iv_mean_mm == pytest.approx(0.67, abs=0.02)
    assert fit.table_iii_mean_mm == pytest.approx(3.03, abs=0.05)


def test_lab_table_iv_comparisons_hold_and_follow_the_residuals(lab, well_formed):
    markers = thesis_pipeline_markers(lab[0])
    published = thesis.load("table_iv")
    comparisons = lab_table_iv_comparisons(markers, published)
    well_formed(comparisons)
    assert [c.verdict for c in comparisons] == [
        "consistent by construction",
        *["documented deviation"] * 4,
    ]
    mean, sd, worst, anova, _ = comparisons
    assert mean.ours == pytest.approx(markers.residual_mm.mean())
    assert sd.ours == pytest.approx(markers.residual_mm.std())
    assert anova.ours < 0.05  # offsets fixed per marker: the markers differ (a prediction)
    # the fitted mean: within its tolerance at Table IV's 0.67 mm (trials 1-3 alone give
    # 0.62 mm, the notebook's 15 trials 0.67), outside it 0.2 mm above
    for extra, within in ((0.0, True), (0.2, False)):
        moved = markers.residual_mm + (thesis.value("calib_tre_mean") - mean.ours) + extra
        shifted = lab_table_iv_comparisons(markers.assign(residual_mm=moved), published)
        assert shifted[0].ours == pytest.approx(thesis.value("calib_tre_mean") + extra)
        assert shifted[1].ours == pytest.approx(sd.ours)  # a shift leaves the SD
        fresh = Report("00_test")
        fresh.record(shifted)
        if within:
            fresh.check()
        else:
            with pytest.raises(AssertionError, match="lab: Procrustes residual"):
                fresh.check()
    # one marker's residual set to its printed AAT + 3 mm: the largest AAT miss is 3 mm
    aat = published[published.marker != "AAM"].groupby("marker", sort=False).aat_mean_mm.first()
    off = markers.copy()
    off.loc[off.marker == "green", "residual_mm"] = aat["green"] + 3.0
    assert lab_table_iv_comparisons(off, published)[2].ours == pytest.approx(3.0)


def test_lab_prediction_comparisons_are_the_scans_means(lab, well_formed):
    _, scans = lab
    comparisons = lab_prediction_comparisons(scans)
    well_formed(comparisons)
    assert all(c.verdict == "beyond the thesis" and c.thesis is None for c in comparisons)
    fre, tre, holder = (c.ours for c in comparisons)
    assert fre == pytest.approx(scans.fre_mm.mean())
    assert tre == pytest.approx(scans.true_tre_mm.mean())
    assert holder == pytest.approx(scans.holder_measured_tre_mm.mean()) and holder < tre
    assert f"({HOLDER_SCAN_SD_MM:g} mm)" in comparisons[2].reason
    doubled = lab_prediction_comparisons(scans.assign(fre_mm=2 * scans.fre_mm))
    assert doubled[0].ours == pytest.approx(2 * fre) and doubled[1:] == comparisons[1:]


def test_calibration_budget_settings_are_the_thesiss_and_frozen():
    s = CalibrationBudgetSettings()
    # the fit's two targets: Table III's and Table IV's printed overall means
    assert s.table_iii_mean_mm == thesis.value("calib_localisation_error_mean") == 3.03
    assert s.table_iv_mean_mm == thesis.value("calib_tre_mean") == 0.67
    assert s.click_range_vox == (0.0, 2.0) and s.iterations == 14
    assert s.holder_scan_sd_mm == HOLDER_SCAN_SD_MM == 0.05
    assert (s.fit_scans, s.budget_scans) == (4, 5)  # notebooks 02 and 03
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.holder_scan_sd_mm = 1.0


def test_the_holder_scans_sd_reaches_the_evaluation_and_the_reason():
    scan = render_lab_scan(lab_recipe(TRIALS[0], LAB_PRESET))
    _, default = evaluate_lab_scans([], LAB_PRESET, scans=[scan])
    rough = CalibrationBudgetSettings(holder_scan_sd_mm=1.0)
    _, worse = evaluate_lab_scans([], LAB_PRESET, scans=[scan], settings=rough)
    # the same draws at 20x the SD: the holder-measured TRE grows, nothing else moves
    assert worse.holder_measured_tre_mm[0] > 5 * default.holder_measured_tre_mm[0]
    same = ["fre_mm", "true_tre_mm", "thesis_fre_mm", "thesis_true_tre_mm"]
    assert worse[same].equals(default[same])
    assert "(0.05 mm)" in lab_prediction_comparisons(default)[2].reason
    assert "(1 mm)" in lab_prediction_comparisons(worse, rough)[2].reason


def test_the_fit_follows_its_settings():
    """Three bisection steps, and lower targets give a smaller offset SD and click jitter."""
    few = CalibrationBudgetSettings(iterations=3)
    fit = fit_lab_preset(TRIALS[:1], LAB_PRESET, settings=few)
    assert (fit.steps.parameter == "pick.click_sd_vox").sum() == 3
    lower = dataclasses.replace(few, table_iii_mean_mm=2.5, table_iv_mean_mm=0.4)
    low = fit_lab_preset(TRIALS[:1], LAB_PRESET, settings=lower)
    assert low.preset.asbuilt_sd_mm < fit.preset.asbuilt_sd_mm
    assert low.preset.pick.click_sd_vox < fit.preset.pick.click_sd_vox
    assert low.table_iv_mean_mm < fit.table_iv_mean_mm
