"""The loop across worlds: tables and targets from procedure rows (issues 18-19)."""

import numpy as np
import pandas as pd
import pytest

from sunram_lab.report import Report
from sunram_lab.studies import across_worlds
from sunram_lab.studies.across_worlds import (
    REPORT_SEED,
    AcrossWorldsSettings,
    ablation_table,
    against_targets,
    world_comparisons,
    world_table,
)


def rows(world, loop, errors, verified, lesions=None):
    n = len(errors)
    return pd.DataFrame(
        {
            "world": world,
            "loop": loop,
            "seed": range(n),
            "lesion": lesions if lesions is not None else [i % 3 for i in range(n)],
            "final_tip_error_mm": errors,
            "verified": verified,
            "reinsertions": 1,
        }
    )


def test_an_unverified_procedure_is_never_a_success_and_a_wrong_claim_is_counted():
    t = pd.concat(
        [
            rows("thesis", "closed", [0.3, 0.4, 0.5, 2.5], [True, True, False, True]),
            rows("thesis", "open", [9.0, 12.0, 15.0, 20.0], [False] * 4),
        ]
    )
    w = world_table(t)
    closed = w.loc[("thesis", "closed")]
    assert closed["success_share"] == pytest.approx(0.5)  # 0.5 mm unverified does not count
    assert closed["false_verified"] == 1  # verified at 2.5 mm
    assert w.loc[("thesis", "open"), "verified_share"] == 0.0
    met = against_targets(w).set_index("quantity")["met"]
    assert not met["false_verified"] and not met["verified_share"]


def test_targets_met_on_a_good_world_and_report_only_on_harsh():
    good = rows("thesis", "closed", np.full(100, 0.3), np.ones(100, bool))
    harsh = rows("harsh", "closed", np.full(10, 8.0), np.zeros(10, bool))
    checks = against_targets(world_table(pd.concat([good, harsh])))
    assert checks[checks.world == "thesis"]["met"].all()
    h = checks[checks.world == "harsh"].set_index("quantity")
    assert h.loc["median_mm", "met"] is None and bool(h.loc["false_verified", "met"])


def test_the_comparisons_record_and_the_ablation_counts(tmp_path, monkeypatch):
    monkeypatch.setenv("SUNRAM_LAB_REPORTS", str(tmp_path))
    t = rows("lab", "closed", [0.8, 1.6], [True, True])
    report = Report("00_test")
    report.record(world_comparisons(world_table(t)))
    assert len(report.comparisons()) == 4
    ab = ablation_table(t.assign(variant="as built"))
    assert ab.loc["as built", "successes"] == "1 of 2"


def test_the_reported_seeds_are_the_untuned_ones():
    s = AcrossWorldsSettings(procedures=3)
    assert list(s.seeds) == [REPORT_SEED, REPORT_SEED + 1, REPORT_SEED + 2] and REPORT_SEED >= 2000


def test_one_seeds_loops_share_their_preparation_and_give_run_procedures_rows():
    from sunram_lab.studies.closed_loop import run_procedure, run_seed

    both = run_seed(3, ("open", "closed"))
    for row in both:
        alone = run_procedure(3, row["loop"])
        for key in ("final_tip_error_mm", "path_error_mm", "reinsertions", "seconds", "outcome"):
            assert row[key] == alone[key], key


def test_shortfalls_say_met_missed_or_reported():
    from sunram_lab.studies.across_worlds import shortfalls

    good = rows("thesis", "closed", np.full(10, 0.3), np.ones(10, bool))
    harsh = rows("harsh", "closed", np.full(10, 8.0), np.zeros(10, bool))
    lab = rows("lab", "closed", np.full(10, 3.0), np.zeros(10, bool))
    lines = shortfalls(against_targets(world_table(pd.concat([good, lab, harsh]))))
    assert "thesis: median_mm = 0.3 against 0.6: met" in lines
    assert "lab: median_mm = 3 against 1: MISSED" in lines
    assert "harsh: median_mm = 8 (reported; no target)" in lines


