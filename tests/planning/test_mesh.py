"""Breast surface: surface nets, winding-number inside test, ray crossings, mesh from a scan."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sunram_lab import frames
from sunram_lab.errors import PlanningError
from sunram_lab.planning import (
    breast_mesh_from_scan,
    contains,
    depth_along_line_mm,
    load_breast_mesh,
    ray_intersections,
    surface_nets,
    transform_mesh,
)

SURFACE_TOL_VOXEL = 0.1


def _sphere_field(shape, centre, radius, spacing):
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    return radius - np.linalg.norm(idx * spacing - centre, axis=-1)


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (2.0, 0.8, 1.1)])
def test_surface_nets_sphere_is_closed_and_accurate(spacing):
    spacing = np.array(spacing)
    centre, radius = np.array([20.3, 19.7, 21.1]), 12.0
    shape = tuple(int(n) for n in np.ceil(42 / spacing))
    mesh = surface_nets(_sphere_field(shape, centre, radius, spacing), 0.0, spacing)
    assert mesh.is_watertight
    assert mesh.volume > 0  # wound outwards
    radial = np.linalg.norm(mesh.vertices - centre, axis=1) - radius
    assert np.abs(radial).max() < SURFACE_TOL_VOXEL * spacing.max()
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * radius**3, rel=0.03)


def test_surface_nets_closes_at_the_array_border():
    field = np.ones((4, 5, 6))  # everything inside: the padding closes the box
    mesh = surface_nets(field, 0.5)
    assert mesh.is_watertight and mesh.volume > 0


def test_surface_nets_rejects_an_empty_level_set():
    with pytest.raises(PlanningError, match="no voxel above the level"):
        surface_nets(np.zeros((3, 3, 3)), 1.0)


def test_contains_and_rays_on_a_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    assert contains(sphere, [[0, 0, 0], [9.5, 0, 0], [10.5, 0, 0], [0, 0, 30]]).tolist() == [
        True,
        True,
        False,
        False,
    ]
    t = ray_intersections(sphere, [0.1, 0.2, 0.0], [1.0, 0.0, 0.0])
    assert len(t) == 2 and t[0] < 0 < t[1]
    assert t[1] - t[0] == pytest.approx(20.0, abs=0.1)
    # a segment from outside to the centre crosses 10 mm of "tissue"
    assert depth_along_line_mm(sphere, [-25, 0, 0], [0, 0, 0]) == pytest.approx(10.0, abs=0.1)


def test_transform_with_a_reflection_keeps_the_winding_outwards():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    mirrored = transform_mesh(sphere, np.diag([1.0, 1.0, -1.0, 1.0]))
    assert mirrored.volume > 0


def test_load_breast_mesh_round_trip(tmp_path, breast_mesh):
    path = tmp_path / "breast.stl"
    breast_mesh.export(path)
    shift = frames.make_transform(None, [1.0, 2.0, 3.0])
    loaded = load_breast_mesh(path, shift)
    assert np.allclose(loaded.bounds, breast_mesh.bounds + [1.0, 2.0, 3.0], atol=1e-4)


def test_load_breast_mesh_missing_file(tmp_path):
    with pytest.raises(PlanningError, match="not found"):
        load_breast_mesh(tmp_path / "none.stl")


def test_mesh_from_a_scan_is_the_phantom_in_rbf(clean_scan):
    volume, truth = clean_scan
    mesh = breast_mesh_from_scan(volume, truth.rbf_from_dcs, truth.markers_dcs_mm)
    assert mesh.is_watertight and mesh.volume > 0
    b = truth.scene.breast
    v = np.asarray(mesh.vertices)
    dome = v[:, 1] < b.base_y_mm - 3.0
    level = np.linalg.norm((v[dome] - b.centre_rbf_mm) / b.semi_axes_mm, axis=1)
    # within ~1/3 voxel of the ellipsoid on the dome (1.5 mm voxels, semi-axes >= 45 mm)
    assert np.abs(level - 1.0).max() * b.semi_axes_mm.min() < 1.0
    # no marker left in the surface
    gap = np.linalg.norm(v[:, None, :] - truth.markers_rbf_mm[None], axis=-1).min()
    assert gap > 15.0
    assert contains(mesh, truth.lesions_rbf_mm).all()


def test_a_marker_touching_the_breast_is_cut_away():
    """The breast moved against the green marker: with the markers' centres the mesh keeps
    the breast's own surface (a dent of the cleared ball at most); without them the marker
    becomes part of the breast."""
    from sunram_lab.world.scans import ScanRecipe, render_calibration_scan

    volume, truth = render_calibration_scan(
        ScanRecipe(name="touch", seed=11, snr=30, breast_touches_marker="green")
    )
    b = truth.scene.breast

    def worst_mm(mesh):
        v = np.asarray(mesh.vertices)
        v = v[v[:, 1] < b.base_y_mm - 3.0]
        level = np.linalg.norm((v - b.centre_rbf_mm) / b.semi_axes_mm, axis=1)
        return np.abs(level - 1.0).max() * b.semi_axes_mm.min()

    cut = breast_mesh_from_scan(volume, truth.rbf_from_dcs, truth.markers_dcs_mm)
    assert cut.is_watertight
    assert worst_mm(cut) < 1.0
    assert worst_mm(breast_mesh_from_scan(volume, truth.rbf_from_dcs)) > 3.0


def test_surface_nets_bridges_diagonal_voxels():
    field = np.zeros((4, 4, 4))
    field[1, 1, 1] = field[1, 2, 2] = 1.0  # touching along an edge only
    mesh = surface_nets(field, 0.5)
    assert mesh.is_watertight


def _mesh_over_the_whole_scan(volume, rbf_from_dcs, markers_dcs_mm=None, dilate_mm=3.0):
    """breast_mesh_from_scan as its docstring says it, on the whole scan's arrays."""
    import scipy.ndimage as ndi

    from sunram_lab.planning import breast_mask, transform_mesh

    mask, smoothed, level = breast_mask(volume, markers_dcs_mm)
    region = ndi.binary_dilation(mask, iterations=int(np.ceil(dilate_mm / volume.spacing_mm.min())))
    field = np.where(region, smoothed, min(float(smoothed.min()), level) - 1.0)
    field = np.where(mask & (smoothed <= level), level + 1.0, field)
    mesh = surface_nets(field, level, volume.spacing_mm)
    parts = mesh.split(only_watertight=False)
    mesh = max(parts, key=lambda m: len(m.faces)) if len(parts) > 1 else mesh
    return transform_mesh(mesh, rbf_from_dcs)


@pytest.mark.parametrize("recipe", [{"seed": 7, "snr": None}, {"seed": 12, "snr": 8},
                                    {"seed": 11, "snr": 30, "breast_touches_marker": "green"}])
def test_the_mesh_made_in_the_breasts_box_is_the_whole_scans(recipe):
    """breast_mesh_from_scan works in the breast's box (and makes split's parts only when there
    are several): vertex for vertex and face for face the mesh of the whole scan's field."""
    from sunram_lab.world.scans import ScanRecipe, render_calibration_scan

    volume, truth = render_calibration_scan(ScanRecipe(name="box", **recipe))
    for markers in (None, truth.markers_dcs_mm):
        got = breast_mesh_from_scan(volume, truth.rbf_from_dcs, markers)
        want = _mesh_over_the_whole_scan(volume, truth.rbf_from_dcs, markers)
        np.testing.assert_array_equal(got.vertices, want.vertices)
        np.testing.assert_array_equal(got.faces, want.faces)
