"""``sunram-lab simulate``: JSON that parses and does not depend on the workers."""

from __future__ import annotations

import json

from sunram_lab.cli import main


def _json(capsys, *args):
    assert main(["simulate", "--procedures", "2", "--seed", "10", "--json", *args]) == 0
    return json.loads(capsys.readouterr().out)


def test_simulate_json_same_for_one_and_two_workers(capsys):
    one = _json(capsys, "--workers", "1", "--loop", "open")
    two = _json(capsys, "--workers", "2", "--loop", "open")
    assert one == two
    assert [p["seed"] for p in one["procedures"]] == [10, 11]
    assert set(one["procedures"][0]) == {
        "seed",
        "final_tip_error_mm",
        "path_error_mm",
        "reinsertions",
        "seconds",
        "outcome",
        "verified",
        "measured_stages",
        "estimated_error_mm",
        "estimate_bound_mm",
        "reason",
        "lesion_moved_mm",
        "lesion_sightings",
        "lesion_displacement_mm",
        "drawn",
    }
    # the open loop measures nothing: it claims nothing
    assert {(p["outcome"], p["verified"], p["measured_stages"]) for p in one["procedures"]} == {
        ("unverified", False, 0)
    }
    assert one["procedures"][0]["estimate_bound_mm"] is None
    assert one["procedures"][0]["reason"] == "open loop: nothing was measured"
    assert one["world"]["name"] == "thesis"
    assert set(one["summary"]) == {
        "median_mm",
        "p95_mm",
        "max_mm",
        "verified_share",
        "success_share",
        "false_verified",
    }
    assert one["summary"]["success_share"] == one["summary"]["verified_share"] == 0.0


def test_simulate_closed_json_parses(capsys):
    out = _json(capsys, "--loop", "closed", "--workers", "2")
    assert len(out["procedures"]) == 2
    assert all(p["reinsertions"] >= 0 for p in out["procedures"])
    for p in out["procedures"]:  # every outcome in the JSON, a verified one with its bound
        assert p["outcome"] in ("at_target_verified", "unverified")
        assert p["verified"] == (p["outcome"] == "at_target_verified")
        assert p["measured_stages"] > 0
        if p["verified"]:
            assert p["estimate_bound_mm"] < 1.5


def test_simulate_rejects_zero_procedures(capsys):
    assert main(["simulate", "--procedures", "0"]) == 2
    assert "--procedures" in capsys.readouterr().err


def test_simulate_world_file_is_echoed_with_each_procedures_draws(capsys, tmp_path):
    from sunram_lab.world.spec import World

    path = tmp_path / "noisy.json"
    path.write_text(json.dumps({"imaging": {"snr": [6, 20]}, "robot": {"j4_sag_steps": [2, 4]}}))
    out = _json(capsys, "--loop", "open", "--world", str(path))
    assert World.from_json(out["world"]) == World.from_json(path)
    sags = [p["drawn"]["robot"]["j4_sag_steps"] for p in out["procedures"]]
    snrs = [p["drawn"]["imaging"]["snr"] for p in out["procedures"]]
    assert all(2 <= s <= 4 for s in sags) and sags[0] != sags[1]
    assert all(6 <= s <= 20 for s in snrs)
    # --preset is the alias of --world for the presets
    assert _json(capsys, "--loop", "open", "--preset", "thesis") == _json(
        capsys, "--loop", "open", "--world", "thesis"
    )


def test_simulate_runs_a_bent_world_and_refuses_a_bad_one_naming_the_field(capsys, tmp_path):
    path = tmp_path / "bent.json"
    path.write_text(json.dumps({"tissue": {"tip_response_in_tissue": 0.7}}))
    assert (
        main(["simulate", "--procedures", "1", "--loop", "open", "--world", str(path), "--json"])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["world"]["tissue"]["tip_response_in_tissue"] == 0.7
    path.write_text(json.dumps({"tissue": {"tip_response_in_tissue": 1.5}}))
    assert main(["simulate", "--procedures", "1", "--world", str(path)]) == 2
    assert "tissue.tip_response_in_tissue" in capsys.readouterr().err
    assert main(["simulate", "--procedures", "1", "--world", "nowhere.json"]) == 2
    assert "not found" in capsys.readouterr().err


def test_simulate_follows_the_lesion_when_asked(capsys):
    out = _json(capsys, "--procedures", "1", "--track-lesion", "--segmenter", "finder")
    p = out["procedures"][0]
    assert p["lesion_sightings"] > 0 and p["lesion_displacement_mm"] is not None


def test_simulate_calibrates_the_artefact_only_for_the_finder(capsys):
    assert main(["simulate", "--procedures", "1", "--segmenter", "classical",
                 "--calibrate-artefact"]) == 2  # fmt: skip
    assert "needs --segmenter finder" in capsys.readouterr().err
    out = _json(capsys, "--procedures", "1", "--segmenter", "finder", "--calibrate-artefact")
    assert out["procedures"][0]["outcome"] in ("at_target_verified", "unverified")


def test_simulate_runs_the_loop_as_evaluated_by_default_and_warns_otherwise(capsys):
    from sunram_lab.cli.simulate import UNCALIBRATED_WARNING

    assert main(["simulate", "--procedures", "1", "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["loop"] == {
        "loop": "closed", "segmenter": "finder", "artefact_calibration": True,
        "track_lesion": True,
    }  # fmt: skip
    assert UNCALIBRATED_WARNING not in captured.err
    for args, loop in (
        (["--segmenter", "classical"], {"segmenter": "classical", "artefact_calibration": False}),
        (["--no-calibrate-artefact"], {"segmenter": "finder", "artefact_calibration": False}),
    ):
        assert main(["simulate", "--procedures", "1", "--json", "--no-track-lesion", *args]) == 0
        captured = capsys.readouterr()
        assert json.loads(captured.out)["loop"] == {"loop": "closed", "track_lesion": False, **loop}
        assert UNCALIBRATED_WARNING in captured.err
    # the open loop segments nothing: no warning
    assert (
        main(["simulate", "--procedures", "1", "--loop", "open", "--segmenter", "classical"]) == 0
    )
    assert UNCALIBRATED_WARNING not in capsys.readouterr().err
