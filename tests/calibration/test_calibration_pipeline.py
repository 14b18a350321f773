"""Correspondence, the whole ``calibrate`` chain on synthetic scans, and the command."""

import argparse
import json
import re

import numpy as np
import pytest
from calib_synth import calibration_scene, random_pose, render

from sunram_lab import calibration, frames
from sunram_lab.calibration.correspondence import match_markers
from sunram_lab.cli import calibrate as command
from sunram_lab.errors import CalibrationError
from sunram_lab.robot.model import SUNRAM7

MARKERS = np.asarray(SUNRAM7.markers_rbf_mm)
NAMES = SUNRAM7.marker_names
CLEAN_MM = 0.1
NOISY_MM = 0.3
WORST_MM = 0.6
#: a fitted rbf_from_pcs against the truth: largest error over the field of view's corners and
#: rotation error (clean scans; noisy, cut or incomplete ones)
FOV_CLEAN_MM, ANGLE_CLEAN_DEG = 0.1, 0.05
FOV_NOISY_MM, ANGLE_NOISY_DEG = 0.3, 0.1


def moved_markers(rng, noise_mm=0.3):
    pose = frames.make_transform(random_pose(rng), rng.uniform(-100, 100, 3))
    return frames.apply(pose, MARKERS) + rng.normal(0, noise_mm, MARKERS.shape)


# -- correspondence ------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_correspondence_with_debris_and_shuffling(seed):
    rng = np.random.default_rng(seed)
    points = moved_markers(rng)
    debris = points.mean(0) + rng.uniform(-100, 100, (6, 3))
    cand = np.r_[points, debris]
    order = rng.permutation(len(cand))
    corr = match_markers(cand[order], MARKERS, NAMES)
    np.testing.assert_array_equal(order[corr.candidate_of_marker], np.arange(6))


def test_correspondence_with_one_missing_marker():
    rng = np.random.default_rng(1)
    points = moved_markers(rng)
    cand = np.r_[np.delete(points, 2, axis=0), points.mean(0) + [[40.0, 0, 0]]]
    corr = match_markers(cand, MARKERS, NAMES)
    assert corr.n_matched == 5 and corr.candidate_of_marker[2] == -1
    np.testing.assert_array_equal(corr.candidate_of_marker[[0, 1, 3, 4, 5]], [0, 1, 2, 3, 4])


def test_correspondence_refuses_a_mirror_image():
    rng = np.random.default_rng(2)
    mirrored = moved_markers(rng, 0.0) * [1.0, -1.0, 1.0]
    with pytest.raises(CalibrationError, match="mirrored"):
        match_markers(mirrored, MARKERS, NAMES)


def test_correspondence_names_what_was_found():
    rng = np.random.default_rng(3)
    with pytest.raises(CalibrationError, match=r"found 3 marker candidate\(s\).*red, green"):
        match_markers(moved_markers(rng)[:3], MARKERS, NAMES)


# -- the chain -----------------------------------------------------------------------------


def fov_corners_pcs_mm(vol, box_corners_mm):
    """(8, 3) PCS corners of the scan's field of view: the points a calibration must serve."""
    return frames.apply(vol.pcs_from_dcs, box_corners_mm([0, 0, 0], vol.extent_dcs_mm))


def located_errors(cal, truth):
    return np.linalg.norm(cal.markers_dcs_mm - truth["markers_dcs_mm"], axis=1)


@pytest.mark.parametrize("seed", range(3))
def test_clean_scan_calibrates_to_truth(seed, transform_error, box_corners_mm):
    rng = np.random.default_rng(seed)
    vol, truth = calibration_scene(rng, MARKERS)
    cal = calibration.calibrate(vol)
    err = located_errors(cal, truth)
    assert cal.found.all() and np.mean(err) < CLEAN_MM
    max_mm, angle_deg = transform_error(
        cal.rbf_from_pcs, truth["rbf_from_pcs"], fov_corners_pcs_mm(vol, box_corners_mm)
    )
    assert max_mm < FOV_CLEAN_MM and angle_deg < ANGLE_CLEAN_DEG
    np.testing.assert_allclose(cal.rbf_from_dcs, cal.rbf_from_pcs @ vol.pcs_from_dcs)
    assert cal.fre_mm < CLEAN_MM and cal.warnings == ()
    assert 0 < cal.expected_tre_at_phantom_mm < cal.fre_mm


