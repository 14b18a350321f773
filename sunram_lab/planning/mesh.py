"""The breast surface as a trimesh mesh in RBF (thesis II-D, Fig. 5 and 8).

From a calibration scan (``breast_mesh_from_scan``):

1. Gaussian filter and Otsu's threshold (the calibration's own, ``calibration.markers``):
   the tissue mask (breast and markers).
2. The markers removed: every voxel within the marker radius plus a margin of a detected
   (or given) marker centre is cleared, then the largest connected component is kept (the
   breast; debris and marker remnants are smaller).
3. Holes filled (``scipy.ndimage.binary_fill_holes``): dark lesions and cysts stay inside.
4. The surface: **naive surface nets** (Gibson 1998) of the smoothed intensity, restricted to
   the breast component, at Otsu's level. scikit-image (marching cubes, which trimesh's
   ``VoxelGrid.marching_cubes`` needs) is not a dependency, so ``surface_nets`` here does it
   in numpy: one vertex per voxel cell the level crosses, placed at the mean of the cell's
   linearly interpolated edge crossings (sub-voxel), and one quad (two triangles) per voxel
   edge the level crosses. A 2x2 square of voxels with only two diagonal ones inside is
   bridged first (it would make four quads share one edge), so the result is closed, manifold
   along its edges, consistently wound, and accurate to a fraction of a voxel on a smooth
   surface (tests/planning/test_mesh.py: a sphere within 0.1 voxel).
5. Vertices DCS -> RBF with the calibration's ``rbf_from_dcs`` (eq. 16).

From a file (``load_breast_mesh``): any format trimesh reads, with an optional
``rbf_from_file`` transform.

``contains`` (generalised winding number) and ``ray_intersections`` (Möller–Trumbore) are
written out in numpy, because trimesh's own ``contains`` and ray queries need rtree/embree,
which are not dependencies.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.ndimage as ndi
import trimesh

from .. import frames
from ..errors import PlanningError
from ..imaging.filters import otsu_threshold
from ..imaging.volume import Volume

__all__ = [
    "surface_nets",
    "breast_mask",
    "breast_mesh_from_scan",
    "load_breast_mesh",
    "transform_mesh",
    "contains",
    "winding_number",
    "ray_intersections",
    "depth_along_line_mm",
]


# ------------------------------------------------------------------------------ surface nets

#: The 12 edges of a unit cell as pairs of corner offsets (k, i, j).
_CORNERS = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
_EDGES = [
    (m, n)
    for m in range(8)
    for n in range(m + 1, 8)
    if np.abs(_CORNERS[m] - _CORNERS[n]).sum() == 1
]


def _without_diagonal_squares(inside: np.ndarray, max_iterations: int = 50) -> np.ndarray:
    """The inside set grown until no 2x2 square of voxels (in any axis pair) holds only two
    diagonal voxels: those squares would make four quads share one mesh edge (non-manifold)."""
    inside = inside.copy()
    for _ in range(max_iterations):
        changed = False
        for a, b in ((1, 2), (0, 2), (0, 1)):

            def sl(da, db, a=a, b=b):
                out = [slice(None)] * 3
                out[a] = slice(da, inside.shape[a] - 1 + da)
                out[b] = slice(db, inside.shape[b] - 1 + db)
                return tuple(out)

            v00, v01, v10, v11 = (inside[sl(i, j)] for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
            diag = (v00 & v11 & ~v01 & ~v10) | (v01 & v10 & ~v00 & ~v11)
            if diag.any():
                inside[sl(0, 0)] |= diag  # fill the square's (0, 0) corner (and so bridge it)
                inside[sl(0, 1)] |= diag
                changed = True
        if not changed:
            return inside
    return inside


def surface_nets(field, level: float, spacing_mm=(1.0, 1.0, 1.0)) -> trimesh.Trimesh:
    """Closed triangle mesh of the level set ``field == level`` (inside: ``field > level``).

    Naive surface nets (Gibson 1998), vectorised. The field is padded by one cell of
    "outside" so the surface is closed where the inside touches the array border.

    Parameters
    ----------
    field : (K, I, J) float array, voxel (k, i, j) at DCS (k·Δk, i·Δr, j·Δc).
    level : iso-value.
    spacing_mm : (Δk, Δr, Δc), mm.

    Returns
    -------
    trimesh.Trimesh with vertices in DCS mm, faces wound outwards (positive volume).

    Raises
    ------
    PlanningError if nothing of ``field`` is above ``level``.
    """
    f = np.asarray(field, dtype=float)
    if f.ndim != 3:
        raise ValueError(f"field: expected a 3D array, got shape {f.shape}")
    return _surface_nets(f, level, spacing_mm)


def _surface_nets(f, level, spacing_mm, offset=(0, 0, 0), field_min=None, edges=None):
    """``surface_nets`` of the block ``f`` of a larger field that starts at voxel ``offset``,
    whose minimum is ``field_min`` (default: the block's) and which is below the level outside
    the block. ``edges`` (3, 2) bool: which faces of the block are the field's own border.

    The mesh is the whole field's, value for value, as long as the inside (after bridging the
    diagonal squares) keeps two voxels from the block's other faces: None when it does not
    (then run it on the whole field)."""
    f = np.asarray(f, dtype=float)
    inside = f > level
    if not inside.any():
        raise PlanningError(
            f"surface_nets: no voxel above the level {level:g}; lower the level or check the scan"
        )
    low = min(float(f.min() if field_min is None else field_min), level) - 1.0
    f = np.pad(f, 1, constant_values=low)
    inside = _without_diagonal_squares(f > level)
    if edges is not None:  # the block's inner faces: nothing inside within two voxels
        for axis in range(3):
            for side, at_border in enumerate(edges[axis]):
                cut = [slice(None)] * 3
                cut[axis] = slice(0, 3) if side == 0 else slice(-3, None)
                if not at_border and inside[tuple(cut)].any():
                    return None
    # voxels added to keep the surface manifold sit just above the level
    added = inside & ~(f > level)
    f[added] = level + 1e-6 * max(abs(level), 1.0)
    shape = np.array(f.shape)

    # active cells: their 8 corners are not all on one side
    cell_shape = tuple(shape - 1)
    corner_in = np.stack(
        [
            inside[a : a + cell_shape[0], b : b + cell_shape[1], c : c + cell_shape[2]]
            for a, b, c in _CORNERS
        ],
        axis=-1,
    )
    n_in = corner_in.sum(axis=-1)
    active = (n_in > 0) & (n_in < 8)
    cells = np.argwhere(active)  # (V, 3) cell index = its lowest corner
    corner_vals = np.stack(
        [f[cells[:, 0] + a, cells[:, 1] + b, cells[:, 2] + c] for a, b, c in _CORNERS], axis=-1
    )  # (V, 8)
    acc = np.zeros((len(cells), 3))
    cnt = np.zeros(len(cells))
    for m, n in _EDGES:
        f0, f1 = corner_vals[:, m], corner_vals[:, n]
        cross = (f0 > level) != (f1 > level)
        t = np.where(cross, (level - f0) / np.where(cross, f1 - f0, 1.0), 0.0)
        p = _CORNERS[m] + t[:, None] * (_CORNERS[n] - _CORNERS[m])
        acc += np.where(cross[:, None], p, 0.0)
        cnt += cross
    verts_index = (cells + np.asarray(offset, dtype=np.int64)) + acc / cnt[:, None]  # padded
    lookup = -np.ones(cell_shape, dtype=np.int64)
    lookup[tuple(cells.T)] = np.arange(len(cells))

    faces = []
    for axis in range(3):
        a1, a2 = (axis + 1) % 3, (axis + 2) % 3  # cyclic: (a1, a2, axis) right-handed
        lo = inside[tuple(slice(0, -1) if d == axis else slice(None) for d in range(3))]
        hi = inside[tuple(slice(1, None) if d == axis else slice(None) for d in range(3))]
        edges = np.argwhere(lo != hi)  # the edge from voxel e to e + unit(axis)
        outward_plus = lo[tuple(edges.T)]  # inside at the low end: normal along +axis
        quad = []
        for d1, d2 in ((-1, -1), (0, -1), (0, 0), (-1, 0)):  # counter-clockwise about +axis
            c = edges.copy()
            c[:, a1] += d1
            c[:, a2] += d2
            quad.append(lookup[tuple(c.T)])
        quad = np.stack(quad, axis=1)
        quad[~outward_plus] = quad[~outward_plus][:, ::-1]
        faces.append(np.concatenate([quad[:, [0, 1, 2]], quad[:, [0, 2, 3]]]))
    faces = np.concatenate(faces)
    vertices = (verts_index - 1.0) * np.asarray(spacing_mm, dtype=float)  # undo the padding
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=True)
    return mesh


# ------------------------------------------------------------------------------ from a scan


def breast_mask(
    volume: Volume,
    markers_dcs_mm=None,
    marker_radius_mm: float = 5.0,
    marker_margin_mm: float = 3.0,
    sigma_mm: float = 1.0,
    threshold: float | None = None,
):
    """The breast phantom's voxels: Otsu's tissue mask without markers, largest component,
    holes filled.

    Parameters
    ----------
    volume : the calibration scan.
    markers_dcs_mm : (M, 3) marker centres in DCS (e.g. ``Calibration.markers_dcs_mm``; NaN
        rows ignored), optional. Their balls (radius + margin) are cleared first, so a breast
        touching a marker keeps its own surface.
    marker_radius_mm, marker_margin_mm : the cleared ball, mm.
    sigma_mm : Gaussian filter σ before thresholding, mm.
    threshold : intensity level; default Otsu's threshold of the smoothed scan.

    Returns
    -------
    mask : (K, I, J) bool.
    smoothed : (K, I, J) float, the filtered scan.
    threshold : float, the level used.

    Raises
    ------
    PlanningError if no tissue is left.
    """
    smoothed = ndi.gaussian_filter(
        np.asarray(volume.voxels, dtype=np.float32), sigma_mm / volume.spacing_mm
    )
    level = float(otsu_threshold(smoothed)) if threshold is None else float(threshold)
    tissue = smoothed > level
    if markers_dcs_mm is not None:
        centres = np.asarray(markers_dcs_mm, dtype=float).reshape(-1, 3)
        centres = centres[np.all(np.isfinite(centres), axis=1)]
        r = marker_radius_mm + marker_margin_mm
        for c in centres:
            lo = np.maximum(np.floor((c - r) / volume.spacing_mm).astype(int), 0)
            hi = np.minimum(np.ceil((c + r) / volume.spacing_mm).astype(int) + 1, volume.shape)
            if np.any(hi <= lo):
                continue
            grid = np.stack(
                np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi, strict=True)], indexing="ij"),
                axis=-1,
            )
            ball = np.linalg.norm(grid * volume.spacing_mm - c, axis=-1) <= r
            block = tissue[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
            block[ball] = False
    labels, n = ndi.label(tissue)
    if n == 0:
        raise PlanningError(
            f"no tissue above the threshold {level:.4g} in the scan: check the scan holds the "
            "phantom (the breast in the field of view, not an empty or marker-only scan), or "
            "give a lower tissue threshold (threshold=... in breast_mask / breast_mesh_from_scan)"
        )
    sizes = np.bincount(labels.ravel())[1:]
    biggest = 1 + int(np.argmax(sizes))
    # the holes are filled in the component's box (and a voxel around it): the background
    # outside it is connected to the scan's border anyway, so the mask is the same
    box = _box(ndi.find_objects(labels, max_label=biggest)[biggest - 1], labels.shape, 1)
    mask = np.zeros(labels.shape, dtype=bool)
    mask[box] = ndi.binary_fill_holes(labels[box] == biggest)
    return mask, smoothed, level


def _box(slices, shape, margin: int) -> tuple:
    """``slices`` widened by ``margin`` voxels on every side, within ``shape``."""
    return tuple(
        slice(max(sl.start - margin, 0), min(sl.stop + margin, n))
        for sl, n in zip(slices, shape, strict=True)
    )


def breast_mesh_from_scan(
    volume: Volume,
    rbf_from_dcs,
    markers_dcs_mm=None,
    sigma_mm: float = 1.0,
    threshold: float | None = None,
    dilate_mm: float = 3.0,
) -> trimesh.Trimesh:
    """The breast surface from a calibration scan, in RBF mm.

    Surface nets (module docstring) of the smoothed scan inside the breast component (dilated
    by ``dilate_mm`` so its edge is the intensity's, not the mask's staircase), at the
    threshold. Vertices are mapped with ``rbf_from_dcs`` and the winding kept outwards.

    Parameters
    ----------
    volume : the calibration scan.
    rbf_from_dcs : (4, 4) from the calibration (``Calibration.rbf_from_dcs``).
    markers_dcs_mm : (M, 3) detected marker centres in DCS to cut out (see ``breast_mask``).
    sigma_mm, threshold : see ``breast_mask``.
    dilate_mm : margin of the breast component inside which the intensity is kept, mm.

    Returns
    -------
    trimesh.Trimesh, vertices in RBF mm.

    Examples
    --------
    >>> from sunram_lab.world.scans import ScanRecipe, render_calibration_scan
    >>> vol, truth = render_calibration_scan(ScanRecipe(seed=1))  # doctest: +SKIP
    >>> mesh = breast_mesh_from_scan(vol, truth.rbf_from_dcs)  # doctest: +SKIP
    """
    rbf_from_dcs = frames.check_transform(rbf_from_dcs, "rbf_from_dcs")
    mask, smoothed, level = breast_mask(
        volume, markers_dcs_mm, sigma_mm=sigma_mm, threshold=threshold
    )
    n_dilate = max(int(np.ceil(dilate_mm / volume.spacing_mm.min())), 1)
    # all of it in the breast's box, widened past the dilation: outside, the field is below
    # the level everywhere, so the mesh is the whole scan's (``_surface_nets``)
    box = _box(ndi.find_objects(mask.astype(np.int8))[0], mask.shape, n_dilate + 3)
    m_box, s_box = mask[box], smoothed[box]
    region = ndi.binary_dilation(m_box, iterations=n_dilate)
    # the breast and its edge's intensity; everything else below the level; holes inside
    # the breast (dark lesions) raised above it so the surface has no inner shells
    below = min(float(smoothed.min()), level) - 1.0
    field = np.where(region, s_box, below)
    field = np.where(m_box & (s_box <= level), level + 1.0, field)  # filled holes
    whole = all(sl.start == 0 and sl.stop == n for sl, n in zip(box, mask.shape, strict=True))
    edges = np.array([[sl.start == 0, sl.stop == n] for sl, n in zip(box, mask.shape, strict=True)])
    dcs_mesh = _surface_nets(
        field, level, volume.spacing_mm, offset=[sl.start for sl in box],
        field_min=field.min() if whole else min(field.min(), field.dtype.type(below)),
        edges=edges,
    )  # fmt: skip
    if dcs_mesh is None:  # the bridging reached the box's faces: the whole scan's field
        full = np.full(mask.shape, below)
        full[box] = field
        dcs_mesh = surface_nets(full, level, volume.spacing_mm)
    # remnants of a neighbour inside the dilation: keep the largest shell (``split``'s parts
    # are made only when there is more than one)
    parts = trimesh.graph.connected_components(
        dcs_mesh.face_adjacency, nodes=np.arange(len(dcs_mesh.faces)), min_len=1
    )
    if len(parts) > 1:
        parts = dcs_mesh.split(only_watertight=False)
        dcs_mesh = max(parts, key=lambda m: len(m.faces))
    return transform_mesh(dcs_mesh, rbf_from_dcs)


def transform_mesh(mesh: trimesh.Trimesh, b_from_a) -> trimesh.Trimesh:
    """A copy of ``mesh`` with vertices mapped by ``b_from_a``, winding kept outwards
    (a reflection, such as DCS -> PCS, flips it back)."""
    t = frames.check_transform(b_from_a, "transform")
    out = trimesh.Trimesh(
        vertices=frames.apply(t, np.asarray(mesh.vertices)),
        faces=np.asarray(mesh.faces).copy(),
        process=False,
    )
    if np.linalg.det(t[:3, :3]) < 0:
        out.invert()
    return out


def load_breast_mesh(path, rbf_from_file=None) -> trimesh.Trimesh:
    """A breast mesh from a file (STL, OBJ, PLY, ...), placed in RBF with ``rbf_from_file``
    (4, 4; default identity: the file is already in RBF mm).

    Raises
    ------
    PlanningError if the file is missing or holds no triangles.
    """
    path = Path(path)
    if not path.exists():
        raise PlanningError(f"breast mesh file {path} not found: pass an STL/OBJ/PLY path")
    loaded = trimesh.load(path, force="mesh")
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise PlanningError(f"{path}: holds no triangle mesh; export the breast surface as one")
    return transform_mesh(loaded, np.eye(4) if rbf_from_file is None else rbf_from_file)


# ------------------------------------------------------------------------------ queries


def winding_number(mesh: trimesh.Trimesh, points, chunk: int = 64) -> np.ndarray:
    """Generalised winding number (...) of points (..., 3) w.r.t. a closed mesh (≈1 inside,
    ≈0 outside), by the solid angles of its triangles (Van Oosterom & Strackee 1983)."""
    p = frames.check_points(points, "points")
    flat = p.reshape(-1, 3)
    tri = np.asarray(mesh.triangles)
    out = np.empty(len(flat))
    for s in range(0, len(flat), chunk):
        r = tri[None, :, :, :] - flat[s : s + chunk, None, None, :]  # (n, F, 3, 3)
        a, b, c = r[..., 0, :], r[..., 1, :], r[..., 2, :]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("...i,...i->...", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("...i,...i->...", a, b) * lc
            + np.einsum("...i,...i->...", b, c) * la
            + np.einsum("...i,...i->...", c, a) * lb
        )
        out[s : s + chunk] = np.arctan2(det, den).sum(axis=-1) / (2 * np.pi)
    return out.reshape(p.shape[:-1])


def contains(mesh: trimesh.Trimesh, points) -> np.ndarray:
    """Boolean (...): points (..., 3) inside the closed mesh (winding number > 0.5)."""
    return winding_number(mesh, points) > 0.5


def ray_intersections(mesh: trimesh.Trimesh, origin, direction) -> np.ndarray:
    """Sorted distances t (n,) along the full line ``origin + t·direction`` (unit direction)
    where it crosses the mesh's triangles (Möller–Trumbore; negative t behind the origin)."""
    o = frames.check_points(origin, "origin").reshape(3)
    d = frames.check_points(direction, "direction").reshape(3)
    d = d / np.linalg.norm(d)
    tri = np.asarray(mesh.triangles)
    v0 = tri[:, 0]
    e1, e2 = tri[:, 1] - v0, tri[:, 2] - v0
    pvec = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, pvec)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = o - v0
    u = np.einsum("ij,ij->i", tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    v = (qvec @ d) * inv
    t = np.einsum("ij,ij->i", e2, qvec) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
    ts = np.sort(t[hit])
    if len(ts) > 1:  # an edge or vertex hit counts once
        ts = ts[np.concatenate([[True], np.diff(ts) > 1e-9])]
    return ts


def depth_along_line_mm(mesh: trimesh.Trimesh, entry, target) -> float:
    """Length (mm) of tissue the straight needle crosses from ``entry`` to ``target``: the
    parts of the segment inside the mesh (Fig. 8's blue line)."""
    e = frames.check_points(entry, "entry").reshape(3)
    t = frames.check_points(target, "target").reshape(3)
    length = float(np.linalg.norm(t - e))
    if length == 0:
        return 0.0
    d = (t - e) / length
    cuts = ray_intersections(mesh, e, d)
    cuts = np.concatenate([[0.0], cuts[(cuts > 0) & (cuts < length)], [length]])
    mids = e + 0.5 * (cuts[:-1] + cuts[1:])[:, None] * d
    inside = contains(mesh, mids)
    return float(np.sum(np.diff(cuts)[inside]))
