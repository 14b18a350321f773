"""III-6 replayed (Table VI): the twin measurement set, both strategies, the readings of eq. 24."""

import numpy as np
import pandas as pd
import pytest

from sunram_lab import thesis
from sunram_lab.errors import FeedbackError
from sunram_lab.report import Report
from sunram_lab.studies import kalman_replay as kr

MM = 1e-9  # mm, for numbers fixed by construction
PIN_MM = 1e-3  # mm, pinned regression values of the seeded set
PIN_DEG = 1e-3  # degrees


@pytest.fixture(scope="module")
def mset():
    return kr.twin_measurements(0)


@pytest.fixture(scope="module")
def result(mset):
    return kr.replay_set(mset)


def test_twin_set_has_the_thesis_statistics(mset):
    s = mset.statistics()
    # by construction: III-5's 8.81 mm / 7.48° feed-forward, 1.28 mm segmentation
    assert s["feed_forward_distance_mm"] == pytest.approx(8.81, abs=MM)
    assert s["feed_forward_angle_deg"] == pytest.approx(7.48, abs=1e-9)
    assert s["segmentation_distance_mm"] == pytest.approx(1.28, abs=MM)
    # the base jump is where III-6 saw it
    assert s["base_jump_stage"] == 3 and s["base_jump_max_mm"] > 3.0
    # independent of the fit: the stage tips' spread (III-5's 1.93 mm is over its whole path)
    assert s["feed_forward_distance_sd_mm"] == pytest.approx(1.6806, abs=PIN_MM)
    table = mset.statistics_table()
    assert table.loc["feed_forward_distance_mm", "thesis"] == 8.81
    assert table.loc["segmentation_distance_mm", "thesis"] == 1.28
    assert mset.measurements.shape == (4, 2, 3) and mset.planned.shape == (4, 6)
    np.testing.assert_allclose(mset.planned[-1, :3], [33.47, 94.32, 23.93], atol=MM)


def test_twin_set_is_reproducible_and_seeded():
    a, b, c = kr.twin_measurements(5), kr.twin_measurements(5), kr.twin_measurements(6)
    np.testing.assert_array_equal(a.measurements, b.measurements)
    assert not np.allclose(a.measurements, c.measurements)
    gen = kr.twin_measurements(np.random.default_rng(5))
    np.testing.assert_array_equal(gen.measurements, a.measurements)


def test_replay_pinned_on_seed_0(result):
    want = [
        [1.3059, 6.2180],
        [0.8552, 2.7848],
        [2.0069, 4.9322],
        [2.0041, 3.9430],
        [1.3059, 6.2180],
        [0.3017, 1.3866],
        [2.2824, 6.5800],
        [1.7070, 1.9829],
    ]
    got = result.table[["error_mm", "angle_deg"]].to_numpy()
    np.testing.assert_allclose(got[:, 0], np.array(want)[:, 0], atol=PIN_MM)
    np.testing.assert_allclose(got[:, 1], np.array(want)[:, 1], atol=PIN_DEG)
    assert list(result.table["strategy"]) == ["reorientation"] * 4 + ["insertion"] * 4
    # both strategies start from the same re-orientation step (II-G.6), as Table VI's it1 does
    np.testing.assert_array_equal(
        result.estimates["reorientation"][0], result.estimates["insertion"][0]
    )


def test_compare_table_vi_shape_and_thesis_rows(result):
    table = kr.compare_table_vi(result)
    assert table.shape == (8, 9)
    assert list(table.columns) == [
        "method",
        "quantity",
        "unit",
        "source",
        "it1",
        "it2",
        "it3",
        "it4",
        "mean",
    ]
    printed = thesis.load("table_vi")
    ours_thesis = table[table["source"] == "thesis"].reset_index(drop=True)
    pd.testing.assert_frame_equal(
        ours_thesis[["it1", "it2", "it3", "it4"]],
        printed[["it1", "it2", "it3", "it4"]].astype(float),
    )
    # within a few tenths of Table VI's means on this set: 0.43 / 0.24 mm, 0.19° / 0.10°
    ours = table[table["source"] == "ours"].set_index(["method", "quantity"])["mean"]
    assert ours["reorientation", "error"] == pytest.approx(1.5430, abs=PIN_MM)
    assert ours["insertion", "error"] == pytest.approx(1.3992, abs=PIN_MM)
    assert ours["reorientation", "angle"] == pytest.approx(4.4695, abs=PIN_DEG)
    assert ours["insertion", "angle"] == pytest.approx(4.0419, abs=PIN_DEG)