def test_noisy_uneven_anisotropic_scan_with_debris():
    rng = np.random.default_rng(10)
    kinds = ["hollow", "cap", "bubble", "solid", "cap", "hollow"]
    vol, truth = calibration_scene(
        rng, MARKERS, spacing_mm=(2.0, 1.2, 1.2), kinds=kinds, noise=1 / 8, debris=3
    )
    cal = calibration.calibrate(vol)
    err = located_errors(cal, truth)
    assert cal.found.all()
    assert np.mean(err) < NOISY_MM and np.max(err) < WORST_MM


def test_marker_touching_phantom():
    rng = np.random.default_rng(4)
    vol, truth = calibration_scene(rng, MARKERS, noise=1 / 8, touch=1)
    err = located_errors(calibration.calibrate(vol), truth)
    assert np.max(err) < WORST_MM


def test_one_marker_missing(transform_error, box_corners_mm):
    rng = np.random.default_rng(5)
    vol, truth = calibration_scene(rng, MARKERS, drop=2, debris=2, noise=0.1)
    cal = calibration.calibrate(vol)
    assert cal.found.tolist() == [True, True, False, True, True, True]
    assert np.isnan(cal.markers_dcs_mm[2]).all()
    assert any("blue" in w for w in cal.warnings)
    max_mm, angle_deg = transform_error(
        cal.rbf_from_pcs, truth["rbf_from_pcs"], fov_corners_pcs_mm(vol, box_corners_mm)
    )
    assert max_mm < FOV_CLEAN_MM and angle_deg < ANGLE_CLEAN_DEG


@pytest.mark.parametrize("seed", range(3))
def test_marker_half_outside_the_field_of_view(seed, transform_error, box_corners_mm):
    rng = np.random.default_rng(20 + seed)
    vol, truth = calibration_scene(rng, MARKERS, half_out=seed, noise=1 / 8)
    cal = calibration.calibrate(vol)
    err = located_errors(cal, truth)
    assert cal.found.sum() >= 5
    assert np.nanmax(np.delete(err, seed)) < WORST_MM
    assert np.isnan(err[seed]) or err[seed] < 1.0
    max_mm, angle_deg = transform_error(
        cal.rbf_from_pcs, truth["rbf_from_pcs"], fov_corners_pcs_mm(vol, box_corners_mm)
    )
    assert max_mm < FOV_NOISY_MM and angle_deg < ANGLE_NOISY_DEG


def test_dim_marker_recovered_where_the_fit_predicts_it():
    rng = np.random.default_rng(6)
    intensities = np.array([1.0, 1.0, 0.3, 1.0, 1.0, 1.0])
    vol, truth = calibration_scene(rng, MARKERS, intensities=intensities, phantom=False)
    cal = calibration.calibrate(vol)
    assert cal.found.all() and any("where the fit put them" in w for w in cal.warnings)
    assert np.max(located_errors(cal, truth)) < WORST_MM


def test_dim_markers_recovered_by_lowering_the_threshold():
    rng = np.random.default_rng(7)
    intensities = np.array([1.0, 0.3, 0.3, 0.3, 1.0, 1.0])  # only three pass Otsu's level
    vol, truth = calibration_scene(rng, MARKERS, intensities=intensities, phantom=False)
    cal = calibration.calibrate(vol)
    assert cal.found.all() and cal.detection.threshold_factor < 1.0
    assert np.max(located_errors(cal, truth)) < WORST_MM


def test_three_markers_raise_naming_what_was_found():
    spacing = np.array([1.5, 1.5, 1.5])
    spheres = [
        (np.array([20.0, 20.0, 20.0]) + [0, 50.0 * i, 0], 5.0, 1.0, "solid", (0, 0, 1))
        for i in range(3)
    ]
    vol = render((28, 130, 28), spacing, spheres)
    with pytest.raises(CalibrationError, match="found 3 marker candidate"):
        calibration.calibrate(vol)


# -- the command ---------------------------------------------------------------------------


@pytest.fixture
def scan(monkeypatch):
    rng = np.random.default_rng(0)
    vol, truth = calibration_scene(rng, MARKERS)
    monkeypatch.setattr(command, "_load_volume", lambda path: vol)
    return vol, truth


