"""Studies hand notebooks their comparisons (``report.Comparison``): verdicts and reasons live
in the study, the notebook only records them (issue 17)."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from sunram_lab import thesis
from sunram_lab.report import CHECKED_VERDICTS, Comparison
from sunram_lab.robot.workspace import WorkspaceSettings, monte_carlo_map
from sunram_lab.studies.kinematics import iii5_inverse_kinematics, table_v_forward_kinematics
from sunram_lab.studies.workspace import (
    CENTRE_REGION_MM,
    WorkspaceStudySettings,
    grid_origin_readings,
    ik_cone_readings,
    monte_carlo,
    workspace_numbers,
)


def test_table_v_flags_the_inconsistent_row_and_its_comparisons_hold(report):
    table, summary, comparisons = table_v_forward_kinematics()
    assert (~table["consistent"]).sum() == 1  # trial 4, grid: printed z contradicts its error
    report.record(comparisons)
    report.check()
    assert list(report.comparisons()["verdict"]) == [
        "consistent by construction",
        "documented deviation",
    ]
    assert 0.3 < summary.iloc[2] < 0.4  # Table I's two-digit step sizes miss by ~0.35 mm


def test_iii5_discretised_pose_rounds_to_the_printed_joints(report):
    ik = iii5_inverse_kinematics()
    report.record(ik.comparisons)
    report.check()
    printed = ik.table["thesis"].to_numpy()
    assert np.array_equal(ik.table["ours, discretised rounded"].to_numpy()[:4], printed[:4])
    assert ik.tip_error_mm < 1e-6 and ik.direction_error < 1e-6


def test_workspace_numbers_on_a_small_map_carry_one_comparison_per_row(report):
    settings = WorkspaceSettings(n_samples=20_000)
    grid, tips = monte_carlo_map(np.random.default_rng(3), settings)
    table, comparisons = workspace_numbers(grid, tips, WorkspaceStudySettings(maps=settings))
    assert [c.quantity for c in comparisons] == list(table.index)
    checked = [c for c in comparisons if c.verdict in CHECKED_VERDICTS]
    assert all(c.tolerance is not None for c in checked)
    report.record(comparisons)  # every verdict well-formed (Report.compare validates)
    assert len(report.comparisons()) == len(table)


def test_workspace_study_settings_defaults_are_iii1():
    s = WorkspaceStudySettings()
    assert s.maps == WorkspaceSettings()
    keys = ("samples", "voxel_mm", "ik_directions", "opaque_threshold")
    maps = (s.maps.n_samples, s.maps.voxel_mm, s.maps.n_directions, s.maps.opaque_threshold)
    assert maps == tuple(thesis.value(f"workspace_{k}") for k in keys)
    np.testing.assert_array_equal(s.centre_region_mm, CENTRE_REGION_MM)
    box_l = np.prod(np.diff(s.centre_region_mm, axis=1)) / 1e6
    assert box_l == pytest.approx(thesis.value("workspace_centre_volume"))  # III-1's 0.33 L
    assert list(s.spread_seeds) == list(range(1000, 1010))
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.seed = 8
    with pytest.raises(ValueError, match="centre_region_mm"):
        WorkspaceStudySettings(centre_region_mm=((0.0, 1.0),))


def test_workspace_study_settings_drive_the_runs():
    small = WorkspaceSettings(n_samples=5000)
    s = WorkspaceStudySettings(maps=small, seed=3)
    grid, tips = monte_carlo(s)
    _, reference = monte_carlo_map(np.random.default_rng(3), small)
    np.testing.assert_array_equal(tips, reference)
    _, other = monte_carlo(dataclasses.replace(s, seed=4))
    assert not np.array_equal(other, tips)
    table, _ = workspace_numbers(grid, tips, s)
    left_half = ((-40.0, 0.0), (0.0, 75.0), (20.0, 75.0))
    half, _ = workspace_numbers(grid, tips, dataclasses.replace(s, centre_region_mm=left_half))
    assert half.loc["centre region volume (L)", "ours"] == pytest.approx(0.165)
    assert (
        0
        < half.loc["centre-region share (%)", "ours"]
        < table.loc["centre-region share (%)", "ours"]
    )
    spread = grid_origin_readings(
        settings=dataclasses.replace(s, first_spread_seed=11, n_seeds_spread=2)
    )
    assert spread["seed"].tolist() == [11, 11, 12, 12]
    sub = dataclasses.replace(
        grid, indices=grid.indices[::20], quality=grid.quality[::20], counts=grid.counts[::20]
    )
    one = dataclasses.replace(s, cone_half_angles_deg=(90.0,), ik_normalisations=("max",))
    readings, maps = ik_cone_readings(sub, one)
    assert list(maps) == [(90.0, "max")] and readings["cone half-angle (°)"].tolist() == [90.0]


def test_record_refuses_what_is_not_a_comparison(report):
    with pytest.raises(TypeError, match="Comparison"):
        report.record([{"quantity": "x"}])
    report.record(Comparison("x", None, 1.0, verdict="beyond the thesis"))
    assert report.comparisons()["quantity"].tolist() == ["x"]


def test_marker_targets_name_what_a_table_misses():

    from sunram_lab.studies.marker_detection import meets_targets, uneven_comparisons

    good = pd.DataFrame({"found": [True, True], "error_mm": [0.05, 0.08]})
    assert meets_targets(good, 0.1, 0.3) == []
    bad = pd.DataFrame({"found": [True, False], "error_mm": [0.05, 0.45]})
    missed = meets_targets(bad, 0.1, 0.3)
    assert any("not found" in m for m in missed) and any("worst 0.450" in m for m in missed)
    reasons = [c.reason for c in uneven_comparisons(bad)]
    assert reasons == ["target < 0.1 mm (missed)", "target < 0.3 mm (missed)"]