def test_table_vi_insertion_mean_is_1_16_not_the_texts_1_15():
    means = kr.table_vi_means().set_index(["method", "quantity"])
    assert means.loc[("insertion", "error"), "table_mean"] == pytest.approx(1.16, abs=1e-12)
    assert means.loc[("insertion", "error"), "text"] == 1.15
    # rounding cannot give 1.15 from the table; truncation gives all four printed means
    assert not means.loc[("insertion", "error"), "consistent_rounded"]
    assert means["consistent_truncated"].all()
    assert means.loc[("reorientation", "error"), "table_mean"] == pytest.approx(1.115, abs=1e-12)


def test_unit_reading_cannot_give_table_vi_angles(mset):
    unit = kr.replay_set(mset, kr.ReplaySettings(direction_reading="unit"))
    angles = unit.table[unit.table["strategy"] == "reorientation"]["angle_deg"]
    # the direction gain 0.0025/0.0525 keeps 95 % of the 7.48° plan at every iteration
    assert angles.min() > 6.0 >= thesis.load("table_vi")["it3"].max()
    literal = kr.replay_set(mset).means()
    assert literal.loc["reorientation", "angle_deg"] < 5.0


def test_ensemble_places_table_vi(mset):
    ens = kr.replay_ensemble(range(100))
    means = ens.groupby("strategy")[["error_mm", "angle_deg"]].mean()
    # literal eq. 24: the mean angles land near 4.65° / 3.94°
    assert means.loc["reorientation", "angle_deg"] == pytest.approx(4.65, abs=0.3)
    assert means.loc["insertion", "angle_deg"] == pytest.approx(3.94, abs=0.5)
    # the position error averages about 1.37 mm; the thesis's 1.11 mm is a low draw
    assert means.loc["reorientation", "error_mm"] == pytest.approx(1.37, abs=0.08)
    share = (ens[ens["strategy"] == "reorientation"]["error_mm"] <= 1.115).mean()
    assert 0.03 < share < 0.3


def test_gating_drops_the_jumped_base_direction(mset):
    table = kr.gating_comparison(mset).set_index(["reading", "gating", "strategy"])
    assert table.loc[("segment", "off", "reorientation"), "decisions"] == "aaaa"
    assert table.loc[("segment", "on", "reorientation"), "decisions"] == "aapa"
    assert table.loc[("unit", "on", "insertion"), "decisions"] == "aapa"
    # the tip is still used at the jumped iteration: the position error is unchanged there
    off = table.loc[("segment", "off", "reorientation"), "error_mm"]
    on = table.loc[("segment", "on", "reorientation"), "error_mm"]
    assert on == pytest.approx(off, abs=1e-12)


def test_noise_sweep_grid_and_thesis_row(mset, result):
    sweep = kr.noise_sweep(mset)
    assert len(sweep) == 3**4 * 2
    thesis_rows = sweep[sweep["thesis_settings"]].set_index("strategy")
    means = result.means()
    for strategy in kr.STRATEGIES:
        assert thesis_rows.loc[strategy, "error_mm"] == pytest.approx(
            means.loc[strategy, "error_mm"], abs=1e-12
        )
    # trusting the measurement more pulls the estimate to the segmentation's error
    tight = sweep[
        (sweep["measurement_position_variance_mm2"] == 0.1)
        & (sweep["process_position_variance_mm2"] == 100.0)
        & (sweep["strategy"] == "reorientation")
    ]["error_mm"]
    loose = sweep[
        (sweep["measurement_position_variance_mm2"] == 10.0)
        & (sweep["process_position_variance_mm2"] == 1.0)
        & (sweep["strategy"] == "reorientation")
    ]["error_mm"]
    assert tight.mean() < 1.5 < 4.0 < loose.mean()


def test_replay_rejects_wrong_measurement_shape(mset):
    with pytest.raises(FeedbackError, match=r"measurements: expected shape \(n, 2, 3\)"):
        kr.replay(mset.measurements[:, 0], mset.planned, mset.needle)


def test_replay_rejects_mismatched_plan(mset):
    with pytest.raises(FeedbackError, match=r"planned: expected shape \(4, 6\)"):
        kr.replay(mset.measurements, mset.planned[:3], mset.needle)


