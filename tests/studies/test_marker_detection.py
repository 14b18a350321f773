"""The study tables (Table III, Table IV, ANOVA/Tukey, found per case) on made-up tables."""

import numpy as np
import pandas as pd
import pytest

from sunram_lab.robot.model import SUNRAM7
from sunram_lab.studies import marker_detection as study
from sunram_lab.studies import procrustes

NAMES = list(SUNRAM7.marker_names)
MARKERS = np.asarray(SUNRAM7.markers_rbf_mm)


def fake_markers(n_trials=4, order=None, seed=0, big="blue"):
    """evaluate_scans-like marker rows; ``big`` has much larger residuals and errors."""
    rng = np.random.default_rng(seed)
    rows = []
    for t in range(n_trials):
        for name in order or NAMES:
            m = NAMES.index(name)
            scale = 10.0 if name == big else 1.0
            rows.append(
                {
                    "scan": f"trial_{t + 1:02d}",
                    "marker": name,
                    "found": True,
                    "expected": True,
                    "error_mm": scale * rng.uniform(0.01, 0.02),
                    "thesis_error_mm": rng.uniform(0.1, 0.2),
                    "vs_manual_mm": rng.uniform(0.5, 0.9),
                    "thesis_vs_manual_mm": rng.uniform(0.5, 0.9),
                    "rbf_x_mm": MARKERS[m, 0] + t / 100,
                    "rbf_y_mm": MARKERS[m, 1],
                    "rbf_z_mm": MARKERS[m, 2],
                    "residual_mm": scale * rng.uniform(0.01, 0.02),
                }
            )
    return pd.DataFrame(rows)


def test_table_iii_means_per_marker_in_marker_order():
    shuffled = ["cyan", "blue", "red", "purple", "green", "yellow"]
    markers = fake_markers(order=shuffled)
    published = pd.DataFrame({"marker": NAMES, "mean_mm": np.arange(6.0), "sd_mm": np.ones(6)})
    t = study.table_iii(markers, published=published)
    assert list(t.index) == [*NAMES, "all"]
    blue = markers[markers.marker == "blue"]
    assert t.loc["blue", ("mean", "ours vs truth")] == pytest.approx(blue.error_mm.mean())
    assert t.loc["blue", ("SD", "ours vs truth")] == pytest.approx(blue.error_mm.std())
    assert t.loc["all", ("mean", "ours vs manual pick")] == pytest.approx(
        markers.vs_manual_mm.mean()
    )
    assert t.loc["green", ("thesis", "mean")] == 1.0


def test_table_iv_layout_with_aat_and_aam():
    markers = fake_markers(order=NAMES[::-1])
    printed = ["trial_01", "trial_03"]
    t = procrustes.table_iv(markers, settings=procrustes.ProcrustesSettings(printed_trials=printed))
    assert list(t.columns) == ["GT (mm)", *printed, "AAT (mm)", "SD AAT (mm)"]
    assert list(t.index[:3]) == [("red", "x"), ("red", "y"), ("red", "z")]
    assert list(t.index[-2:]) == [("AAM", "error (mm)"), ("AAM", "SD (mm)")]
    assert t.loc[("yellow", "x"), "GT (mm)"] == MARKERS[3, 0]
    assert t.loc[("yellow", "x"), "trial_03"] == pytest.approx(MARKERS[3, 0] + 0.02)
    res = markers[markers.marker == "cyan"].residual_mm
    assert t.loc[("cyan", "z"), "AAT (mm)"] == pytest.approx(res.mean())
    trial = markers[markers.scan == "trial_03"].residual_mm
    assert t.loc[("AAM", "error (mm)"), "trial_03"] == pytest.approx(trial.mean())
    assert t.loc[("AAM", "SD (mm)"), "trial_03"] == pytest.approx(trial.std())
    assert t.loc[("AAM", "error (mm)"), "AAT (mm)"] == pytest.approx(markers.residual_mm.mean())


def test_tukey_pairs_are_labelled_by_the_groups_they_compare():
    # rows not in marker_names order: groupby(sort=False) would mislabel the pairs
    markers = fake_markers(n_trials=8, order=["cyan", "blue", "red", "purple", "green", "yellow"])
    anova, pairs = procrustes.residual_anova(markers)
    assert anova.pvalue < 1e-6 and len(pairs) == 15
    assert list(pairs.iloc[0][["marker a", "marker b"]]) == ["red", "green"]
    significant = pairs[pairs["p (Tukey HSD)"] < 0.05]
    # exactly the five pairs with the big (blue) marker differ
    assert len(significant) == 5
    pairs_with = zip(significant["marker a"], significant["marker b"], strict=True)
    assert all("blue" in pair for pair in pairs_with)


