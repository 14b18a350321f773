"""Studies hand notebooks their comparisons (``report.Comparison``): verdicts and reasons live
in the study, the notebook only records them (issue 17)."""

import numpy as np
import pytest

from sunram_lab.report import CHECKED_VERDICTS, Comparison
from sunram_lab.robot.workspace import WorkspaceSettings, monte_carlo_map
from sunram_lab.studies.kinematics import iii5_inverse_kinematics, table_v_forward_kinematics
from sunram_lab.studies.workspace import workspace_numbers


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
    table, comparisons = workspace_numbers(grid, tips, settings)
    assert [c.quantity for c in comparisons] == list(table.index)
    checked = [c for c in comparisons if c.verdict in CHECKED_VERDICTS]
    assert all(c.tolerance is not None for c in checked)
    report.record(comparisons)  # every verdict well-formed (Report.compare validates)
    assert len(report.comparisons()) == len(table)


def test_record_refuses_what_is_not_a_comparison(report):
    with pytest.raises(TypeError, match="Comparison"):
        report.record([{"quantity": "x"}])
    report.record(Comparison("x", None, 1.0, verdict="beyond the thesis"))
    assert report.comparisons()["quantity"].tolist() == ["x"]


def test_marker_targets_name_what_a_table_misses():
    import pandas as pd

    from sunram_lab.studies.marker_detection import meets_targets, uneven_comparisons

    good = pd.DataFrame({"found": [True, True], "error_mm": [0.05, 0.08]})
    assert meets_targets(good, 0.1, 0.3) == []
    bad = pd.DataFrame({"found": [True, False], "error_mm": [0.05, 0.45]})
    missed = meets_targets(bad, 0.1, 0.3)
    assert any("not found" in m for m in missed) and any("worst 0.450" in m for m in missed)
    reasons = [c.reason for c in uneven_comparisons(bad)]
    assert reasons == ["target < 0.1 mm (missed)", "target < 0.3 mm (missed)"]