def test_replay_rejects_non_finite_needle(mset):
    needle = mset.needle.copy()
    needle[0, 0] = np.nan
    with pytest.raises(FeedbackError, match="needle: expected finite"):
        kr.replay(mset.measurements, mset.planned, needle)


def test_rejects_unknown_reading():
    with pytest.raises(FeedbackError, match="direction_reading: expected one of"):
        kr.ReplaySettings(direction_reading="mm")


def test_rejects_base_jump_stage_outside_the_insertion():
    with pytest.raises(FeedbackError, match="base_jump_stage: expected 1..4"):
        kr.TwinMeasurementSettings(base_jump_stage=5)


# the comparisons the notebook records (verdicts and reasons live here, not in notebook 06)

STATS = {"feed_forward_distance_mm": 8.81, "segmentation_distance_mm": 1.28, "base_jump_stage": 3}


def hand_result(errors=(1.0, 2.0, 0.5, 1.5), angles=(4.0, 6.0, 3.0, 5.0)):
    table = pd.DataFrame(
        {
            "strategy": ["reorientation"] * 2 + ["insertion"] * 2,
            "error_mm": errors,
            "angle_deg": angles,
        }
    )
    return kr.ReplayResult(table, {}, {}, np.zeros((4, 6)), {})


def test_measurement_set_comparisons_are_by_construction_and_follow_the_statistics(well_formed):
    cs = kr.measurement_set_comparisons(STATS)
    well_formed(cs)
    assert [c.verdict for c in cs] == ["consistent by construction"] * 3
    assert [c.ours for c in cs] == [8.81, 1.28, 3]
    assert [c.thesis for c in cs] == [
        thesis.value("path_planned_distance_mean"),
        thesis.value("path_segmented_distance_mean"),
        3,
    ]
    assert [c.tolerance for c in cs] == [0.01, 0.01, 0]
    report = Report("00_test")
    report.record(cs)
    report.check()  # the set is built to the thesis's numbers
    # a set whose jump is elsewhere is no longer consistent, and the report says so
    moved = kr.measurement_set_comparisons(dict(STATS, base_jump_stage=2))
    assert moved[2].ours == 2 and moved[:2] == cs[:2]
    report = Report("00_test")
    report.record(moved)
    with pytest.raises(AssertionError, match="stage of the base jump"):
        report.check()


def test_table_vi_comparisons_are_the_means_per_strategy(well_formed):
    cs = kr.table_vi_comparisons(hand_result())
    well_formed(cs)
    assert [c.quantity for c in cs] == [
        "mean error, re-orientation",
        "mean error, insertion",
        "mean angle, re-orientation",
        "mean angle, insertion",
    ]
    assert [c.ours for c in cs] == pytest.approx([1.5, 1.0, 5.0, 4.0])
    assert [c.thesis for c in cs] == [
        thesis.value("kalman_reorientation_error_mean"),
        thesis.value("kalman_insertion_error_mean"),
        thesis.value("kalman_reorientation_angle_mean"),
        thesis.value("kalman_insertion_angle_mean"),
    ]
    assert {c.verdict for c in cs} == {"documented deviation"}
    assert [c.unit for c in cs] == ["mm", "mm", "deg", "deg"]
    assert "eq. 24 read literally" in cs[2].reason and "eq. 24" not in cs[0].reason
    # the insertion error follows the table, the rest stays
    moved = kr.table_vi_comparisons(hand_result(errors=(1.0, 2.0, 2.5, 3.5)))
    assert moved[1].ours == pytest.approx(3.0)
    assert [c.ours for c in moved[::2]] + [moved[3].ours] == pytest.approx([1.5, 5.0, 4.0])


def test_table_vi_text_comparison_is_the_printed_mean_beside_the_text(well_formed):
    (c,) = kr.table_vi_text_comparisons()
    well_formed([c])
    assert c.thesis == 1.15 and c.ours == pytest.approx(1.16, abs=1e-12)
    assert c.verdict == "documented deviation" and "truncated" in c.reason
    vi = kr.table_vi_means()
    insertion_error = (vi["method"] == "insertion") & (vi["quantity"] == "error")
    vi.loc[insertion_error, "table_mean"] = 2.5
    vi.loc[~insertion_error, "table_mean"] = 99.0  # the other rows are not this comparison
    (moved,) = kr.table_vi_text_comparisons(vi)
    assert moved.ours == 2.5 and moved.thesis == 1.15
