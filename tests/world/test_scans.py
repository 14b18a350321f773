"""Simulated calibration scans: determinism, geometry of the truth, poses, noise, DICOM."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.imaging.dicom import read_series
from sunram_lab.world import scans
from sunram_lab.world.scans import ScanRecipe, render_calibration_scan

CENTROID_TOL_MM = 0.1
POSE_ANGLE_TOL_DEG = 1e-9
GEOMETRY_TOL_MM = 1e-6

CLEAN = dict(snr=None, bias_strength=0.0, marker_unevenness="even")
#: coarse voxels for tests that check bookkeeping, not partial volume
COARSE = dict(voxel_mm=(3.0, 3.0, 3.0), supersample_mm=1.0)


def _marker_centroid_dcs(volume, centre_dcs, half_width_mm=6.5):
    """Intensity centroid (3,) DCS mm of a box around ``centre_dcs``."""
    c = centre_dcs / volume.spacing_mm
    w = half_width_mm / volume.spacing_mm
    lo = np.floor(c - w).astype(int)
    hi = np.ceil(c + w).astype(int) + 1
    block = volume.voxels[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]].astype(float)
    grids = np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi, strict=True)], indexing="ij")
    idx = np.stack(grids, axis=-1)
    return (block[..., None] * idx).sum(axis=(0, 1, 2)) / block.sum() * volume.spacing_mm


def _angle_deg(rot):
    return math.degrees(math.acos(np.clip((np.trace(rot) - 1) / 2, -1.0, 1.0)))


def test_same_seed_same_scan():
    a, ta = render_calibration_scan(ScanRecipe(seed=3, snr=20, **COARSE))
    b, tb = render_calibration_scan(ScanRecipe(seed=3, snr=20, **COARSE))
    np.testing.assert_array_equal(a.voxels, b.voxels)
    np.testing.assert_array_equal(ta.pcs_from_rbf, tb.pcs_from_rbf)
    c, _ = render_calibration_scan(ScanRecipe(seed=4, snr=20, **COARSE))
    assert c.shape != a.shape or not np.array_equal(c.voxels, a.voxels)


def test_snr_does_not_change_pose_or_geometry():
    _, ta = render_calibration_scan(ScanRecipe(seed=3, snr=8, **COARSE))
    _, tb = render_calibration_scan(ScanRecipe(seed=3, snr=80, **COARSE))
    np.testing.assert_array_equal(ta.pcs_from_rbf, tb.pcs_from_rbf)
    np.testing.assert_array_equal(ta.pcs_from_dcs, tb.pcs_from_dcs)


@pytest.mark.parametrize("orientation", ["axial", "oblique"])
def test_even_marker_centroid_matches_truth(orientation):
    vol, truth = render_calibration_scan(ScanRecipe(seed=11, orientation=orientation, **CLEAN))
    assert truth.markers_in_fov.all()
    for m in range(6):
        centroid = _marker_centroid_dcs(vol, truth.markers_dcs_mm[m])
        assert np.linalg.norm(centroid - truth.markers_dcs_mm[m]) < CENTROID_TOL_MM


def test_anisotropic_sagittal_centroid_matches_truth():
    recipe = ScanRecipe(seed=12, orientation="sagittal", voxel_mm=(3.0, 1.2, 1.2), **CLEAN)
    vol, truth = render_calibration_scan(recipe)
    np.testing.assert_allclose(vol.spacing_mm, (3.0, 1.2, 1.2))
    for m in range(6):
        centroid = _marker_centroid_dcs(vol, truth.markers_dcs_mm[m])
        assert np.linalg.norm(centroid - truth.markers_dcs_mm[m]) < CENTROID_TOL_MM


def test_truth_frames_are_consistent():
    vol, truth = render_calibration_scan(ScanRecipe(seed=7, orientation="oblique", **CLEAN))
    np.testing.assert_allclose(truth.pcs_from_dcs, vol.pcs_from_dcs)
    pcs = frames.apply(truth.pcs_from_rbf, truth.markers_rbf_mm)
    np.testing.assert_allclose(truth.markers_pcs_mm, pcs, atol=GEOMETRY_TOL_MM)
    np.testing.assert_allclose(
        frames.apply(vol.pcs_from_dcs, truth.markers_dcs_mm), pcs, atol=GEOMETRY_TOL_MM
    )
    np.testing.assert_allclose(
        frames.apply(truth.rbf_from_dcs, truth.markers_dcs_mm),
        truth.markers_rbf_mm,
        atol=GEOMETRY_TOL_MM,
    )
    # DCS is left-handed (columns n, c, r), the robot pose is a proper rotation
    assert np.linalg.det(vol.pcs_from_dcs[:3, :3]) == pytest.approx(-1.0)
    assert np.linalg.det(truth.pcs_from_rbf[:3, :3]) == pytest.approx(1.0)


@pytest.mark.parametrize("seed", range(20))
def test_random_pose_within_tilt_and_shift(seed):
    rng = np.random.default_rng(seed)
    tilt_max_deg, shift_max_mm = 15.0, 150.0
    pose = scans.random_pose(rng, tilt_max_deg, shift_max_mm)
    rot = pose[:3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    tilt = rot @ scans.NOMINAL_PCS_FROM_RBF_ROTATION.T
    assert _angle_deg(tilt) <= tilt_max_deg + POSE_ANGLE_TOL_DEG
    shift = frames.apply(pose, scans.SCENE_CENTRE_RBF_MM)
    assert np.linalg.norm(shift) <= shift_max_mm + GEOMETRY_TOL_MM


def test_zero_tilt_zero_shift_is_nominal():
    pose = scans.random_pose(np.random.default_rng(0), 0.0, 0.0)
    np.testing.assert_allclose(pose, scans.nominal_pcs_from_rbf(), atol=1e-12)


@pytest.mark.parametrize("snr", [8.0, 40.0])
def test_noise_level_matches_snr(snr):
    vol, truth = render_calibration_scan(ScanRecipe(seed=5, snr=snr, bias_strength=0.0))
    sigma = 1000.0 / snr
    assert truth.noise_sigma == pytest.approx(sigma)
    background = vol.voxels[:3].astype(float).ravel()  # margin: air only
    # Rayleigh: mean σ√(π/2), std σ√(2 − π/2)
    assert background.mean() == pytest.approx(sigma * math.sqrt(math.pi / 2), rel=0.03)
    assert background.std() == pytest.approx(sigma * math.sqrt(2 - math.pi / 2), rel=0.03)
    # inside the PVC phantom the signal is 1000 ± σ (Rician ~ Gaussian at high SNR)
    centre = frames.apply(
        frames.invert(vol.pcs_from_dcs), frames.apply(truth.pcs_from_rbf, [0, 120, 60])
    )
    k, i, j = np.round(centre / vol.spacing_mm).astype(int)
    patch = vol.voxels[k - 3 : k + 4, i - 3 : i + 4, j - 3 : j + 4].astype(float)
    assert patch.std() == pytest.approx(sigma, rel=0.15)


def test_bias_field_is_smooth_and_bounded():
    clean = ScanRecipe(seed=9, snr=None, bias_strength=0.0, **COARSE)
    biased = ScanRecipe(seed=9, snr=None, bias_strength=0.4, **COARSE)
    a, _ = render_calibration_scan(clean)
    b, _ = render_calibration_scan(biased)
    mask = a.voxels > 500
    ratio = b.voxels[mask] / a.voxels[mask]
    assert ratio.min() >= 0.6 - 1e-6 and ratio.max() <= 1.4 + 1e-6
    assert ratio.max() - ratio.min() > 0.2


def test_partial_marker_is_half_outside():
    vol, truth = render_calibration_scan(ScanRecipe(seed=2, partial_marker="blue", **CLEAN))
    m = truth.marker_names.index("blue")
    assert truth.marker_fraction_in_fov[m] == pytest.approx(0.5, abs=0.15)
    assert not truth.markers_in_fov[m]
    others = np.delete(truth.markers_in_fov, m)
    assert others.sum() >= 4


def test_hidden_marker_leaves_no_signal():
    vol, truth = render_calibration_scan(
        ScanRecipe(seed=2, hidden_markers=("red",), **CLEAN, **COARSE)
    )
    m = truth.marker_names.index("red")
    assert not truth.markers_present[m] and not truth.markers_in_fov[m]
    k, i, j = np.round(truth.markers_dcs_mm[m] / vol.spacing_mm).astype(int)
    assert vol.voxels[k, i, j] == 0.0


def test_thesis_scan_covers_the_field_of_view():
    # render time is measured in benchmarks/bench_imaging.py, not asserted here
    vol, _ = render_calibration_scan(ScanRecipe(seed=1))  # 1.5 mm, noise, bias
    assert vol.voxels.size > 1e6


def test_bad_recipe_fields_raise():
    with pytest.raises(ValueError, match="orientation"):
        ScanRecipe(orientation="diagonal")
    with pytest.raises(ValueError, match="voxel_mm"):
        ScanRecipe(voxel_mm=(1.5, 0, 1.5))
    with pytest.raises(ValueError, match="snr"):
        ScanRecipe(snr=0)
    with pytest.raises(ValueError, match="marker feature"):
        ScanRecipe(marker_features=(("red", "glowing"),))
    with pytest.raises(ValueError, match="unknown recipe fields"):
        ScanRecipe.from_dict({"seed": 1, "snr_db": 3})


def test_dicom_round_trip_keeps_geometry(tmp_path):
    recipe = ScanRecipe(
        name="rt", seed=6, orientation="oblique", voxel_mm=(3.0, 2.0, 2.5), supersample_mm=1.0
    )
    folder, truth = scans.write_scan(recipe, tmp_path / "rt")
    vol = read_series(folder / "dicom")
    ref, _ = render_calibration_scan(recipe)
    assert vol.shape == ref.shape
    np.testing.assert_allclose(vol.spacing_mm, ref.spacing_mm, atol=1e-4)
    np.testing.assert_allclose(vol.pcs_from_dcs, ref.pcs_from_dcs, atol=1e-4)
    quantum = float(ref.voxels.max()) / (2**16 - 1)  # uint16 with one rescale slope
    np.testing.assert_allclose(vol.voxels, ref.voxels, atol=quantum)
    assert (folder / "truth.json").exists()


def test_signal_centroid_truth():
    _, even = render_calibration_scan(ScanRecipe(seed=1, **CLEAN, **COARSE))
    np.testing.assert_allclose(even.markers_signal_centroid_rbf_mm, even.markers_rbf_mm, atol=1e-9)
    recipe = ScanRecipe(seed=1, snr=None, marker_features=(("red", "dark_cap"),), **COARSE)
    _, capped = render_calibration_scan(recipe)
    offset = capped.markers_signal_centroid_rbf_mm - capped.markers_rbf_mm
    assert np.linalg.norm(offset[capped.marker_names.index("red")]) > 0.3


def test_psf_blurs_but_keeps_the_centroid():
    recipe = ScanRecipe(seed=11, psf_sigma_mm=0.8, **CLEAN)
    vol, truth = render_calibration_scan(recipe)
    sharp, _ = render_calibration_scan(ScanRecipe(seed=11, **CLEAN))
    assert vol.voxels.max() < sharp.voxels.max()
    for m in range(6):
        centroid = _marker_centroid_dcs(vol, truth.markers_dcs_mm[m], half_width_mm=8.0)
        assert np.linalg.norm(centroid - truth.markers_dcs_mm[m]) < CENTROID_TOL_MM


def test_lesion_truth_points_at_the_lesion():
    vol, truth = render_calibration_scan(ScanRecipe(seed=8, orientation="oblique", **CLEAN))
    k, i, j = np.round(truth.lesions_dcs_mm / vol.spacing_mm).astype(int).T
    np.testing.assert_allclose(vol.voxels[k, i, j], 1000.0 * truth.scene.lesions.signals, rtol=1e-4)
    np.testing.assert_allclose(truth.lesions_rbf_mm[0], (33.47, 94.32, 23.93))


@pytest.mark.parametrize("level", ["even", "fig11", "strong"])
def test_unevenness_levels(level):
    sc = scans.scene_for_recipe(ScanRecipe(seed=1, marker_unevenness=level))
    n_even = sum(look.is_even for look in sc.markers.looks)
    assert n_even == (6 if level == "even" else 0)
    n_partial = sum(look.fill_fraction < 1 for look in sc.markers.looks)
    assert n_partial == (2 if level == "strong" else 0)


def test_a_markers_signal_centroid_is_kept_as_computed_and_depends_on_the_marker_alone():
    """``_signal_centroids_rbf`` keeps each marker's centroid (a marker overrides everything in
    its ball): a scene with other lesions gives the same values, and they are those computed
    with nothing kept."""
    from sunram_lab.world.scene import default_scene

    scene = default_scene()
    scans._CENTROIDS.clear()
    first = scans._signal_centroids_rbf(scene)
    assert len(scans._CENTROIDS) == len(scene.markers.centres_rbf_mm)
    moved = scene.replace(lesions=dataclasses.replace(
        scene.lesions, centres_rbf_mm=scene.lesions.centres_rbf_mm + 3.0))  # fmt: skip
    assert np.array_equal(scans._signal_centroids_rbf(moved), first)
    scans._CENTROIDS.clear()
    assert np.array_equal(scans._signal_centroids_rbf(moved), first)
