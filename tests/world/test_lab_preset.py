"""The lab preset's terms one by one: as-built offsets, air up, distortion, shift, picks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.world.calibration_lab import (
    LAB_PRESET,
    ManualPickModel,
    clean_recipe,
    lab_recipe,
    manual_pick,
)
from sunram_lab.world.scans import (
    DISTORTION_SHAPE,
    SCANNER_UP_PCS,
    ScanRecipe,
    distortion_pcs_mm,
    holder_draws,
    marker_air_fractions,
    random_pose,
    render_calibration_scan,
    scene_for_recipe,
)
from sunram_lab.world.scene import default_scene

NOMINAL = default_scene().markers.centres_rbf_mm


def test_asbuilt_offsets_are_fixed_per_holder():
    a = scene_for_recipe(lab_recipe(ScanRecipe(seed=1)))
    b = scene_for_recipe(lab_recipe(ScanRecipe(seed=2)))
    other = scene_for_recipe(lab_recipe(ScanRecipe(seed=1), LAB_PRESET.with_(holder_seed=7)))
    np.testing.assert_array_equal(a.markers.centres_rbf_mm, b.markers.centres_rbf_mm)
    assert np.abs(a.markers.centres_rbf_mm - other.markers.centres_rbf_mm).max() > 0.1
    z, _ = holder_draws(LAB_PRESET.holder_seed)
    np.testing.assert_allclose(
        a.markers.centres_rbf_mm - NOMINAL, LAB_PRESET.asbuilt_sd_mm * z, atol=1e-12
    )


def test_clean_recipe_has_no_lab_term():
    scene = scene_for_recipe(clean_recipe(lab_recipe(ScanRecipe(seed=1))))
    np.testing.assert_array_equal(scene.markers.centres_rbf_mm, NOMINAL)
    assert all(look.fill_fraction == 1.0 for look in scene.markers.looks)


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_air_rises_to_the_top_in_the_scanner_frame(seed):
    recipe = lab_recipe(ScanRecipe(seed=seed, tilt_max_deg=60.0))
    pose = random_pose(np.random.default_rng(0), 60.0, 0.0)
    scene = scene_for_recipe(recipe, pcs_from_rbf=pose)
    air = marker_air_fractions(recipe)
    for look, a in zip(scene.markers.looks, air, strict=True):
        assert look.fill_fraction == pytest.approx(1.0 - a)
        up_pcs = pose[:3, :3] @ np.asarray(look.fill_up_rbf)
        np.testing.assert_allclose(up_pcs, SCANNER_UP_PCS, atol=1e-12)


def test_air_fractions_spread_around_their_mean():
    recipe = lab_recipe(ScanRecipe())
    air = marker_air_fractions(recipe)
    spread = LAB_PRESET.air_fraction_mean * LAB_PRESET.air_fraction_spread_ratio
    assert np.all(np.abs(air - LAB_PRESET.air_fraction_mean) <= spread + 1e-12)
    assert air.std() > 0.01


def test_distortion_grows_with_the_cube_of_the_distance():
    assert np.allclose(distortion_pcs_mm([0.0, 0.0, 0.0], 0.5), 0.0)
    d150 = distortion_pcs_mm([150.0, 0.0, 0.0], 0.5)
    np.testing.assert_allclose(d150, [0.5, 0.0, 0.0])
    d300 = distortion_pcs_mm([300.0, 0.0, 0.0], 0.5)
    assert np.linalg.norm(d300) == pytest.approx(8 * 0.5)
    dz = distortion_pcs_mm([0.0, 0.0, 150.0], 0.5)
    np.testing.assert_allclose(dz, [0.0, 0.0, 0.5 * DISTORTION_SHAPE[2]])


def test_distorted_scan_shows_the_markers_where_the_truth_says():
    recipe = ScanRecipe(seed=11, snr=None, distortion_mm_at_150mm=2.0, shift_max_mm=120.0)
    volume, truth = render_calibration_scan(recipe)
    moved = truth.markers_seen_pcs_mm - truth.markers_pcs_mm
    np.testing.assert_allclose(moved, distortion_pcs_mm(truth.markers_pcs_mm, 2.0))
    assert np.linalg.norm(moved, axis=1).max() > 0.3  # the test is not vacuous
    from sunram_lab.calibration import calibrate

    cal = calibrate(volume)
    seen_dcs = frames.apply(frames.invert(truth.pcs_from_dcs), truth.markers_seen_pcs_mm)
    err_seen = np.linalg.norm(cal.markers_dcs_mm - seen_dcs, axis=1)
    err_true = np.linalg.norm(cal.markers_dcs_mm - truth.markers_dcs_mm, axis=1)
    assert err_seen.max() < 0.15 < err_true.max()


def test_chemical_shift_moves_the_markers_along_the_readout_only():
    base = ScanRecipe(seed=12, snr=None)
    shifted = dataclasses.replace(base, chemical_shift_px=1.5)
    _, t0 = render_calibration_scan(base)
    volume, t1 = render_calibration_scan(shifted)
    row_dir = t1.pcs_from_dcs[:3, 2] / np.linalg.norm(t1.pcs_from_dcs[:3, 2])
    expected = 1.5 * volume.spacing_mm[2] * row_dir
    np.testing.assert_allclose(
        t1.markers_seen_pcs_mm - t1.markers_pcs_mm, np.tile(expected, (6, 1))
    )
    np.testing.assert_allclose(t1.lesions_seen_pcs_mm, t1.lesions_pcs_mm)
    np.testing.assert_allclose(t0.markers_seen_pcs_mm, t0.markers_pcs_mm)


def test_manual_pick_is_on_the_voxel_grid_and_near_an_even_marker():
    recipe = ScanRecipe(seed=13, snr=40, marker_unevenness="even")
    volume, truth = render_calibration_scan(recipe)
    rng = np.random.default_rng(0)
    for offset in [(0, 0, 0), (1, 1, 1)]:
        model = ManualPickModel(click_sd_vox=0.0, index_offset_vox=offset)
        for centre in truth.markers_dcs_mm:
            pick = manual_pick(volume, centre + 1.0, model, rng)
            idx = pick / volume.spacing_mm - np.asarray(offset)
            np.testing.assert_allclose(idx, np.round(idx), atol=1e-9)
            # the blob's centre at voxel precision: within a voxel per axis of the truth
            assert np.all(np.abs(idx * volume.spacing_mm - centre) <= volume.spacing_mm)


def test_manual_pick_follows_the_visible_fluid():
    """A half-empty marker: the pick sits below the sphere's centre, on the fluid's side."""
    recipe = ScanRecipe(seed=14, snr=None, marker_unevenness="even", air_fraction_mean=0.5)
    volume, truth = render_calibration_scan(recipe)
    up_dcs = frames.invert(truth.pcs_from_dcs)[:3, :3] @ SCANNER_UP_PCS
    model = ManualPickModel(click_sd_vox=0.0)
    rng = np.random.default_rng(0)
    heights = [(manual_pick(volume, c, model, rng) - c) @ up_dcs for c in truth.markers_dcs_mm]
    assert np.mean(heights) < -1.0  # the fluid's centroid of a half sphere: 3R/8 = 1.9 mm down
