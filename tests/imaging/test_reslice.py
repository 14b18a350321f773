"""reslice: Access-i plane convention, exactness on voxel planes and linear fields, geometry."""

from __future__ import annotations

import numpy as np
import pytest
from imaging_synth import make_volume, oblique_rotation
from scipy import ndimage
from scipy.spatial.transform import Rotation

from sunram_lab import frames
from sunram_lab.imaging import Plane, reslice

GRID_TOL_MM = 1e-9


def _random_frame(rng):
    rot = Rotation.random(random_state=np.random.RandomState(int(rng.integers(2**31)))).as_matrix()
    return rot[:, 0], rot[:, 1], rot[:, 2]


def test_plane_convention_normal_read_phase():
    p = Plane.from_normal_read(
        [0, 0, 0], normal=[0, 0, 1], read=[1, 0, 0], fov_mm=(100, 200), matrix=(50, 100)
    )
    np.testing.assert_allclose(p.phase, [0, 1, 0])  # phase = normal × read
    np.testing.assert_allclose(p.normal, np.cross(p.read, p.phase))  # normal = read × phase
    np.testing.assert_allclose(p.pixel_spacing_mm, [2.0, 2.0])
    np.testing.assert_allclose(p.image_orientation_patient, [1, 0, 0, 0, 1, 0])
    # slice position = the FOV centre: pixel (0, 0) is half a FOV minus half a pixel away
    np.testing.assert_allclose(p.image_position_patient, [-99.0, -49.0, 0.0])
    assert np.linalg.det(p.pcs_from_ics[:3, :3]) == pytest.approx(1.0)


def test_centre_is_between_middle_pixels(rng):
    r, ph, _ = _random_frame(rng)
    p = Plane([1.0, 2.0, 3.0], r, ph, fov_mm=(64, 96), matrix=(32, 48))
    corners = frames.apply(p.pcs_from_pixel_matrix, [[0, 0, 0], [31, 47, 0]])
    np.testing.assert_allclose(corners.mean(axis=0), p.centre_pcs_mm, atol=GRID_TOL_MM)


def test_voxel_plane_reproduces_slice(oblique_volume):
    """A plane through slice k's voxel centres, read = r and phase = c, returns voxels[k]."""
    v = oblique_volume
    k = 3
    lin = v.pcs_from_dcs[:3, :3]
    rows, cols = v.shape[1:]
    centre = v.pcs_from_index([k, (rows - 1) / 2, (cols - 1) / 2])
    plane = Plane(
        centre,
        read=lin[:, 2],
        phase=lin[:, 1],
        fov_mm=(rows * v.spacing_mm[1], cols * v.spacing_mm[2]),
        matrix=(rows, cols),
    )
    out = reslice(v, plane)
    np.testing.assert_allclose(out.image, v.voxels[k], atol=1e-4)
    rr, cc = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    pcs = out.pcs_from_pixel(np.stack([rr, cc], -1))
    np.testing.assert_allclose(
        pcs, v.pcs_from_index(np.stack([np.full_like(rr, k), rr, cc], -1)), atol=GRID_TOL_MM
    )


def _linear_volume(shape, spacing, rotation, a, b):
    base = make_volume(np.zeros(shape), spacing, rotation)
    idx = np.stack(np.meshgrid(*map(np.arange, shape), indexing="ij"), -1)
    return make_volume(base.pcs_from_index(idx) @ a + b, spacing, rotation), base


def test_linear_field_is_sampled_exactly_on_oblique_plane(rng):
    """Trilinear interpolation is exact for a linear field: image = f(pcs of each pixel)."""
    a, b = np.array([0.3, -0.7, 1.1]), 5.0
    vol, _ = _linear_volume((20, 24, 22), (2.5, 0.8, 1.1), oblique_rotation(), a, b)
    r, ph, _ = _random_frame(rng)
    plane = Plane(vol.centre_pcs_mm, r, ph, fov_mm=(8, 10), matrix=(16, 20))
    out = reslice(vol, plane, fill_value=-1.0)
    rr, cc = np.meshgrid(np.arange(16), np.arange(20), indexing="ij")
    expected = out.pcs_from_pixel(np.stack([rr, cc], -1)) @ a + b
    np.testing.assert_allclose(out.image, expected, atol=1e-3)


def test_slab_average_of_linear_field_equals_centre_plane(rng):
    a, b = np.array([0.3, -0.7, 1.1]), 5.0
    vol, _ = _linear_volume((20, 24, 22), (2.5, 0.8, 1.1), oblique_rotation(), a, b)
    r, ph, _ = _random_frame(rng)
    thin = Plane(vol.centre_pcs_mm, r, ph, fov_mm=(6, 6), matrix=(6, 6))
    thick = Plane(vol.centre_pcs_mm, r, ph, fov_mm=(6, 6), matrix=(6, 6), thickness_mm=3.0)
    np.testing.assert_allclose(reslice(vol, thick).image, reslice(vol, thin).image, atol=1e-3)


def test_outside_is_fill_value(oblique_volume):
    far = oblique_volume.centre_pcs_mm + 1000.0
    plane = Plane.from_normal_read(far, [0, 0, 1], [1, 0, 0], fov_mm=(10, 10), matrix=(4, 4))
    assert np.all(reslice(oblique_volume, plane, fill_value=-7.0).image == -7.0)


