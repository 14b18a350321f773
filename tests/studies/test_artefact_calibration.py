"""The artefact calibration before the procedure (issue 19.4): the needle's offset is measured
once, then undone in every frame of the loop; a needle the calibration cannot see leaves the
finder uncalibrated and the row says so."""

import pytest

from sunram_lab.feedback.needle_finder import NeedleFinder
from sunram_lab.studies import closed_loop as cl
from sunram_lab.world.spec import World

SEED = 8  # not among the reported seeds (across_worlds.REPORT_SEED on)


def _world(**imaging):
    d = World.preset("thesis").to_dict()
    d["name"] = "thesis, " + ", ".join(f"{k}={v}" for k, v in imaging.items())
    d["imaging"].update(imaging)
    return World.from_json(d)


SHIFTED = _world(bloom_offset_along_mm=2.0)


def test_the_calibration_measures_a_bloom_shifted_along_the_needle():
    prep = cl._prepare(SEED, cl.ProcedureSettings(world=SHIFTED, segmenter="finder"))
    cal = cl.calibrate_finder(NeedleFinder(), prep)
    assert cal is not None and cal.tip_source == "bloom"
    assert cal.along_mm == pytest.approx(2.0, abs=0.3) and abs(cal.across_mm) < 0.3


def test_the_calibrated_loop_undoes_the_shift_the_uncalibrated_one_carries():
    rows = {}
    for calibrated in (False, True):
        ps = cl.ProcedureSettings(
            world=SHIFTED, segmenter="finder", artefact_calibration=calibrated
        )
        rows[calibrated] = cl.run_procedure(SEED, "closed", ps)
    assert rows[True]["segmentation"]["artefact_calibrated"]
    assert not rows[False]["segmentation"]["artefact_calibrated"]
    assert rows[False]["final_tip_error_mm"] > 1.5  # the bloom's 2 mm, taken for the tip
    assert rows[True]["final_tip_error_mm"] < 1.0


def test_an_invisible_needle_leaves_the_finder_uncalibrated():
    prep = cl._prepare(SEED, cl.ProcedureSettings(world=_world(needle_contrast=0.0),
                                                  segmenter="finder"))  # fmt: skip
    finder = NeedleFinder()
    assert cl.calibrate_finder(finder, prep) is None and finder.artefact is None