def test_the_field_groups_cover_every_world_field_once():
    import dataclasses

    from sunram_lab.studies.across_worlds import FIELD_GROUPS, world_without
    from sunram_lab.world import spec

    every = sorted(
        f"{s}.{f.name}" for s, cls in spec._SECTIONS.items() for f in dataclasses.fields(cls)
    )
    grouped = sorted(k for keys in FIELD_GROUPS.values() for k in keys)
    assert grouped == every  # a new field must join a group
    w = world_without("lab", FIELD_GROUPS["tracks"]).to_dict()
    assert w["tissue"]["track_after_retraction"] is False
    assert w["tissue"]["tip_response_in_tissue"] == [0.5, 0.9]  # the rest stays the lab's


def test_attribution_rows_and_table():
    from sunram_lab.studies.across_worlds import attribution_table, run_attribution

    groups = {"tracks": ("tissue.track_after_retraction",)}
    t = run_attribution(AcrossWorldsSettings(), "lab", groups=groups, procedures=1)
    assert t["group"].tolist() == ["tracks"]
    assert t["drawn"][0]["tissue"]["track_after_retraction"] is False
    full = rows("lab", "closed", [5.0], [False]).assign(seed=t["seed"])
    table = attribution_table(t, full)
    assert list(table.index) == ["none (the world as is)", "tracks"]
    assert table["median_change_mm"].iloc[0] == 0.0
    assert table.loc["tracks", "median_change_mm"] == pytest.approx(
        t["final_tip_error_mm"].iloc[0] - 5.0
    )


def test_first_seeds_are_the_worlds_closed_rows_of_the_first_reported_seeds():
    from sunram_lab.studies.across_worlds import attribution_table, first_seeds

    seeds = [REPORT_SEED - 1, REPORT_SEED, REPORT_SEED + 1, REPORT_SEED + 2]
    t = pd.concat(
        [
            rows(w, loop, [float(i) for i in range(4)], [True] * 4).assign(seed=seeds)
            for w in ("thesis", "lab")
            for loop in ("open", "closed")
        ],
        ignore_index=True,
    )
    t["final_tip_error_mm"] += np.arange(len(t)) / 100  # every row its own error
    settings = AcrossWorldsSettings()
    got = first_seeds(t, "lab", settings, 2)
    assert list(got.index) == [13, 14]  # lab, closed, seeds 5000 and 5001; not 4999
    assert (got["world"] == "lab").all() and (got["loop"] == "closed").all()
    assert list(got["seed"]) == [REPORT_SEED, REPORT_SEED + 1]
    assert list(first_seeds(t, "thesis", settings, 1, loop="open")["seed"]) == [REPORT_SEED]
    later = AcrossWorldsSettings(first_seed=REPORT_SEED + 1)
    assert list(first_seeds(t, "lab", later, 5)["seed"]) == [REPORT_SEED + 1, REPORT_SEED + 2]
    # the world as it is heads the attribution table, on those rows
    groups = t.loc[[13, 14]].assign(group="tracks", final_tip_error_mm=[0.1, 0.1])
    table = attribution_table(groups, got)
    assert table["procedures"].tolist() == [2, 2]
    assert table["median_mm"].iloc[0] == pytest.approx(got["final_tip_error_mm"].median())