def test_found_per_case_lists_expected_markers_that_are_missing():
    markers = fake_markers(n_trials=2)
    markers.loc[(markers.scan == "trial_01") & (markers.marker == "green"), ["found"]] = False
    markers.loc[(markers.scan == "trial_01") & (markers.marker == "green"), "error_mm"] = np.nan
    hidden = (markers.scan == "trial_02") & (markers.marker == "yellow")
    markers.loc[hidden, ["found", "expected"]] = False
    scans = pd.DataFrame(
        {"scan": ["trial_01", "trial_02"], "fre_mm": 0.1, "true_tre_mm": 0.1, "threshold_factor": 1}
    )
    t = study.found_per_case(markers, scans)
    assert t.loc["trial_01", "missing"] == "green" and t.loc["trial_01", "found"] == 5
    assert t.loc["trial_02", "missing"] == "" and t.loc["trial_02", "may_be_missing"] == "yellow"
    assert t.loc["trial_02", "expected"] == 5
    assert t.loc["trial_01", "mean_error_mm"] == pytest.approx(
        markers[(markers.scan == "trial_01") & markers.found].error_mm.mean()
    )


def test_evaluate_scans_is_evaluate_scan_then_tabulate():
    from sunram_lab.world.datasets import load_recipes

    recipe = next(r for r in load_recipes("stress") if r.name == "marker_hidden")
    ev = study.evaluate_scan(recipe)
    assert ev.error == "" and ev.seconds > 0 and ev.calibration is not None
    markers, scans = study.tabulate_evaluations([ev])
    again, _ = study.evaluate_scans([recipe])
    pd.testing.assert_frame_equal(markers, again, check_exact=False, rtol=1e-9, atol=1e-9)
    yellow = markers[markers.marker == "yellow"].iloc[0]
    assert not yellow.expected and not yellow.found
    assert scans.loc[0, "expected"] == 5 and scans.loc[0, "found"] == 5 and scans.loc[0, "ok"]


def test_snr8_uneven_markers_of_the_stress_set_meet_the_targets():
    # the target: < 0.3 mm mean at SNR 8 with a hollow shell, a dark cap, a bubble
    from sunram_lab.world.datasets import load_recipes

    recipes = [r for r in load_recipes("stress") if r.snr == 8 and r.marker_features]
    features = {f for r in recipes for _, f in r.marker_features}
    assert {"hollow_shell", "dark_cap", "bubble"} <= features
    markers, scans = study.evaluate_scans(recipes)
    assert scans.calibrated.all() and (scans.found >= scans.expected).all()
    per_case = study.found_per_case(markers, scans)
    assert (per_case.missing == "").all()
    assert per_case.mean_error_mm.max() < 0.3 and markers.error_mm.max() < 0.6


def test_fre_tre_comparisons_follow_the_scans():
    from sunram_lab import thesis
    from sunram_lab.report import Comparison

    scans = pd.DataFrame({"scan": ["a", "b"], "fre_mm": [0.1, 0.3], "true_tre_mm": [0.05, 0.07]})
    fre, tre = study.fre_tre_comparisons(scans)
    assert isinstance(fre, Comparison) and isinstance(tre, Comparison)
    assert fre.ours == pytest.approx(0.2) and fre.thesis == thesis.value("calib_tre_mean")
    assert fre.verdict == "not reproducible" and fre.reason == study.CLEAN_TWIN_REASON
    assert tre.ours == pytest.approx(0.06) and tre.thesis is None
    assert tre.verdict == "beyond the thesis"
    worse, _ = study.fre_tre_comparisons(scans.assign(fre_mm=scans.fre_mm + 1))
    assert worse.ours == pytest.approx(1.2)
    # notebook 02's clean Table III row gives the same reason
    assert study.clean_comparisons(fake_markers(), 3.03)[0].reason == study.CLEAN_TWIN_REASON


def test_marker_detection_settings_are_notebook_02s_and_frozen():
    import dataclasses

    from sunram_lab.world.datasets import load_recipes

    s = study.MarkerDetectionSettings()
    assert (s.trials, s.stress, s.uneven, s.otsu_scans) == (
        "table_iv_trials",
        "stress",
        "uneven",
        "calibration_32",
    )
    assert s.targets == study.MarkerTargets(clean_mm=0.1, noisy_mm=0.3, worst_mm=0.6)
    assert len(load_recipes(s.trials)) == 15 and len(load_recipes(s.otsu_scans)) == 32
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.trials = "stress"
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.targets.clean_mm = 1.0


def test_the_settings_targets_reach_the_comparisons():
    markers = fake_markers()  # mean error ~0.04 mm, worst (blue) 0.1-0.2 mm
    default = study.MarkerDetectionSettings()
    strict = study.MarkerDetectionSettings(targets=study.MarkerTargets(0.02, 0.15, 0.6))
    assert [c.reason for c in study.uneven_comparisons(markers)] == [
        "target < 0.1 mm (met)",
        "target < 0.3 mm (met)",
    ]
    assert [c.reason for c in study.uneven_comparisons(markers, strict)] == [
        "target < 0.02 mm (missed)",
        "target < 0.15 mm (missed)",
    ]
    clean = study.clean_comparisons(markers, 3.03, default)[1]
    assert clean.reason == "target < 0.1 mm mean on clean scans"
    assert study.clean_comparisons(markers, 3.03, strict)[1].reason == (
        "target < 0.02 mm mean on clean scans"
    )
    scans = pd.DataFrame({"calibrated": [True, True]})
    stress = study.stress_comparisons(markers, scans, 27, 32, strict)[1]
    assert stress.reason == "target < 0.15 mm at SNR 8 with uneven markers"
    assert study.stress_comparisons(markers, scans, 27, 32)[1].reason.startswith("target < 0.3")
