"""Discretisation studies (Table V rerun, notebook 04's and the benchmark's tables)."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from sunram_lab import thesis
from sunram_lab.studies import discretisation as study


def _table(errors, seconds):
    """A compare_methods-like table: {method: per-trial values}."""
    rows = [
        {"trial": n + 1, "method": m, "tip_error_mm": e, "seconds": s}
        for m in errors
        for n, (e, s) in enumerate(zip(errors[m], seconds[m], strict=True))
    ]
    return pd.DataFrame(rows)


def test_ratios_are_means_over_trials():
    errors = {"grid": [0.2, 0.1], "optimal": [0.1, 0.1], "optimal@grid": [0.2, 0.05]}
    seconds = {"grid": [1.0, 3.0], "optimal": [0.5, 1.0], "optimal@grid": [0.25, 1.0]}
    r = study.ratios(_table(errors, seconds), methods=("grid",)).loc["grid"]
    assert r["time theirs/ours (2°)"] == pytest.approx((2.0 + 3.0) / 2)
    assert r["error ours(2°)/theirs"] == pytest.approx((0.5 + 1.0) / 2)
    assert r["error ours(their angle)/theirs"] == pytest.approx((1.0 + 0.5) / 2)
    assert r["time theirs/ours (their angle)"] == pytest.approx((4.0 + 3.0) / 2)


def test_ratios_name_the_tolerance():
    errors = {"grid": [0.2], "optimal": [0.1], "optimal@grid": [0.2]}
    table = _table(errors, errors)
    assert (
        "time theirs/ours (3°)"
        in study.ratios(
            table, ("grid",), settings=study.DiscretisationSettings(max_angle_deg=3.0)
        ).columns
    )


def test_iteration_statistics_drop_the_largest_as_outlier():
    histories = [np.array([1.0, 0.25, 0.1]), np.array([1.0, 0.5, 0.4, 0.35, 0.1])]
    table = pd.DataFrame({"method": ["joint_effect"] * 2, "iteration": [2, 4]})
    reach, stats = study.iteration_statistics(histories, table)
    assert reach["below_0.2_mm"].tolist() == [2, 4]
    assert reach["below_0.3_mm"].tolist() == [1, 4]
    assert reach["best_iteration"].tolist() == [2, 4]
    assert stats.loc["outlier iteration", "ours"] == 4
    assert stats.loc["below 0.2 mm w/o outlier: mean", "ours"] == 2
    assert stats.loc["below 0.2 mm: mean", "thesis"] == thesis.value(
        "discretise_joint_iters_below_0p2mm_mean"
    )


def test_iterations_to_reach():
    assert study.iterations_to_reach([0.5, 0.3, 0.1], 0.2) == 2
    assert study.iterations_to_reach([0.5, 0.3], 0.2) is None


def test_tolerance_for_mean_error_is_exact():
    fronts = [
        pd.DataFrame({"angle_deg": [0.0, 1.0, 3.0], "tip_error_mm": [0.5, 0.2, 0.1]}),
        pd.DataFrame({"angle_deg": [0.0, 2.0], "tip_error_mm": [0.3, 0.1]}),
    ]
    assert study.mean_error_against_tolerance(fronts, [0.0, 2.0]) == pytest.approx([0.4, 0.15])
    assert study.tolerance_for_mean_error(fronts, 0.16) == 2.0
    assert study.tolerance_for_mean_error(fronts, 0.01) == float("inf")


@pytest.fixture(scope="module")
def table_v():
    return thesis.load("table_v")


@pytest.fixture(scope="module")
def trials(table_v):
    return study.table_v_trials(table_v)


def test_rerun_table_v_reproduces_the_grid(table_v, trials):
    """Trial 2 only (fast): the grid's printed steps and iteration, rounding's steps."""
    t2 = trials.loc[[2]]
    ours, _ = study.compare_methods(
        np.stack(t2["tip"]),
        np.stack(t2["direction"]),
        list(t2["steps_rounded"]),
        settings=study.DiscretisationSettings(iterations=50),
    )
    ours["trial"] = 2
    rerun = study.rerun_table_v(table_v[table_v.trial == 2], ours)
    assert rerun.loc[(2, "grid"), "reproduced"]
    assert rerun.loc[(2, "grid"), "our_iter"] == rerun.loc[(2, "grid"), "thesis_iter"]
    assert rerun.loc[(2, "rounding"), "reproduced"]


def test_ours_at_thesis_angles_is_never_worse(trials):
    at = study.ours_at_thesis_angles(trials.loc[[1, 2]])
    assert len(at) == 6
    assert (at["ours_error_mm"] <= at["thesis_error_mm"] + 1e-9).all()
    assert at.loc[(1, "joint_effect"), "ours_steps"] == (77, 13, 43, 69, -9)


# --------------------------------------------------------------------------------------------
# the comparisons notebook 04 records (report.Comparison lists)


def _methods_table(scale=1.0):
    """A compare_methods-like table, two trials of every method."""
    methods = {  # method: (tip errors, seconds, needle angles)
        "rounding": ([0.5, 0.3], [0.001, 0.003], [1.0, 2.0]),
        "grid": ([0.1, 0.05], [0.05, 0.07], [3.0, 4.0]),
        "joint_effect": ([0.08, 0.06], [0.4, 0.2], [5.0, 7.0]),
        "optimal": ([0.09, 0.07], [0.01, 0.02], [1.5, 1.9]),
        "optimal@joint_effect": ([0.06, 0.05], [0.02, 0.03], [5.0, 7.0]),
    }
    return pd.DataFrame(
        [
            {"trial": n + 1, "method": m, "tip_error_mm": scale * e, "seconds": s, "angle_deg": a}
            for m, values in methods.items()
            for n, (e, s, a) in enumerate(zip(*values, strict=True))
        ]
    )


def _by_quantity(comparisons):
    return {c.quantity: c for c in comparisons}


def test_summary_comparisons_follow_the_table(well_formed):
    comparisons = study.summary_comparisons(_methods_table())
    well_formed(comparisons)
    c = _by_quantity(comparisons)
    assert list(c)[:2] == ["rounding tip error, mean of 10", "rounding tip error, SD of 10"]
    assert c["grid tip error, mean of 10"].ours == pytest.approx(0.075)
    assert c["grid tip error, SD of 10"].ours == pytest.approx(np.std([0.1, 0.05], ddof=1))
    assert c["joint_effect tip error, SD of 10"].thesis == thesis.value(
        "discretise_joint_error_sd_mm"
    )
    assert c["ours (2°) tip error, mean of 10"].ours == pytest.approx(0.08)
    assert c["ours at joint effect's angles, mean of 10"].ours == pytest.approx(0.055)
    doubled = _by_quantity(study.summary_comparisons(_methods_table(scale=2.0)))
    assert doubled["grid tip error, mean of 10"].ours == pytest.approx(0.15)


def test_time_comparisons_follow_the_table(well_formed):
    table = _methods_table()
    comparisons = study.time_comparisons(table)
    well_formed(comparisons)
    c = _by_quantity(comparisons)
    assert c["grid time, mean of 10"].ours == pytest.approx(0.06)
    assert c["grid time, mean of 10"].thesis == thesis.value("discretise_grid_time_mean_s")
    assert c["ours (2°) time, mean of 10"].thesis is None
    table.loc[table.method == "joint_effect", "seconds"] = [1.0, 3.0]
    slower = _by_quantity(study.time_comparisons(table))
    assert slower["joint effect time, mean of 10"].ours == pytest.approx(2.0)


def test_iteration_comparisons_one_per_statistic(well_formed):
    histories = [np.array([1.0, 0.25, 0.1]), np.array([1.0, 0.5, 0.4, 0.35, 0.1]), [1.0, 0.1]]
    table = pd.DataFrame({"method": ["joint_effect"] * 3, "iteration": [2, 4, 1]})
    _, stats = study.iteration_statistics(histories, table)
    comparisons = study.iteration_comparisons(stats)
    well_formed(comparisons)
    quantities = [f"joint effect iterations, {q}" for q in stats.index]
    assert [c.quantity for c in comparisons] == quantities
    assert [c.ours for c in comparisons] == stats["ours"].tolist()
    assert [c.thesis for c in comparisons] == stats["thesis"].tolist()
    stats.loc["outlier iteration", "ours"] = 999.0
    moved = _by_quantity(study.iteration_comparisons(stats))
    assert moved["joint effect iterations, outlier iteration"].ours == 999.0


def test_pareto_comparisons_follow_their_inputs(well_formed):
    table = _methods_table()
    comparisons = study.pareto_comparisons(2.5, table)
    well_formed(comparisons)
    match, largest = comparisons
    assert match.ours == 2.5 and match.thesis is None
    assert str(thesis.value("discretise_joint_error_mean_mm")) in match.note
    assert largest.ours == 7.0
    assert largest.thesis == thesis.value("discretise_joint_max_angle_deg_printed")
    table.loc[table.method == "joint_effect", "angle_deg"] = [9.0, 1.0]
    assert study.pareto_comparisons(3.0, table)[0].ours == 3.0
    assert study.pareto_comparisons(3.0, table)[1].ours == 9.0


# --------------------------------------------------------------------------------------------
# the experiment's settings (DiscretisationSettings)


def test_settings_defaults_are_table_v(trials):
    s = study.DiscretisationSettings()
    assert s.iterations == thesis.value("discretise_joint_iterations")
    assert isinstance(s.iterations, int)
    assert len(trials) + s.n_extra == thesis.value("discretise_n_trials")  # ten, five printed
    assert study.DiscretisationSettings(iterations=None) == s  # None: Table V's
    assert study.DiscretisationSettings(iterations=50).iterations == 50
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.max_angle_deg = 3.0
    with pytest.raises(ValueError, match="positive"):
        study.DiscretisationSettings(max_angle_deg=0.0)


def test_trial_targets_follow_the_settings(trials):
    tips, directions, starts = study.trial_targets(trials)
    assert tips.shape == directions.shape == (10, 3)
    np.testing.assert_array_equal(tips[:5], np.stack(trials["tip"]))
    np.testing.assert_array_equal(directions[:5], np.stack(trials["direction"]))
    assert [s is None for s in starts] == [False] * 5 + [True] * 5
    seeded = study.random_targets(5, np.random.default_rng(2024))
    np.testing.assert_array_equal(tips[5:], seeded[0])
    other, _, _ = study.trial_targets(trials, study.DiscretisationSettings(seed=1))
    assert not np.allclose(other[5:], tips[5:])
    fewer, _, fewer_starts = study.trial_targets(trials, study.DiscretisationSettings(n_extra=2))
    assert len(fewer) == len(fewer_starts) == 7
    given, given_directions, _ = study.trial_targets(
        trials, extra_tips=[tips[6]], extra_directions=[directions[6]]
    )
    assert len(given) == 6 and np.array_equal(given_directions[5], directions[6])
    with pytest.raises(ValueError, match="both or neither"):
        study.trial_targets(trials, extra_tips=[tips[6]])


def test_compare_methods_runs_the_settings(trials):
    """Trial 2: the joint effect's iterations and ours' tolerance come from the settings."""
    t2 = trials.loc[[2]]
    tips, directions = np.stack(t2["tip"]), np.stack(t2["direction"])
    tight = study.DiscretisationSettings(iterations=7, max_angle_deg=0.5)
    table, histories = study.compare_methods(tips, directions, settings=tight)
    assert len(histories[0]) == 7 + 1
    optimal = table[table.method == "optimal"].iloc[0]
    assert optimal["angle_deg"] <= 0.5 + 1e-9
    wide = study.DiscretisationSettings(iterations=4)
    table3, _ = study.compare_methods(tips, directions, settings=wide)
    optimal3 = table3[table3.method == "optimal"].iloc[0]
    assert 0.5 < optimal3["angle_deg"] <= 2.0 + 1e-9
    assert optimal3["tip_error_mm"] < optimal["tip_error_mm"]


def test_pareto_fronts_reach_the_settings_angle(trials):
    t2 = trials.loc[[2]]
    tips, directions = np.stack(t2["tip"]), np.stack(t2["direction"])
    narrow = study.pareto_fronts(
        tips, directions, study.DiscretisationSettings(front_max_angle_deg=1.0)
    )
    wide = study.pareto_fronts(
        tips, directions, study.DiscretisationSettings(front_max_angle_deg=3.0)
    )
    assert len(narrow) == len(wide) == 1
    assert narrow[0]["angle_deg"].max() <= 1.0 < wide[0]["angle_deg"].max() <= 3.0


def test_the_settings_name_ours_tolerance():
    at_3 = study.DiscretisationSettings(max_angle_deg=3.0)
    table = _methods_table()
    assert "ours (2°) tip error, mean of 10" in _by_quantity(study.summary_comparisons(table))
    assert "ours (3°) tip error, mean of 10" in _by_quantity(study.summary_comparisons(table, at_3))
    assert "ours (3°) time, mean of 10" in _by_quantity(study.time_comparisons(table, at_3))
    errors = {"grid": [0.2], "optimal": [0.1], "optimal@grid": [0.2]}
    columns = study.ratios(_table(errors, errors), ("grid",), settings=at_3).columns
    assert "time theirs/ours (3°)" in columns