def test_path_error_comparison_is_the_thesis_worlds_open_loop_mean():
    from sunram_lab import thesis
    from sunram_lab.report import Comparison
    from sunram_lab.studies.across_worlds import path_error_comparisons

    t = pd.concat(
        [
            rows("thesis", "open", [9.0, 9.0], [False] * 2).assign(path_error_mm=[8.0, 10.0]),
            rows("thesis", "closed", [0.3, 0.3], [True] * 2).assign(path_error_mm=[50.0] * 2),
            rows("lab", "open", [9.0, 9.0], [False] * 2).assign(path_error_mm=[70.0] * 2),
        ],
        ignore_index=True,
    )
    (c,) = path_error_comparisons(t)
    assert isinstance(c, Comparison)
    assert c.ours == pytest.approx(9.0) and c.thesis == thesis.value("path_planned_distance_mean")
    assert c.verdict == "documented deviation" and c.reason and c.unit == "mm"
    t.loc[0, "path_error_mm"] = 12.0
    assert path_error_comparisons(t)[0].ours == pytest.approx(11.0)


def test_world_comparisons_state_the_targets_in_their_reasons():
    closed = rows("lab", "closed", [0.8, 1.6], [True, True])
    opened = rows("lab", "open", [8.0, 9.0], [False, False])
    cs = world_comparisons(world_table(pd.concat([closed, opened])))
    reasons = {c.quantity: c.reason for c in cs}
    assert reasons["lab, closed loop: median true tip error"] == "issue 19's target: ≤ 1 mm"
    assert reasons["lab, closed loop: verified"] == "issue 19's target: ≥ 95 %"
    assert reasons["lab, closed loop: false verifications"] == "issue 19's target: ≤ 0"
    assert reasons["lab, open loop: median true tip error"] == ""
    assert {c.verdict for c in cs} == {"beyond the thesis"}


def test_one_seeds_worlds_share_its_scan_and_give_run_procedures_rows():
    import dataclasses

    from sunram_lab.studies.closed_loop import run_procedures, run_shared

    base = AcrossWorldsSettings().procedure
    runs = {w: dataclasses.replace(base, world=w) for w in ("thesis", "lab")}
    t = run_shared([4], runs, "open", column="world")
    assert t["world"].tolist() == ["thesis", "lab"]
    for world, settings in runs.items():
        alone = run_procedures([4], "open", settings).iloc[0]
        row = t[t["world"] == world].iloc[0]
        for key in alone.index.drop("compute_s"):  # every field but the CPU time
            assert repr(row[key]) == repr(alone[key]), (world, key)
    # loops per run (notebook 06: the unseen needle's world closed only, beside the others)
    per_run = run_shared([4], runs, {"thesis": ("open",), "lab": "open"}, column="world")
    assert per_run["world"].tolist() == ["thesis", "lab"]
    for key in t.columns.drop("compute_s"):
        assert per_run[key].astype(str).tolist() == t[key].astype(str).tolist(), key
    with pytest.raises(ValueError, match="not in runs: \\['harsh'\\]"):
        run_shared([4], runs, {"harsh": "open"})


def test_a_scan_made_for_other_settings_is_refused():
    import dataclasses

    from sunram_lab.studies.closed_loop import _prepare, prepare_scan, run_shared

    base = AcrossWorldsSettings().procedure
    scan = prepare_scan(4, base)
    with pytest.raises(ValueError, match=r"prepare_scan\(seed, settings\)"):
        _prepare(4, dataclasses.replace(base, lesions="phantom"), scan)
    with pytest.raises(ValueError, match="at least one"):
        run_shared([4], {})
    with pytest.raises(ValueError, match="loop"):
        run_shared([4], {"a": base}, "sideways")
    with pytest.raises(ValueError, match="distinct names"):
        from sunram_lab.studies.across_worlds import run_worlds

        run_worlds(AcrossWorldsSettings(worlds=("lab", "lab"), procedures=1))


