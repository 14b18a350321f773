"""The twin's world as one spec (world.spec, issue 18): JSON round trip, refusals naming the
key, presets, draws, the thesis preset = today's twin, unmodelled fields refused."""

import json
from pathlib import Path

import numpy as np
import pytest

from sunram_lab.world.realtime import RealtimeSettings
from sunram_lab.world.robot_error import RobotErrorModel
from sunram_lab.world.spec import (
    FIELDS,
    PRESET_NAMES,
    NotModelledError,
    World,
    WorldError,
    preset_and_world,
    world_table,
)

README = Path(__file__).resolve().parents[2] / "README.md"

ISSUE_KEYS = {
    "robot": [
        "j3_shortfall_steps", "j3_shortfall_per_move", "j4_sag_steps", "j4_sag_per_move",
        "zero_offset_steps_sd", "missed_step_rate", "deflection_mm_at_50mm",
        "deflection_azimuth_sd_deg",
    ],
    "tissue": [
        "tip_response_in_tissue", "target_push_mm_per_10mm", "target_lateral_shift_mm",
        "track_after_retraction",
    ],
    "imaging": [
        "snr", "drop_rate", "latency_s", "needle_contrast", "bloom_radius_mm",
        "bloom_offset_along_mm", "bloom_offset_across_mm", "artefact_width_b0_dependent",
        "bubbles_per_frame", "reported_plane_decimals",
    ],
    "calibration": ["table_shift_mm", "target_pick_sd_mm"],
}


def test_the_keys_are_the_issues_exactly():
    d = World().to_dict()
    assert {s: list(d[s]) for s in ISSUE_KEYS} == ISSUE_KEYS
    assert set(d) == {"name", *ISSUE_KEYS}


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_round_trip_through_a_json_file(name, tmp_path):
    w = World.preset(name)
    path = tmp_path / f"{name}.json"
    w.to_json(path)
    back = World.from_json(path)
    assert back == w
    assert json.loads(path.read_text()) == w.to_dict()


def test_a_partial_file_keeps_the_thesis_values_for_the_rest():
    w = World.from_json({"imaging": {"snr": [6, 20]}, "name": "noisy"})
    assert w.imaging.snr == (6.0, 20.0) and w.name == "noisy"
    assert w.robot == World.preset("thesis").robot


@pytest.mark.parametrize(
    "data, message",
    [
        ({"imaging": {"snr": -1}}, r"imaging.snr: expected a number > 0 or \[low, high\], got -1$"),
        ({"imaging": {"snr": "high"}}, r'imaging.snr: expected a number > 0 or \[low, high\], got "high"'),
        ({"imaging": {"snrr": 5}}, "imaging.snrr: unknown key"),
        ({"optics": {}}, "optics: unknown section"),
        ({"robot": {"j3_shortfall_steps": [5, 2]}}, r"robot.j3_shortfall_steps: a range \[low, high\] needs low ≤ high"),
        ({"robot": {"j3_shortfall_per_move": 1}}, "robot.j3_shortfall_per_move: expected true or false, got 1"),
        ({"robot": {"missed_step_rate": 1.5}}, r"robot.missed_step_rate: expected a number in \[0, 1\]"),
        ({"imaging": {"drop_rate": 1.0}}, r"imaging.drop_rate: expected a number in \[0, 1\)"),
        ({"imaging": {"reported_plane_decimals": 0.5}}, "imaging.reported_plane_decimals: expected null or an integer"),
        ({"imaging": {"bubbles_per_frame": 1.5}}, "imaging.bubbles_per_frame: expected an integer"),
        ({"calibration": {"table_shift_mm": [0, 1, 2]}}, "calibration.table_shift_mm: expected"),
        ({"imaging": {"latency_s": [0.1, float("nan")]}}, "imaging.latency_s: expected"),
    ],
)
def test_bad_values_are_refused_naming_the_key(data, message):
    with pytest.raises(WorldError, match=message):
        World.from_json(data)


def test_a_bad_file_is_refused_with_its_name(tmp_path):
    p = tmp_path / "w.json"
    p.write_text("{not json")
    with pytest.raises(WorldError, match="w.json: not JSON"):
        World.from_json(p)
    with pytest.raises(WorldError, match="not found"):
        World.named(tmp_path / "missing.json")


def test_thesis_preset_is_todays_twin():
    d = World.preset("thesis").draw(np.random.default_rng(0))
    assert d.robot_errors() == RobotErrorModel.thesis()
    base = RealtimeSettings()
    assert d.realtime_settings(base) is base  # the very same frame settings
    assert d.drop_rate == 0.1 and d.reported_plane_decimals is None
    assert not d.table_shift_pcs_mm.any() and not d.target_pick_offset_pcs_mm.any()
    ideal = World.preset("ideal").draw(np.random.default_rng(0))
    assert ideal.robot_errors(calibration_from=RobotErrorModel()) == RobotErrorModel()
    assert preset_and_world("thesis") == ("thesis", None)


def test_numbers_draw_nothing_ranges_draw_within_bounds_from_the_seed():
    rng = np.random.default_rng(1)
    state = rng.bit_generator.state
    World.preset("thesis").draw(rng)
    assert rng.bit_generator.state == state
    lab = World.preset("lab")
    a, b = lab.draw(np.random.default_rng(5)), lab.draw(np.random.default_rng(5))
    assert a.to_dict() == b.to_dict()
    assert a.to_dict() != lab.draw(np.random.default_rng(6)).to_dict()
    lo, hi = lab.imaging.snr
    assert lo <= a.world.imaging.snr <= hi
    assert isinstance(a.world.robot.j3_shortfall_steps, float)  # per procedure: drawn
    assert a.world.robot.j4_sag_steps == lab.robot.j4_sag_steps  # per move: kept as a range
    assert a.world.robot.deflection_mm_at_50mm == lab.robot.deflection_mm_at_50mm  # insertion
    assert a.world.imaging.latency_s == lab.imaging.latency_s  # per frame
    assert 0 <= np.linalg.norm(a.table_shift_pcs_mm) <= 1.0
    json.dumps(a.to_dict())  # the echo is JSON


def test_every_field_is_modelled_now_and_the_refusal_still_names_an_unmodelled_one():
    import dataclasses as dc

    from sunram_lab.studies.closed_loop import ProcedureSettings
    from sunram_lab.twin.lab import LabSettings
    from sunram_lab.world import spec

    assert all(meta["modelled"] for meta in FIELDS.values())
    w = World.from_json({"tissue": {"tip_response_in_tissue": 0.8}, "imaging": {"bubbles_per_frame": 2}})
    assert w.unmodelled() == []
    ProcedureSettings(world=w)
    LabSettings(world=w).the_world()
    for name in PRESET_NAMES:
        assert World.preset(name).require_modelled().unmodelled() == []
    # the mechanism stays for physics still to come: a field flagged unmodelled is refused
    f = next(f for f in dc.fields(spec.TissueWorld) if f.name == "tip_response_in_tissue")
    meta = dict(f.metadata, modelled=False)
    try:
        object.__setattr__(f, "metadata", meta)
        with pytest.raises(NotModelledError, match="tissue.tip_response_in_tissue = 0.8.*not modelled yet"):
            w.require_modelled()
    finally:
        object.__setattr__(f, "metadata", dict(meta, modelled=True))


def test_every_field_is_documented_and_the_readme_has_the_table():
    for key, meta in FIELDS.items():
        assert meta["doc"] and meta["unit"], key
        if meta["modelled"]:
            assert set(meta["presets"]) == {"lab", "harsh"}, key
    text = README.read_text()
    assert "## The twin's world" in text
    assert world_table() in text
