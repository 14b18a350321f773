"""The lab preset's statistics, pinned (seeded), its fit, and the holder measurement."""

from __future__ import annotations

import numpy as np
import pytest

from sunram_lab.studies.calibration_budget import (
    evaluate_lab_scans,
    fit_lab_preset,
    thesis_pipeline_markers,
)
from sunram_lab.world.calibration_lab import LAB_PRESET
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