def test_command_json(scan, capsys):
    from sunram_lab.cli import main

    assert main(["calibrate", "scan-folder", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [m["name"] for m in out["markers"]] == list(NAMES)
    assert set(out["markers"][0]) >= {"name", "dcs_mm", "pcs_mm", "rbf_mm", "residual_mm"}
    assert np.asarray(out["rbf_from_pcs"]).shape == (4, 4)
    np.testing.assert_allclose([m["rbf_mm"] for m in out["markers"]], MARKERS, atol=0.2)
    assert out["fre_mm"] < CLEAN_MM and out["expected_tre_mm"] > 0


def test_command_text(scan, capsys):
    from sunram_lab.cli import main

    assert main(["calibrate", "scan-folder"]) == 0
    text = capsys.readouterr().out
    assert "rbf_from_pcs" in text and "FRE" in text and "expected TRE" in text
    assert all(name in text for name in NAMES)


def test_command_reports_failure(monkeypatch, capsys):
    from sunram_lab.cli import main

    vol = render((20, 20, 20), (1.5, 1.5, 1.5), [])
    monkeypatch.setattr(command, "_load_volume", lambda path: vol)
    assert main(["calibrate", "empty"]) == 2
    assert "calibrate" in capsys.readouterr().err


# -- review fixes: symmetric subsets, a bad fit's status -----------------------------------

SYMMETRIC = [0, 2, 3, 5]  # red, blue, yellow, cyan: 180 deg about the axis x = 0, y = 95 mm


def test_the_symmetric_subset_is_symmetric():
    turned = MARKERS[SYMMETRIC] * [-1.0, -1.0, 1.0] + [0.0, 190.0, 0.0]
    np.testing.assert_allclose(turned, MARKERS[[3, 5, 0, 2]])


@pytest.mark.parametrize("seed", range(5))
def test_symmetric_four_markers_raise_an_ambiguity(seed):
    # the reviewer's case: green and purple missing, 0.5 mm noise, two debris candidates
    rng = np.random.default_rng(100 + seed)
    points = moved_markers(rng, 0.5)[SYMMETRIC]
    cand = np.r_[points, points.mean(0) + rng.normal(0, 60, (2, 3))]
    with pytest.raises(CalibrationError, match=r"red, blue, yellow, cyan found form a symmetric"):
        match_markers(cand[rng.permutation(len(cand))], MARKERS, NAMES)


def test_symmetric_four_markers_in_a_scan_raise_not_a_turned_calibration():
    rng = np.random.default_rng(0)
    intensities = np.array([1.0, 0.0, 1.0, 1.0, 0.0, 1.0])  # green and purple absent
    vol, _ = calibration_scene(rng, MARKERS, intensities=intensities, noise=0.05)
    with pytest.raises(CalibrationError, match="pairing is ambiguous.*more markers"):
        calibration.calibrate(vol)


@pytest.mark.parametrize("n_kept", [6, 5])
def test_every_five_and_six_marker_subset_is_paired_right(n_kept):
    import itertools

    rng = np.random.default_rng(n_kept)
    for keep in itertools.combinations(range(6), n_kept):
        for _ in range(5):
            points = moved_markers(rng, 0.5)[list(keep)]
            cand = np.r_[points, points.mean(0) + rng.normal(0, 60, (2, 3))]
            order = rng.permutation(len(cand))
            corr = match_markers(cand[order], MARKERS, NAMES)
            expected = np.full(6, -1)
            for i, c in enumerate(order):
                if c < n_kept:
                    expected[keep[c]] = i
            np.testing.assert_array_equal(corr.candidate_of_marker, expected)


def test_calibration_ok_follows_the_largest_residual():
    rng = np.random.default_rng(0)
    vol, _ = calibration_scene(rng, MARKERS)
    good = calibration.calibrate(vol)
    assert good.ok and good.problem == ""
    bad = calibration.calibrate(vol, max_residual_mm=1e-4)
    assert not bad.ok and "exceeds" in bad.problem
    assert bad.max_residual_found_mm == pytest.approx(good.max_residual_found_mm, abs=1e-9)


def test_command_exits_non_zero_on_a_bad_fit(scan, capsys):
    from sunram_lab.cli import main

    assert main(["calibrate", "scan-folder", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True
    argv = ["calibrate", "scan-folder", "--json", "--max-residual-mm", "0.0001"]
    assert main(argv) == 3
    captured = capsys.readouterr()
    assert json.loads(captured.out)["ok"] is False
    assert "bad fit" in captured.err and "exceeds" in captured.err
    assert main([*argv, "--accept-large-residual"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is False
    assert main(argv[:2] + argv[3:]) == 3  # text output too
    assert "NOT ok" in capsys.readouterr().out


# -- arguments refused at the edge, one message each ---------------------------------------


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--min-markers", "99"], r"argument --min-markers: expected 4 to 6 markers.*got 99$"),
        (["--min-markers", "3"], r"argument --min-markers: expected 4 to 6 markers.*got 3$"),
        (["--min-markers", "2.5"], r"argument --min-markers: expected a whole number.*'2\.5'$"),
        (["--max-residual-mm", "nan"], r"argument --max-residual-mm: .*greater than 0.*'nan'$"),
        (["--max-residual-mm", "-1"], r"argument --max-residual-mm: .*greater than 0.*'-1'$"),
        (["--max-residual-mm", "0"], r"argument --max-residual-mm: .*greater than 0.*'0'$"),
        (["--max-residual-mm", "inf"], r"argument --max-residual-mm: .*greater than 0.*'inf'$"),
    ],
)
def test_command_refuses_a_bad_limit_before_reading(argv, message, monkeypatch, capsys):
    from sunram_lab.cli import main

    def never(paths):
        raise AssertionError("the scan was read although an argument is refused")

    monkeypatch.setattr(command, "_load_volume", never)
    with pytest.raises(SystemExit) as exit_info:
        main(["calibrate", "scan-folder", *argv])
    assert exit_info.value.code == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert len(errors) == 1 and len(errors[0]) < 200
    assert re.search(message, errors[0]), errors[0]


@pytest.mark.parametrize(
    ("convert", "text", "message"),
    [
        (command.marker_count, "99", r"expected 4 to 6 markers"),
        (command.marker_count, "four", r"expected a whole number of markers from 4 to 6"),
        (command.residual_limit_mm, "nan", r"greater than 0 \(default 1\.5\), got 'nan'"),
        (command.residual_limit_mm, "-1", r"greater than 0 \(default 1\.5\), got '-1'"),
    ],
)
def test_argument_types_name_what_they_expected(convert, text, message):
    with pytest.raises(argparse.ArgumentTypeError, match=message):
        convert(text)


def test_calibrate_refuses_a_bad_limit_with_one_message():
    vol = render((20, 20, 20), (1.5, 1.5, 1.5), [])
    with pytest.raises(CalibrationError, match=r"^min_matched: expected 4 to 6 markers.*got 99$"):
        calibration.calibrate(vol, min_matched=99)
    with pytest.raises(CalibrationError, match=r"^max_residual_mm: expected a finite length"):
        calibration.calibrate(vol, max_residual_mm=float("nan"))
    with pytest.raises(CalibrationError, match=r"^max_residual_mm: .*got -1\.0$"):
        calibration.calibrate(vol, max_residual_mm=-1.0)


# -- the expected TRE, named for what it is ------------------------------------------------


def _rigid_tre_by_hand(fiducials, target, fle_mm):
    """FLE²/N (1 + ⅓ Σ_k d_k²/f_k²): d_k the target's, f_k the fiducials' RMS distance from
    principal axis k of the fiducials (their covariance's eigenvectors)."""
    centred = fiducials - fiducials.mean(axis=0)
    _, axes = np.linalg.eigh(centred.T @ centred)
    t = (target - fiducials.mean(axis=0)) @ axes
    q = centred @ axes
    total = 0.0
    for k in range(3):
        other = [m for m in range(3) if m != k]
        total += np.sum(t[other] ** 2) / np.mean(np.sum(q[:, other] ** 2, axis=1))
    return float(np.sqrt(fle_mm**2 / len(fiducials) * (1 + total / 3)))


def test_calibration_gives_both_expected_tres():
    rng = np.random.default_rng(0)
    vol, _ = calibration_scene(rng, MARKERS, noise=0.1)
    cal = calibration.calibrate(vol)
    target = frames.apply(cal.rbf_from_pcs, cal.phantom_centre_pcs_mm)
    rigid = _rigid_tre_by_hand(cal.registration.points_rbf_mm, target, cal.registration.fle_mm)
    assert cal.expected_tre_rigid_at_phantom_mm == pytest.approx(rigid, rel=1e-9)
    # the scale is one parameter more: the similarity's expected TRE is never smaller
    assert cal.expected_tre_at_phantom_mm >= cal.expected_tre_rigid_at_phantom_mm


def test_command_labels_each_expected_tre(scan, capsys):
    from sunram_lab.cli import main

    assert main(["calibrate", "scan-folder", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert "similarity" in out["expected_tre_method"]
    assert "Fitzpatrick" not in out["expected_tre_method"]
    assert out["expected_tre_rigid_method"].startswith("Fitzpatrick, West & Maurer 1998, rigid")
    assert 0 < out["expected_tre_rigid_mm"] <= out["expected_tre_mm"]
    assert main(["calibrate", "scan-folder"]) == 0
    lines = capsys.readouterr().out.splitlines()
    (similarity,) = [line for line in lines if line.startswith("expected TRE")]
    (rigid,) = [line for line in lines if "rigid-fit reference" in line]
    assert "similarity fit (scale included)" in similarity and "Fitzpatrick" not in similarity
    assert f"{out['expected_tre_rigid_mm']:.3f} mm (Fitzpatrick, West & Maurer 1998" in rigid
