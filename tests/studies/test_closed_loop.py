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
    # measured on main before the World existed (the default code path, seed 3)
    from sunram_lab.world.spec import World

    # pinned to 1 µm, not to the last bit: another CPU rounds the fits differently
    r = run_procedure(3, "closed", ProcedureSettings(world=World.preset("thesis")))
    assert r["final_tip_error_mm"] == pytest.approx(0.10907613668840857, abs=1e-3)
    # the one II-G.5 evaluation line of procedure.evaluate (arc length along the needle from the
    # tip); the projection rule the study used before gave 12.179272814966101
    assert r["path_error_mm"] == pytest.approx(12.169786982228084, abs=1e-3)
    assert r["target_error_mm"] == pytest.approx(0.10907494215028851, abs=1e-3)
    assert (r["reinsertions"], r["lesion"]) == (1, 2)
    # issue 19: the same needle, verified after one more round of four still frames (its first
    # round's 95 % bound was over 1.5 mm): 0.94 s later than the 69.0803587606951 s before
    assert r["seconds"] == pytest.approx(70.01830302869882, abs=0.01)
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
