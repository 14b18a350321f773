"""A pushed lesion is followed (issue 19.3): the loop finds the lesion in its own frames and aims
and verifies at where it is now, not where it was picked."""

import pytest

from sunram_lab.studies.closed_loop import ProcedureSettings, run_procedure
from sunram_lab.world.spec import World

#: the thesis world, with the lesion pushed along the needle and shifted across it (issue 18)
PUSHED = World.preset("thesis").replace(
    **{"tissue.target_push_mm_per_10mm": 1.5, "tissue.target_lateral_shift_mm": 1.5}
)
SEED = 1000  # a tuning seed


@pytest.fixture(scope="module")
def runs():
    return {
        follow: run_procedure(SEED, "closed", ProcedureSettings(world=PUSHED, track_lesion=follow))
        for follow in (False, True)
    }


def test_without_the_lesion_the_loop_verifies_at_where_it_was(runs):
    blind = runs[False]
    assert blind["lesion_moved_mm"] > 2.0  # the needle pushed it this far
    assert blind["lesion_sightings"] == 0
    # the tip is where the lesion was picked: a verified claim, truly off by the push
    assert blind["final_tip_error_mm"] > 2.0


def test_following_the_lesion_ends_at_where_it_is_now(runs):
    seen = runs[True]
    assert seen["lesion_sightings"] > 0
    assert seen["lesion_displacement_mm"] == pytest.approx(seen["lesion_moved_mm"], abs=0.6)
    assert seen["final_tip_error_mm"] < 1.0
    assert seen["final_tip_error_mm"] < runs[False]["final_tip_error_mm"] - 1.5


def _pushed(seed):
    import dataclasses

    from sunram_lab.studies.across_worlds import (
        FIELD_GROUPS,
        AcrossWorldsSettings,
        world_without,
    )

    # the thesis world with the lab's lesion push (drawn per seed in the lab's ranges)
    world = world_without("thesis", FIELD_GROUPS["lesion pushed"], "lab")
    settings = dataclasses.replace(AcrossWorldsSettings().procedure, world=world)
    row = run_procedure(seed, "closed", settings)  # a tuning seed
    if not row["lesion_moved_mm"] > 2.0:  # pushed, most of it in the last 10 mm of advance
        pytest.fail(f"the premise changed: the lesion moved {row['lesion_moved_mm']:.2f} mm")
    return row, settings.policy.verify_tolerance_mm


def test_a_lesion_pushed_where_the_needle_hides_it_is_not_verified_as_reached():
    # seed 1002: the last sighting a stage before the target, the move it showed diluted by
    # the unseen advance's variance; until 2026-12-18: verified, truly 2.1 mm off (see
    # LesionSpec.significance). Now the move counts: the aim follows the lesion
    row, tolerance = _pushed(1002)
    assert row["lesion_sightings"] > 0
    assert not (row["verified"] and row["final_tip_error_mm"] > tolerance)


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="known limit, measured 2026-12-18 (LesionSpec.significance): the push in the last "
    "stage is unseen (the needle's bloom hides the lesion at the target); 1 of 200 pushed "
    "lesions (tuning seeds) is falsely verified, this one: truly 2.15 mm off",
)
def test_a_lesion_pushed_in_the_last_stage_is_not_falsely_verified():
    row, _ = _pushed(1115)
    assert not (row["verified"] and row["final_tip_error_mm"] > 2.0)  # issue 19's "false"


def test_a_dark_lesion_ahead_of_a_small_bloom_is_not_taken_for_the_tip():
    """The thesis world with the lab's B0-scaled artefact (the bloom 1.4 mm at this needle's
    angle): tuning seed 1003 aims at the phantom's dark lesion. Until 2026-12-18 the finder took
    the lesion's disc ahead of the shaft for the bloom, the tips found 2-9 mm ahead of the
    needle, and the procedure ended unverified 7.5 mm off after 2 re-insertions. With the
    lesion's disc flattened (``LesionWatch.dark_disc``) it is reached."""
    import dataclasses

    from sunram_lab.studies.across_worlds import AcrossWorldsSettings, world_without

    world = world_without("thesis", ("imaging.artefact_width_b0_dependent",), "lab")
    settings = dataclasses.replace(AcrossWorldsSettings().procedure, world=world)
    row = run_procedure(1003, "closed", settings)
    assert row["lesion"] == 1  # the dark one (0.7)
    assert row["final_tip_error_mm"] < 1.5