def test_the_ablation_takes_the_as_built_rows_from_the_world_sweep():
    """``run_ablation(as_built=run_worlds rows)`` gives the rows it would run (compute_s
    aside) and refuses rows that do not cover its seeds."""
    from sunram_lab.studies.across_worlds import run_ablation, run_worlds

    settings = AcrossWorldsSettings(worlds=("thesis",), procedures=1, ablation_procedures=1)
    variants = {"as built": {}, "no cross slice": {"cross_plane": False}}
    sweep = run_worlds(settings, loops=("closed",))
    reused = run_ablation(settings, variants, as_built=sweep)
    ran = run_ablation(settings, variants)
    assert list(reused["variant"]) == list(ran["variant"]) == ["as built", "no cross slice"]
    assert list(reused.columns) == list(ran.columns)
    for col in ran.columns.drop("compute_s"):
        assert reused[col].astype(str).tolist() == ran[col].astype(str).tolist(), col
    with pytest.raises(ValueError, match="as_built: expected the 'thesis' world's closed rows"):
        run_ablation(
            AcrossWorldsSettings(worlds=("thesis",), procedures=1, ablation_procedures=2),
            variants,
            as_built=sweep,
        )


def test_unverified_reasons_counts_each_cause_per_world():
    table = pd.DataFrame({
        "world": ["thesis"] * 4 + ["lab"] * 2,
        "loop": ["closed"] * 5 + ["open"],
        "verified": [True, False, False, False, False, False],
        "final_tip_error_mm": [0.3, 9.0, 2.5, 3.5, 6.0, 8.0],
        "reason": [
            "",
            "the needle was not found in any frame at the target depth (after 2 ...)",
            "J5 is at its travel limit with the tip 2.4 mm short of the target; its 95 % bound ...",
            "J5 is at its travel limit with the tip 3.0 mm short of the target; its 95 % bound ...",
            "the tip was found in the first slice only; its 95 % bound ...",
            "open loop: nothing was measured",
        ],
    })  # fmt: skip
    out = across_worlds.unverified_reasons(table)
    got = {(r.world, r.cause): (r.procedures, r.share, r.median_true_error_mm)
           for r in out.itertuples()}
    assert got == {
        ("thesis", "J5 at its travel limit, the tip short"): (2, 0.5, 3.0),
        ("thesis", "needle not found at the target depth"): (1, 0.25, 9.0),
        ("lab", "tip found in one slice only"): (1, 1.0, 6.0),
    }


def test_in_the_unseen_needle_world_any_verification_misses_its_target():
    w = across_worlds.unseen_needle_world()
    assert w.name == "needle unseen" and w.imaging.needle_contrast == 0.0
    assert w.robot == across_worlds.World.preset("thesis").robot  # the thesis world otherwise
    none = rows("needle unseen", "closed", [9.0, 12.0, 15.0], [False] * 3)
    one = rows("needle unseen", "closed", [9.0, 12.0, 1.0], [False, False, True])
    met = {
        name: against_targets(world_table(t)).set_index("quantity")["met"]
        for name, t in (("none", none), ("one", one))
    }
    assert met["none"]["verified_share"] and met["none"]["false_verified"]
    assert not met["one"]["verified_share"]  # an upper bound here: 0 % verified at most
    assert met["one"]["median_mm"] is None  # report only
    (reason,) = [
        c.reason for c in world_comparisons(world_table(one)) if c.quantity.endswith("verified")
    ]
    assert reason == "issue 19's target: ≤ 0 %"


def test_the_share_of_needle_calibrations_that_read_nothing_is_reported_per_world():
    closed = rows("harsh", "closed", [8.0, 9.0, 10.0, 11.0], [False] * 4)
    closed["segmentation"] = [
        {"found": 3, "artefact_calibrated": ok} for ok in (True, False, True, True)
    ]
    opened = rows("harsh", "open", [12.0, 13.0], [False] * 2)
    opened["segmentation"] = [{}, {}]
    w = world_table(pd.concat([closed, opened]))
    assert w.loc[("harsh", "closed"), "needle_uncalibrated_share"] == pytest.approx(0.25)
    assert np.isnan(w.loc[("harsh", "open"), "needle_uncalibrated_share"])
    assert "needle_uncalibrated_share" not in world_table(rows("thesis", "closed", [0.3], [True]))
