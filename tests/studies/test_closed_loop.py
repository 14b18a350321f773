"""Whole simulated procedures (studies.closed_loop)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from sunram_lab.studies.closed_loop import (
    ProcedureSettings,
    paired_table,
    run_procedure,
    run_procedures,
    share_below,
    summary,
)


@pytest.fixture(scope="module")
def pair():
    return run_procedure(5, "open"), run_procedure(5, "closed")


def test_same_seed_same_numbers():
    a, b = run_procedure(6, "open"), run_procedure(6, "open")
    keys = ["final_tip_error_mm", "target_error_mm", "path_error_mm", "seconds", "lesion"]
    assert [a[k] for k in keys] == [b[k] for k in keys]


def test_open_and_closed_share_the_seed_set_up(pair):
    op, cl = pair
    assert op["lesion"] == cl["lesion"]
    assert op["path_error_mm"] == cl["path_error_mm"]
    assert op["reinsertions"] == 0
    assert 0 <= cl["reinsertions"] <= ProcedureSettings().policy.max_reinsertions
    assert cl["seconds"] > op["seconds"] > 0


def test_open_loop_has_the_thesis_preset_error_scale(pair):
    op, _ = pair
    # the thesis preset gives III-5's 8.81 mm on its path; other lesions' paths scatter
    assert 3.0 < op["path_error_mm"] < 20.0
    assert op["final_tip_error_mm"] > 2.0


def test_ideal_robot_closed_loop_hits_the_lesion():
    r = run_procedure(2, "closed", ProcedureSettings(preset="ideal", drop_rate=0.0))
    assert r["final_tip_error_mm"] < 1.5


def test_closed_loop_quality_on_twenty_seeded_procedures():
    # pins the loop's quality on the thesis preset (issue 10's target: 95 % under 1.5 mm);
    # measured: 20 of 20 under 1.5 mm, median about 0.5 mm, about 1.1 re-insertions each
    # (the loop fitting joint offsets to each stage managed 3 of 20)
    table = run_procedures(range(20), "closed")
    errors = table["final_tip_error_mm"]
    assert int((errors < 1.5).sum()) >= 18
    assert float(errors.max()) < 3.0
    assert float(np.median(errors)) < 1.0
    assert float(table["reinsertions"].mean()) <= 2.0


def test_summary_and_shares():
    t = pd.DataFrame(
        {
            "final_tip_error_mm": [0.5, 1.0, 2.0, 4.0],
            "path_error_mm": [8.0] * 4,
            "reinsertions": [0, 1, 1, 2],
            "seconds": [40.0] * 4,
            "verified": [True, False, True, True],
        }
    )
    s = summary(t)
    assert s["median_mm"] == 1.5 and s["max_mm"] == 4.0
    assert share_below(t["final_tip_error_mm"], 1.5) == 0.5
    # a success is verified and within: the unverified 1.0 mm procedure is none
    assert s["verified_share"] == 0.75 and s["success_share"] == 0.25
    assert s["false_verified"] == 1  # the verified 4.0 mm one
    table = paired_table(t, t)
    assert np.isclose(table.loc["closed", "share_below_3mm"], 0.5)
    assert np.isclose(table.loc["closed", "verified_share"], 0.75)


def test_rejects_unknown_preset_and_loop():
    with pytest.raises(ValueError, match="preset"):
        ProcedureSettings(preset="nope")
    with pytest.raises(ValueError, match="loop"):
        run_procedure(0, "sideways")


def test_the_thesis_world_gives_todays_numbers():
    # the thesis world is the default code path bit for bit (seed 3), and its numbers are pinned
    from sunram_lab.world.spec import World

    r = run_procedure(3, "closed", ProcedureSettings(world=World.preset("thesis")))
    default = run_procedure(3, "closed")
    keys = ("final_tip_error_mm", "path_error_mm", "target_error_mm", "seconds", "outcome")
    assert [r[k] for k in keys] == [default[k] for k in keys]
    # pinned to 1 µm, not to the last bit: another CPU rounds the fits differently. Re-pinned
    # on 2026-12-17 when the calibration's marker fits moved to markers._fit_robust (centres
    # within 0.02 mm of before): the plan's entry moved by 4 µm with them, the discretised
    # steps changed, so this seed's II-G.5 path error went 12.170 -> 9.262 mm and its final tip
    # error 0.109 -> 0.270 mm
    assert r["final_tip_error_mm"] == pytest.approx(0.2702969050988421, abs=1e-3)
    # the one II-G.5 evaluation line of procedure.evaluate (arc length along the needle from the
    # tip)
    assert r["path_error_mm"] == pytest.approx(9.262145169983025, abs=1e-3)
    assert r["target_error_mm"] == pytest.approx(0.27029776600518, abs=1e-3)
    assert (r["reinsertions"], r["lesion"]) == (1, 2)
    assert r["seconds"] == pytest.approx(71.61086507416934, abs=0.01)
    assert r["outcome"] == "at_target_verified"


def test_a_world_field_changes_the_procedure():
    from sunram_lab.world.spec import World

    w = World.preset("thesis").replace(**{"robot.j4_sag_steps": 8.0})
    a = run_procedure(3, "open")
    b = run_procedure(3, "open", ProcedureSettings(world=w))
    assert a["lesion"] == b["lesion"]
    assert abs(a["final_tip_error_mm"] - b["final_tip_error_mm"]) > 1.0
    assert b["drawn"]["robot"]["j4_sag_steps"] == 8.0


def test_variants_share_the_preparation_and_give_run_procedures_rows():
    import dataclasses

    from sunram_lab.studies.closed_loop import run_variants

    base = ProcedureSettings(preset="ideal", drop_rate=0.0)
    held = dataclasses.replace(base, policy=dataclasses.replace(base.policy, final_frames=1))
    t = run_variants([2], {"as built": base, "one frame": held})
    assert t["variant"].tolist() == ["as built", "one frame"]
    for name, settings in (("as built", base), ("one frame", held)):
        alone = run_procedure(2, "closed", settings)
        row = t[t["variant"] == name].iloc[0]
        for key in ("final_tip_error_mm", "seconds", "outcome", "estimate_bound_mm", "lesion"):
            assert row[key] == alone[key], (name, key)


def test_variants_that_prepare_differently_are_refused():
    from sunram_lab.studies.closed_loop import run_variants

    with pytest.raises(ValueError, match="more than the policy"):
        run_variants([2], {"a": ProcedureSettings(), "b": ProcedureSettings(preset="ideal")})
    with pytest.raises(ValueError, match="at least one"):
        run_variants([2], {})


@pytest.mark.parametrize("rate", [-0.1, 1.0, float("nan")])
def test_a_drop_rate_outside_zero_to_one_is_refused_by_name(rate):
    with pytest.raises(ValueError, match="drop_rate"):
        ProcedureSettings(drop_rate=rate)
