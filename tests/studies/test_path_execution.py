"""III-5's execution half on the twin: the thesis preset, the comparison, the budget."""

import numpy as np
import pandas as pd
import pytest

from sunram_lab import thesis
from sunram_lab.report import Report
from sunram_lab.studies import path_execution as pe
from sunram_lab.world.robot_error import (
    TERMS,
    THESIS_DEFLECTION_MM_AT_50MM,
    THESIS_J3_SHORTFALL_STEPS,
    ErrorDraw,
    RobotErrorModel,
)


@pytest.fixture(scope="module")
def planned():
    return pe.plan_execution()


def test_plan_reaches_iii5_with_its_printed_steps(planned):
    path, steps = planned
    np.testing.assert_array_equal(steps.steps[-1], [70, 7, 20, 52, -59])
    assert steps.tip_error_mm < 0.05


def test_thesis_preset_reproduces_iii5_on_the_nominal_draw(planned):
    run = pe.run_path_execution(
        None, RobotErrorModel.thesis(), draw=ErrorDraw.nominal(), render=False, planned=planned
    )
    m = pe.path_metrics(run)
    assert m["planned_distance_mean_mm"] == pytest.approx(
        thesis.value("path_planned_distance_mean"), abs=0.02
    )
    assert m["planned_angle_deg"] == pytest.approx(thesis.value("path_planned_angle"), abs=0.02)
    # the SD is not fitted: it follows from our phantom's 32 mm depth (documented deviation)
    assert 1.2 < m["planned_distance_sd_mm"] < thesis.value("path_planned_distance_sd")


def test_the_fit_gives_the_preset_constants():
    fit = pe.fit_thesis_preset()
    assert fit["j3_shortfall_steps"] == pytest.approx(THESIS_J3_SHORTFALL_STEPS, abs=0.01)
    assert fit["deflection_mm_at_50mm"] == pytest.approx(THESIS_DEFLECTION_MM_AT_50MM, abs=0.01)


def test_perfect_robot_follows_the_plan(planned):
    run = pe.run_path_execution(
        None, RobotErrorModel(), draw=ErrorDraw.nominal(), render=False, planned=planned
    )
    m = pe.path_metrics(run)
    assert m["planned_distance_mean_mm"] < 0.05 and m["planned_angle_deg"] < 0.05


def test_rendered_run_segments_the_true_needle(planned):
    run = pe.run_path_execution(np.random.default_rng(0), planned=planned)
    assert len(run.frames) == len(run.imaged) > 20
    assert run.segmented_mask.mean() > 0.7
    err = np.linalg.norm(
        run.segmented_tips_rbf_mm - run.true_tips_rbf_mm[run.segmented_mask], axis=1
    )
    assert np.median(err) < 1.5
    table = pe.comparison_table(run)
    assert list(table["thesis"]) == [
        thesis.value(k)
        for k in (
            "path_planned_distance_mean",
            "path_planned_distance_sd",
            "path_planned_angle",
            "path_segmented_distance_mean",
            "path_segmented_distance_sd",
            "path_segmented_angle",
        )
    ]
    assert table["ours"].notna().all()
    fig13 = pe.fig13_data(run)
    assert fig13["segmented_line_rbf_mm"].shape == (2, 3)
    frame, plane, overlay = pe.fig12_data(run)
    assert overlay["planned_px"].shape == (len(run.planned_tips_rbf_mm), 2)


def test_error_budget_table_orders_the_terms():
    table = pe.error_budget_table(np.random.default_rng(1), n_draws=3)
    assert set(table.index) == {*TERMS, "all"}
    # J3's shortfall is the largest single cause; without any term the error is smaller
    assert table["distance_mean_mm only"].drop("all").idxmax() == "j3_shortfall"
    assert (
        table["distance_mean_mm without"].drop("all")
        <= table.loc["all", "distance_mean_mm only"] + 0.3
    ).all()


def test_segmentation_accuracy_meets_the_targets():
    table = pe.segmentation_accuracy(np.random.default_rng(2), n_frames=40)
    s = pe.accuracy_summary(table)
    assert s["tip error median (mm)"] < 1.5 and s["tip error 95 % (mm)"] < 3.0
    assert s["needle reported without one (%)"] == 0.0
    assert s["found (%)"] > 90


def test_geometry_helpers():
    c, d = pe.fit_line([[0, 0, 0], [1, 0, 0], [2, 0, 0]])
    np.testing.assert_allclose(d, [1, 0, 0])
    np.testing.assert_allclose(pe.orthogonal_distances_mm([[0, 2, 0]], c, d), [2.0])
    assert pe.angle_deg([1, 0, 0], [0, 1, 0]) == pytest.approx(90.0)


# ------------------------------------------------------------------------------ comparisons


def test_execution_comparisons_carry_the_tables_verdicts(planned, report, well_formed):
    run = pe.run_path_execution(
        np.random.default_rng(9),
        RobotErrorModel.thesis(),
        draw=ErrorDraw.nominal(),
        planned=planned,
    )
    table = pe.comparison_table(run)
    comparisons = pe.execution_comparisons(table)
    well_formed(comparisons)
    report.check()  # the two fitted numbers within their tolerance on the nominal draw
    assert [c.quantity for c in comparisons] == table["quantity"].tolist()
    assert [c.verdict for c in comparisons] == table["verdict"].tolist()
    assert {c.source for c in comparisons} == {"III-5"}
    fitted = [c for c in comparisons if c.verdict == "consistent by construction"]
    assert len(fitted) == 2 and {c.tolerance for c in fitted} == {pe.FITTED_TOLERANCE}
    assert all(c.tolerance is None for c in comparisons if c not in fitted)
    # ours follows the table, and a fitted number off by more than its tolerance fails
    table.loc[0, "ours"] += 1.0
    moved = pe.execution_comparisons(table)
    assert moved[0].ours == pytest.approx(comparisons[0].ours + 1.0)
    off = Report("00_test_off")
    off.record(moved)
    with pytest.raises(AssertionError, match="planned path: mean orthogonal distance"):
        off.check()


def test_segmentation_comparisons_follow_the_summary(well_formed):
    summary = pd.Series({"tip error median (mm)": 0.4, "tip error 95 % (mm)": 0.9})
    comparisons = pe.segmentation_comparisons(summary)
    well_formed(comparisons)
    assert [c.ours for c in comparisons] == [0.4, 0.9]
    assert all(c.thesis is None and c.verdict == "beyond the thesis" for c in comparisons)
    summary["tip error 95 % (mm)"] = 2.5
    assert pe.segmentation_comparisons(summary)[1].ours == 2.5
