"""Procrustes' comparisons (notebook 03): verdicts and reasons live in the study (issue 17)."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from sunram_lab import thesis
from sunram_lab.robot.model import SUNRAM7
from sunram_lab.studies import procrustes
from sunram_lab.studies.marker_detection import CLEAN_TWIN_REASON


def fake_markers(n_trials=4, seed=0, big="blue"):
    """Residual rows per marker and trial (evaluate_scans-like); ``big`` has 10x the residual."""
    rng = np.random.default_rng(seed)
    rows = [
        {
            "scan": f"trial_{t + 1:02d}",
            "marker": name,
            "residual_mm": (10.0 if name == big else 1.0) * rng.uniform(0.01, 0.02),
        }
        for t in range(n_trials)
        for name in SUNRAM7.marker_names
    ]
    return pd.DataFrame(rows)


def test_table_iv_comparison_follows_the_residuals(well_formed):
    markers = fake_markers()
    (c,) = procrustes.table_iv_comparisons(markers)
    well_formed([c])
    assert c.thesis == thesis.value("calib_tre_mean")
    assert c.ours == pytest.approx(markers.residual_mm.mean())
    assert c.verdict == "not reproducible" and c.reason == CLEAN_TWIN_REASON
    (shifted,) = procrustes.table_iv_comparisons(
        markers.assign(residual_mm=markers.residual_mm + 1)
    )
    assert shifted.ours == pytest.approx(c.ours + 1)


def test_anova_comparison_is_the_anova_p(well_formed):
    biased, _ = procrustes.residual_anova(fake_markers(n_trials=8, big="blue"))
    unbiased, _ = procrustes.residual_anova(fake_markers(n_trials=8, big=None))
    (c,) = procrustes.anova_comparisons(biased)
    (d,) = procrustes.anova_comparisons(unbiased)
    well_formed([c, d])
    assert c.ours == biased.pvalue < 1e-6 < unbiased.pvalue == d.ours
    assert c.thesis == thesis.value("calib_anova_p")


def test_printed_values_comparisons_recompute_the_printed_tests(report, well_formed):
    t4, t3 = thesis.load("table_iv"), thesis.load("table_iii")
    comparisons = procrustes.printed_values_comparisons(t4, t3)
    well_formed(comparisons)
    report.check()  # the SD row reading holds within its tolerance
    p_iv, blue_red, p_iii, sd_row = comparisons
    # what the notebook's markdown and the lab's sources quote
    assert p_iv.ours == pytest.approx(0.164, abs=0.001)
    assert blue_red.ours == pytest.approx(1.0, abs=0.01)
    assert p_iii.ours == pytest.approx(0.415, abs=0.001)
    assert sd_row.verdict == "consistent by construction" and 0 <= sd_row.ours <= 0.01
    # Table III indexed by marker (as notebook 03 holds it) gives the same rows
    indexed = t3.set_index("marker").drop("all")
    assert procrustes.printed_values_comparisons(t4, indexed) == comparisons


def test_printed_values_comparisons_follow_the_printed_tables(report):
    t4, t3 = thesis.load("table_iv"), thesis.load("table_iii")
    before = procrustes.printed_values_comparisons(t4, t3)
    # a printed SD row 0.05 mm off breaks the reading: the check must fail
    off = t4.copy()
    sd_row = (off.marker == "AAM") & (off.axis == "error_sd_mm")
    off.loc[sd_row, "trial_1"] += 0.05
    after = procrustes.printed_values_comparisons(off, t3)
    checks = procrustes.printed_table_iv_checks(t4).loc["trial_1"]
    miss = checks["AAM SD, printed"] - checks["population SD of signed axis errors"]
    assert after[3].ours == pytest.approx(max(before[3].ours, abs(miss + 0.05)))
    assert after[3].ours > 0.03
    report.record(after)
    with pytest.raises(AssertionError, match="Table IV SD row"):
        report.check()
    # blue's printed AAT 0.5 mm above red's: the ANOVA p and the Tukey blue-red p drop
    apart = t4.copy()
    red = apart.loc[apart.marker == "red", "aat_mean_mm"].iloc[0]
    apart.loc[apart.marker == "blue", "aat_mean_mm"] = red + 0.5
    moved = procrustes.printed_values_comparisons(apart, t3)
    assert moved[0].ours < before[0].ours and moved[1].ours < 0.05 < before[1].ours
    assert moved[2] == before[2]  # Table III's p does not depend on Table IV
    # only the numbers move, never the quantities, verdicts or reasons
    assert [dataclasses.replace(c, ours=0) for c in moved] == [
        dataclasses.replace(c, ours=0) for c in before
    ]


def test_printed_values_comparisons_take_table_iii_in_either_form():
    t3 = thesis.load("table_iii")
    assert isinstance(procrustes._per_marker(t3), pd.DataFrame)
    assert "all" not in procrustes._per_marker(t3).index
    assert list(procrustes._per_marker(t3.set_index("marker")).index) == list(
        procrustes._per_marker(t3).index
    )


def test_procrustes_settings_are_the_thesiss_and_frozen():
    s = procrustes.ProcrustesSettings()
    assert s.trials == "table_iv_trials" and s.alpha == 0.05
    # the trials Table IV prints: its own columns
    printed = [c for c in thesis.load("table_iv").columns if c.startswith("trial_")]
    assert [f"trial_{int(t[6:])}" for t in s.printed_trials] == printed
    assert s.printed_trials == ("trial_01", "trial_02", "trial_03", "trial_14", "trial_15")
    assert procrustes.ProcrustesSettings(printed_trials=["trial_02"]).printed_trials == (
        "trial_02",
    )  # a papermill list is held as a tuple
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.alpha = 0.01


def test_the_settings_choose_table_ivs_trials_and_the_significant_pairs():
    markers = fake_markers(n_trials=15).assign(rbf_x_mm=0.0, rbf_y_mm=0.0, rbf_z_mm=0.0)
    default = procrustes.table_iv(markers)
    assert [c for c in default.columns if c.startswith("trial_")] == [
        "trial_01",
        "trial_02",
        "trial_03",
        "trial_14",
        "trial_15",
    ]
    two = procrustes.ProcrustesSettings(printed_trials=("trial_04", "trial_09"))
    t = procrustes.table_iv(markers, settings=two)
    assert [c for c in t.columns if c.startswith("trial_")] == ["trial_04", "trial_09"]
    _, pairs = procrustes.residual_anova(fake_markers(n_trials=8, big="blue"))
    assert len(procrustes.significant_pairs(pairs)) == 5  # blue against each of the others
    every = procrustes.ProcrustesSettings(alpha=1.01)
    assert len(procrustes.significant_pairs(pairs, every)) == len(pairs) == 15
    assert procrustes.significant_pairs(pairs, procrustes.ProcrustesSettings(alpha=0.0)).empty
