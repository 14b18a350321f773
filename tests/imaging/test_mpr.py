"""MPR: eq. 17-19 generalised to any spacing, pixel <-> DCS <-> PCS, the three linked views."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from imaging_synth import make_volume, oblique_rotation

from sunram_lab import frames
from sunram_lab.imaging import (
    PLANES,
    anatomical_name,
    dcs_from_pixel,
    dcs_from_pixel_matrix,
    mpr_slices,
    pcs_from_pixel,
    pixel_from_dcs,
)

BETA_MM = 1.5  # the thesis's isotropic voxel size


@pytest.fixture
def iso_volume(rng):
    return make_volume(rng.normal(size=(10, 12, 14)), (BETA_MM,) * 3)


@pytest.mark.parametrize(
    ("plane", "expected"),
    [
        # eq. 17: yz-plane, x_px -> z_DCS, y_px -> y_DCS, slice x_s -> x_DCS
        ("yz", lambda x, y, s: BETA_MM * np.array([s, y, x])),
        # eq. 18: xz-plane, x_px -> z_DCS, y_px -> x_DCS, slice y_s -> y_DCS
        ("xz", lambda x, y, s: BETA_MM * np.array([y, s, x])),
        # eq. 19: xy-plane, x_px -> y_DCS, y_px -> x_DCS, slice z_s -> z_DCS
        ("xy", lambda x, y, s: BETA_MM * np.array([y, x, s])),
    ],
)
def test_thesis_equations_17_to_19(iso_volume, plane, expected):
    x_px, y_px, s = 3.0, 5.0, 7.0
    got = dcs_from_pixel(iso_volume, plane, s, [x_px, y_px])
    np.testing.assert_allclose(got, expected(x_px, y_px, s), atol=1e-12)
    m = dcs_from_pixel_matrix(iso_volume, plane)
    np.testing.assert_allclose(frames.apply(m, [x_px, y_px, s]), got, atol=1e-12)


@pytest.mark.parametrize("plane", PLANES)
def test_pixel_indexes_view_image(oblique_volume, plane, rng):
    """Pixel (x_px, y_px) is image[y_px, x_px], and that is the voxel at dcs_from_pixel."""
    views = mpr_slices(oblique_volume, index=(3, 4, 5))
    view = views[plane]
    rows, cols = view.image.shape
    for _ in range(10):
        x, y = int(rng.integers(cols)), int(rng.integers(rows))
        idx = np.rint(
            oblique_volume.index_from_dcs(
                dcs_from_pixel(oblique_volume, plane, view.slice_index, [x, y])
            )
        ).astype(int)
        assert view.image[y, x] == oblique_volume.voxels[tuple(idx)]


@pytest.mark.parametrize("plane", PLANES)
def test_round_trip_pixel_dcs_pixel(oblique_volume, plane, rng):
    shape = np.array(oblique_volume.shape)
    n = 50
    pix = rng.uniform(0, 1, (n, 2))
    s = rng.uniform(0, 1, n)
    fixed = {"yz": 0, "xz": 1, "xy": 2}[plane]
    axes = {"yz": (2, 1), "xz": (2, 0), "xy": (1, 0)}[plane]  # (x_px axis, y_px axis)
    pix = pix * (shape[list(axes)] - 1)
    s = s * (shape[fixed] - 1)
    dcs = dcs_from_pixel(oblique_volume, plane, s, pix)
    s_back, pix_back = pixel_from_dcs(oblique_volume, plane, dcs)
    np.testing.assert_allclose(pix_back, pix, atol=1e-9)
    np.testing.assert_allclose(s_back, s, atol=1e-9)


@given(
    plane=st.sampled_from(PLANES),
    point=st.tuples(*[st.floats(0, 1) for _ in range(3)]),
    spacing=st.tuples(*[st.floats(0.3, 4.0) for _ in range(3)]),
)
def test_round_trip_dcs_pixel_dcs_any_spacing(plane, point, spacing):
    vol = make_volume(np.zeros((4, 5, 6)), spacing, oblique_rotation())
    dcs = np.array(point) * vol.extent_dcs_mm
    s, pix = pixel_from_dcs(vol, plane, dcs)
    np.testing.assert_allclose(dcs_from_pixel(vol, plane, s, pix), dcs, atol=1e-9)


@pytest.mark.parametrize("plane", PLANES)
def test_pcs_from_pixel_matches_voxel_positions(oblique_volume, plane):
    views = mpr_slices(oblique_volume, index=(2, 3, 4))
    view = views[plane]
    rows, cols = view.image.shape
    yy, xx = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    pix = np.stack([xx, yy], axis=-1)
    pcs = pcs_from_pixel(oblique_volume, plane, view.slice_index, pix)
    idx = np.zeros((rows, cols, 3))
    fixed, row_axis, col_axis = {"yz": (0, 1, 2), "xz": (1, 0, 2), "xy": (2, 0, 1)}[plane]
    idx[..., fixed] = view.slice_index
    idx[..., row_axis] = yy
    idx[..., col_axis] = xx
    np.testing.assert_allclose(pcs, oblique_volume.pcs_from_index(idx), atol=1e-9)


def test_views_link_through_one_voxel(oblique_volume):
    v = oblique_volume
    views = mpr_slices(v, point_dcs=v.dcs_from_index([2.2, 6.9, 3.4]))
    assert views.index == (2, 7, 3)
    np.testing.assert_array_equal(views["yz"].image, v.voxels[2])
    np.testing.assert_array_equal(views["xz"].image, v.voxels[:, 7, :])
    np.testing.assert_array_equal(views["xy"].image, v.voxels[:, :, 3])
    for plane in PLANES:
        view = views[plane]
        x, y = np.rint(view.pixel_from_mm(view.crosshair_mm)).astype(int)
        assert view.image[y, x] == v.voxels[2, 7, 3]
        np.testing.assert_allclose(
            frames.apply(view.dcs_from_pixel, [x, y, view.slice_index]), views.point_dcs
        )


def test_extent_for_anisotropic_pixels(oblique_volume):
    view = mpr_slices(oblique_volume)["xz"]  # rows: k (2.5 mm), columns: j (1.1 mm)
    left, right, bottom, top = view.extent_mm
    assert (right - left) == pytest.approx(11 * 1.1)
    assert (bottom - top) == pytest.approx(6 * 2.5)
    assert view.axis_labels == ("z_DCS (mm)", "x_DCS (mm)")


def test_imshow_places_pixel_centres_in_mm(oblique_volume):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    view = mpr_slices(oblique_volume)["xy"]
    fig, ax = plt.subplots()
    try:
        im = ax.imshow(view.image, **view.imshow_kwargs())
        x_mm, y_mm = 3 * view.pixel_spacing_mm[0], 4 * view.pixel_spacing_mm[1]
        # the data -> array index map matplotlib uses for the image
        left, right, bottom, top = im.get_extent()
        col = (x_mm - left) / (right - left) * view.image.shape[1]
        row = (y_mm - top) / (bottom - top) * view.image.shape[0]
        assert (int(row), int(col)) == (4, 3)
        assert ax.get_aspect() == 1.0
    finally:
        plt.close(fig)


def test_anatomical_names_of_axial_volume(rng):
    vol = make_volume(np.zeros((3, 4, 5)), (1, 1, 1))
    assert [anatomical_name(vol, p) for p in PLANES] == ["axial", "coronal", "sagittal"]


def test_rejects_unknown_plane(oblique_volume):
    with pytest.raises(ValueError, match=r"plane: expected one of \('yz', 'xz', 'xy'\)"):
        dcs_from_pixel(oblique_volume, "ab", 0, [0, 0])


def test_rejects_pixel_outside(oblique_volume):
    with pytest.raises(ValueError, match="outside the volume of shape"):
        dcs_from_pixel(oblique_volume, "yz", 0, [20, 0])


def test_rejects_bad_pixel_shape(oblique_volume):
    with pytest.raises(ValueError, match=r"pixel_xy: expected finite \(\.\.\., 2\)"):
        dcs_from_pixel(oblique_volume, "yz", 0, [1, 2, 3])


def test_rejects_point_outside(oblique_volume):
    with pytest.raises(ValueError, match="point_dcs: voxel index"):
        mpr_slices(oblique_volume, point_dcs=[-10.0, 0.0, 0.0])


def test_rejects_index_outside(oblique_volume):
    with pytest.raises(ValueError, match=r"index: \[6, 0, 0\] outside"):
        mpr_slices(oblique_volume, index=(6, 0, 0))


def test_rejects_point_and_index(oblique_volume):
    with pytest.raises(ValueError, match="not both"):
        mpr_slices(oblique_volume, point_dcs=[0, 0, 0], index=(0, 0, 0))