def test_pixel_from_pcs_round_trip(rng):
    r, ph, n = _random_frame(rng)
    plane = Plane([10.0, -5.0, 3.0], r, ph, fov_mm=(50, 80), matrix=(25, 64))
    out = reslice(make_volume(np.zeros((2, 2, 2)), (1, 1, 1)), plane)
    rc = rng.uniform(0, 20, (30, 2))
    pts = out.pcs_from_pixel(rc) + 2.5 * n
    rc_back, offset = out.pixel_from_pcs(pts)
    np.testing.assert_allclose(rc_back, rc, atol=1e-9)
    np.testing.assert_allclose(offset, 2.5, atol=1e-9)


def test_reslice_256_of_an_oblique_volume(rng):
    # its speed is measured in benchmarks/bench_imaging.py, not asserted here
    vol = make_volume(rng.normal(size=(64, 128, 128)), (1.5, 1.5, 1.5), oblique_rotation())
    r, ph, _ = _random_frame(rng)
    plane = Plane(vol.centre_pcs_mm, r, ph, fov_mm=(200, 200), matrix=(256, 256))
    out = reslice(vol, plane)
    assert out.image.shape == (256, 256)
    # each pixel inside the volume is the trilinear sample at its own PCS position
    rc = np.stack(np.meshgrid(np.arange(0, 256, 17), np.arange(0, 256, 17), indexing="ij"), -1)
    index = vol.index_from_dcs(frames.apply(vol.dcs_from_pcs, out.pcs_from_pixel(rc)))
    inside = np.all((index >= 0) & (index <= np.array(vol.shape) - 1), axis=-1)
    assert inside.sum() > 100
    expected = ndimage.map_coordinates(vol.voxels, np.moveaxis(index[inside], -1, 0), order=1)
    np.testing.assert_allclose(out.image[rc[inside][:, 0], rc[inside][:, 1]], expected, atol=1e-5)


def test_rejects_non_orthogonal_read_phase():
    with pytest.raises(ValueError, match="read and phase must be orthogonal"):
        Plane([0, 0, 0], [1, 0, 0], [1, 1, 0], fov_mm=(10, 10), matrix=(4, 4))


def test_rejects_zero_direction():
    with pytest.raises(ValueError, match="read: expected a non-zero direction"):
        Plane([0, 0, 0], [0, 0, 0], [0, 1, 0], fov_mm=(10, 10), matrix=(4, 4))


def test_rejects_bad_fov():
    with pytest.raises(ValueError, match="fov_mm: expected 2 positive"):
        Plane([0, 0, 0], [1, 0, 0], [0, 1, 0], fov_mm=(10, -1), matrix=(4, 4))


def test_rejects_bad_matrix():
    with pytest.raises(ValueError, match="matrix: expected 2 positive integers"):
        Plane([0, 0, 0], [1, 0, 0], [0, 1, 0], fov_mm=(10, 10), matrix=(4.5, 4))


def test_rejects_negative_thickness():
    with pytest.raises(ValueError, match="thickness_mm"):
        Plane([0, 0, 0], [1, 0, 0], [0, 1, 0], fov_mm=(10, 10), matrix=(4, 4), thickness_mm=-1)


def test_rejects_read_parallel_to_normal():
    with pytest.raises(ValueError, match="parallel"):
        Plane.from_normal_read([0, 0, 0], [0, 0, 1], [0, 0, 2], fov_mm=(10, 10), matrix=(4, 4))


def test_rejects_non_plane(oblique_volume):
    with pytest.raises(TypeError, match="plane: expected a Plane"):
        reslice(oblique_volume, {"centre": (0, 0, 0)})


def test_half_voxel_border_convention_agrees_with_mpr():
    """One convention (Volume.contains_index): a voxel covers its centre ± half a voxel. reslice
    samples (nearest edge value) in the half-voxel border beyond the outer centres and fills
    beyond it; mpr accepts clicks in exactly the same box."""
    from sunram_lab.imaging import dcs_from_pixel

    shape = (4, 5, 6)
    vol = make_volume(np.arange(np.prod(shape), dtype=float).reshape(shape), (2.0, 1.0, 1.0))
    k, i = 1, 2
    j = -1.0 + 0.2 * np.arange(36)  # -1.0 ... 6.0 in steps of 0.2 voxel (never exactly ±0.5)
    centre = vol.pcs_from_index([k, i, (j[0] + j[-1]) / 2])
    plane = Plane(centre, [1, 0, 0], [0, 1, 0], fov_mm=(1.0, 36 * 0.2), matrix=(1, 36))
    np.testing.assert_allclose(
        plane.pcs_from_pixel_matrix[:3, 3], vol.pcs_from_index([k, i, j[0]]), atol=1e-9
    )
    image = reslice(vol, plane, fill_value=-1.0).image[0]
    inside = (j >= -0.5) & (j <= shape[2] - 0.5)
    line = vol.voxels[k, i]
    expected = np.where(inside, np.interp(np.clip(j, 0, shape[2] - 1), np.arange(6), line), -1.0)
    np.testing.assert_allclose(image, expected, atol=1e-5)
    assert image[3] == line[0] and image[-4] == line[-1]  # j = -0.4 and 5.4: edge values
    for jj, ok in zip(j, inside, strict=True):
        if ok:
            dcs_from_pixel(vol, "yz", k, [jj, i])
        else:
            with pytest.raises(ValueError, match="outside the volume"):
                dcs_from_pixel(vol, "yz", k, [jj, i])
    assert vol.contains_index([[-0.5, 0, 0], [3.5, 4.5, 5.5]]).all()
    assert not vol.contains_index([[-0.51, 0, 0], [0, 0, 5.51]]).any()
