"""Recipe sets of sunram_lab/data/recipes and the ``sunram-lab datasets`` command."""

from __future__ import annotations

import json

import pytest

from sunram_lab import cli
from sunram_lab.world import datasets
from sunram_lab.world.scans import ScanRecipe


@pytest.mark.parametrize(
    ("name", "count"), [("table_iv_trials", 15), ("calibration_32", 32), ("stress", 22)]
)
def test_recipe_sets_load_with_their_counts(name, count):
    recipes = datasets.load_recipes(name)
    assert len(recipes) == count
    assert all(isinstance(r, ScanRecipe) for r in recipes)
    assert len({r.seed for r in recipes}) == count


def test_thesis_sets_are_1p5_mm_isotropic():
    for name in ("table_iv_trials", "calibration_32"):
        assert {r.voxel_mm for r in datasets.load_recipes(name)} == {(1.5, 1.5, 1.5)}


def test_calibration_32_mix_matches_the_thesis():
    recipes = datasets.load_recipes("calibration_32")
    dim = [r for r in recipes if r.marker_contrast < 1.0]
    debris = [r for r in recipes if r.debris_count > 0]
    assert len(dim) == 5  # Otsu failed in 5 of 32 (III-2)
    assert len(debris) == 2  # more than six markers in 2 cases (III-2)
    assert not set(dim) & set(debris)


def test_stress_set_covers_the_asked_cases():
    recipes = {r.name: r for r in datasets.load_recipes("stress")}
    assert recipes["snr8"].snr == 8
    assert recipes["marker_half_outside"].partial_marker == "blue"
    assert recipes["phantom_touches_marker"].breast_touches_marker == "purple"
    features = {f for r in recipes.values() for _, f in r.marker_features}
    assert {"hollow_shell", "dark_cap", "bubble", "partial_fill"} <= features
    assert {r.orientation for r in recipes.values()} == {"axial", "oblique", "sagittal", "coronal"}


def test_unknown_set_and_bad_scan_raise(tmp_path):
    with pytest.raises(FileNotFoundError, match="known sets"):
        datasets.load_recipes("no_such_set")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"scans": [{"name": "a", "seed": 1, "snr_db": 3}]}))
    with pytest.raises(ValueError, match="scan #0.*unknown recipe fields"):
        datasets.load_recipes(str(bad))
    dup = tmp_path / "dup.json"
    dup.write_text(json.dumps({"scans": [{"name": "a", "seed": 1}, {"name": "a", "seed": 2}]}))
    with pytest.raises(ValueError, match="duplicate"):
        datasets.load_recipes(str(dup))


def test_cli_list(capsys):
    assert cli.main(["datasets", "list"]) == 0
    out = capsys.readouterr().out
    assert "table_iv_trials: 15 scans" in out and "calibration_32: 32 scans" in out


def test_cli_build_one_scan_then_skip(tmp_path, capsys):
    argv = ["datasets", "build", "--out", str(tmp_path), "--set", "stress", "--scan", "snr8"]
    assert cli.main(argv) == 0
    folder = tmp_path / "stress" / "snr8"
    truth = json.loads((folder / "truth.json").read_text())
    assert len(truth["markers_dcs_mm"]) == 6
    assert len(list((folder / "dicom").glob("*.dcm"))) > 50
    assert cli.main(argv) == 0
    assert "up to date" in capsys.readouterr().out
