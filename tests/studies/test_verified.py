"""Whole simulated procedures never claim what they did not measure (issue 19.1): the outcome in
every row, the open loop unverified, a rounded reported plane still verified on the thesis
world, an invisible needle never verified, and no success counted that was not verified."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from sunram_lab.feedback.policy import OUTCOMES
from sunram_lab.studies.closed_loop import (
    ProcedureSettings,
    paired_table,
    run_procedure,
    summary,
)
from sunram_lab.world.spec import World

FIELDS = ("outcome", "verified", "measured_stages", "estimated_error_mm", "estimate_bound_mm")


def test_every_row_carries_its_outcome_and_the_open_loop_claims_nothing():
    op = run_procedure(4, "open")
    assert set(FIELDS) <= set(op)
    assert (op["outcome"], op["verified"], op["measured_stages"]) == ("unverified", False, 0)
    assert math.isnan(op["estimated_error_mm"]) and math.isnan(op["estimate_bound_mm"])


def test_a_thesis_world_procedure_is_verified_with_its_bound():
    r = run_procedure(4, "closed", keep=True)
    loop = r["run"]["loop_result"]
    assert r["outcome"] in OUTCOMES and r["outcome"] == loop.outcome
    assert r["verified"] and r["outcome"] == "at_target_verified"
    assert r["measured_stages"] == loop.measured_stages > 0
    assert r["estimated_error_mm"] <= r["estimate_bound_mm"] < 1.5
    assert r["final_tip_error_mm"] < 1.5


def test_a_scanner_that_rounds_its_plane_to_0_01_mm_still_measures_and_verifies():
    world = World.preset("thesis").replace(**{"imaging.reported_plane_decimals": 2})
    r = run_procedure(4, "closed", ProcedureSettings(world=world), keep=True)
    assert r["drawn"]["imaging"]["reported_plane_decimals"] == 2
    loop = r["run"]["loop_result"]
    assert r["measured_stages"] >= len(loop.stages) - 1  # frames used, not discarded
    assert r["verified"] and r["final_tip_error_mm"] < 1.5


@pytest.mark.parametrize("seed", [21, 22])
def test_an_invisible_needle_is_never_verified(seed):
    world = World.preset("thesis").replace(**{"imaging.needle_contrast": 0.0})
    r = run_procedure(seed, "closed", ProcedureSettings(world=world), keep=True)
    assert r["outcome"] == "unverified" and not r["verified"]
    assert r["run"]["loop_result"].stages[-1].decision == "hold"


def test_no_success_is_counted_that_was_not_verified():
    t = pd.DataFrame(
        {
            "final_tip_error_mm": [0.2, 0.3, 0.4, 2.5],
            "path_error_mm": [8.0] * 4,
            "reinsertions": [1] * 4,
            "seconds": [50.0] * 4,
            "verified": [False, False, True, True],
        }
    )
    s = summary(t)
    assert s["success_share"] == 0.25  # only the verified 0.4 mm one
    assert s["verified_share"] == 0.5 and s["false_verified"] == 1
    row = paired_table(t, t).loc["closed"]
    assert row["share_below_1.5mm"] == 0.25 and row["share_below_3mm"] == 0.5
    # a table without the outcome is refused, not counted as successes
    with pytest.raises(ValueError, match="verified"):
        summary(t.drop(columns="verified"))
