"""Multi-planar reconstruction: three linked orthogonal slices and pixel <-> DCS (eq. 17-19).

The thesis (II-D.1) picks a target as a pixel ``(x_px, y_px)`` in one of three orthogonal views
of the DCS volume and maps it to DCS with an isotropic voxel size β. Here β is replaced by each
axis's own spacing, so with DCS = (x, y, z) = (k·Δk, i·Δr, j·Δc) for voxel (k, i, j):

========  ===========  =====================  ==================  ==================
plane     fixed index  2D image               x_px (image column) y_px (image row)
========  ===========  =====================  ==================  ==================
``"yz"``  k (x_s)      ``voxels[k, :, :]``    j → z = x_px·Δc     i → y = y_px·Δr
``"xz"``  i (y_s)      ``voxels[:, i, :]``    j → z = x_px·Δc     k → x = y_px·Δk
``"xy"``  j (z_s)      ``voxels[:, :, j]``    i → y = x_px·Δr     k → x = y_px·Δk
========  ===========  =====================  ==================  ==================

That is eq. 17 (yz: x_DCS = β·x_s, y_DCS = β·y_px, z_DCS = β·x_px), eq. 18 (xz: x_DCS = β·y_px,
y_DCS = β·y_s, z_DCS = β·x_px) and eq. 19 (xy: x_DCS = β·y_px, y_DCS = β·x_px, z_DCS = β·z_s).
In every plane the 2D image is the volume with the fixed axis removed, and pixel
``(x_px, y_px)`` is ``image[y_px, x_px]`` (x = column, y = row, as matplotlib's ``imshow``
shows it with ``origin="upper"``). Pixels may be fractional; the pixel centre is the integer.

Which plane is axial, sagittal or coronal depends on the scan's orientation:
:func:`anatomical_name` tells it from ``pcs_from_dcs``. For RBF, chain the Procrustes result:
``frames.apply(rbf_from_dcs, dcs_from_pixel(...))``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import frames
from .volume import Volume

__all__ = [
    "PLANES",
    "View",
    "OrthogonalViews",
    "dcs_from_pixel_matrix",
    "dcs_from_pixel",
    "pixel_from_dcs",
    "pcs_from_pixel",
    "mpr_slices",
    "anatomical_name",
]

#: The three MPR planes, named after the DCS axes they span (thesis eq. 17-19).
PLANES = ("yz", "xz", "xy")
#: plane -> (fixed array axis, array axis of y_px (image rows), array axis of x_px (columns))
_AXES = {"yz": (0, 1, 2), "xz": (1, 0, 2), "xy": (2, 0, 1)}


def _check_plane(plane: str) -> tuple[int, int, int]:
    if plane not in _AXES:
        raise ValueError(f"plane: expected one of {PLANES} (eq. 17-19), got {plane!r}")
    return _AXES[plane]


def dcs_from_pixel_matrix(volume: Volume, plane: str) -> np.ndarray:
    """(4, 4) map of homogeneous ``(x_px, y_px, slice_index, 1)`` to DCS mm (eq. 17-19).

    Columns: x_px's DCS axis times its spacing, y_px's, the fixed axis's; no translation
    (pixel (0, 0) of slice 0 is the DCS origin).
    """
    fixed, row_axis, col_axis = _check_plane(plane)
    sp = volume.spacing_mm
    m = np.zeros((4, 4))
    m[col_axis, 0] = sp[col_axis]
    m[row_axis, 1] = sp[row_axis]
    m[fixed, 2] = sp[fixed]
    m[3, 3] = 1.0
    return m


def dcs_from_pixel(volume: Volume, plane: str, slice_index, pixel_xy, *, check: bool = True):
    """DCS mm (..., 3) of pixels ``(x_px, y_px)`` (..., 2) in slice ``slice_index`` of ``plane``.

    Parameters
    ----------
    volume : Volume
    plane : {"yz", "xz", "xy"}
        "yz" fixes k (eq. 17), "xz" fixes i (eq. 18), "xy" fixes j (eq. 19).
    slice_index : float or array broadcasting with ``pixel_xy[..., 0]``
        Index along the fixed axis (x_s, y_s or z_s).
    pixel_xy : array (..., 2)
        Pixel (x = image column, y = image row) of the view image, fractional allowed.
    check : bool
        Raise ValueError for pixels or slices outside the volume: outside the voxels' extent,
        indices −0.5 … shape − 0.5 (:meth:`Volume.contains_index`; the same box inside which
        :func:`~sunram_lab.imaging.reslice` samples rather than fills).

    Returns
    -------
    ndarray (..., 3): DCS (k·Δk, i·Δr, j·Δc) mm.
    """
    fixed, row_axis, col_axis = _check_plane(plane)
    pix = np.asarray(pixel_xy, dtype=float)
    if pix.ndim == 0 or pix.shape[-1] != 2 or not np.all(np.isfinite(pix)):
        raise ValueError(f"pixel_xy: expected finite (..., 2) (x_px, y_px), got {pix.shape}")
    s = np.asarray(slice_index, dtype=float)
    index = np.zeros(np.broadcast_shapes(pix.shape[:-1], s.shape) + (3,))
    index[..., col_axis] = pix[..., 0]
    index[..., row_axis] = pix[..., 1]
    index[..., fixed] = s
    if check:
        _check_inside(volume, index, f"pixel in plane {plane!r}")
    return volume.dcs_from_index(index)


def pixel_from_dcs(volume: Volume, plane: str, points_dcs) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`dcs_from_pixel`: ``(slice_index (...), pixel_xy (..., 2))``.

    Fractional values; round them for the nearest pixel. ``points_dcs`` is (..., 3) mm.
    """
    fixed, row_axis, col_axis = _check_plane(plane)
    index = volume.index_from_dcs(frames.check_points(points_dcs, "points_dcs"))
    return index[..., fixed], np.stack([index[..., col_axis], index[..., row_axis]], axis=-1)


def pcs_from_pixel(volume: Volume, plane: str, slice_index, pixel_xy, *, check: bool = True):
    """PCS (LPS) mm (..., 3) of view pixels: ``pcs_from_dcs`` (eq. 23) after eq. 17-19."""
    return frames.apply(
        volume.pcs_from_dcs, dcs_from_pixel(volume, plane, slice_index, pixel_xy, check=check)
    )


def _check_inside(volume: Volume, index: np.ndarray, what: str) -> None:
    """Raise unless every index lies in the voxels' extent, centres ± half a voxel
    (:meth:`Volume.contains_index`, the convention :func:`~sunram_lab.imaging.reslice` uses)."""
    outside = ~volume.contains_index(index)
    if np.any(outside):
        bad = index[outside][0]
        raise ValueError(
            f"{what}: voxel index (k, i, j) = {np.round(bad, 3).tolist()} is outside the volume "
            f"of shape {tuple(volume.shape)}; click inside the image"
        )


@dataclasses.dataclass(frozen=True, eq=False)
class View:
    """One MPR view: a 2D image and its pixel -> DCS geometry.

    Attributes
    ----------
    plane : "yz", "xz" or "xy"
    slice_index : int, index along the fixed axis
    image : ndarray (rows, columns), a view (no copy) of the volume's voxels
    pixel_spacing_mm : ndarray (2,), (Δ along x_px, Δ along y_px)
    dcs_from_pixel : ndarray (4, 4), see :func:`dcs_from_pixel_matrix`
    extent_mm : (left, right, bottom, top) for ``imshow(image, extent=..., origin="upper")``:
        axes in DCS mm along x_px's and y_px's DCS axis, pixel centres at integer·spacing.
    axis_labels : (x label, y label), e.g. ("z_DCS (mm)", "y_DCS (mm)")
    crosshair_mm : (2,), the linked point in this view's (x, y) mm
    """

    plane: str
    slice_index: int
    image: np.ndarray
    pixel_spacing_mm: np.ndarray
    dcs_from_pixel: np.ndarray
    extent_mm: tuple[float, float, float, float]
    axis_labels: tuple[str, str]
    crosshair_mm: np.ndarray

    def imshow_kwargs(self) -> dict:
        """Keyword arguments for ``Axes.imshow`` so anisotropic pixels keep their mm aspect."""
        return {"extent": self.extent_mm, "origin": "upper", "aspect": "equal", "cmap": "gray"}

    def pixel_from_mm(self, xy_mm) -> np.ndarray:
        """Pixel (x_px, y_px) (..., 2) of plot coordinates in mm (e.g. a click's xdata, ydata)."""
        return np.asarray(xy_mm, dtype=float) / self.pixel_spacing_mm


@dataclasses.dataclass(frozen=True, eq=False)
class OrthogonalViews:
    """The three linked MPR views through one voxel (thesis II-D.1).

    Attributes
    ----------
    index : (3,) int, voxel (k, i, j) the views pass through
    point_dcs : (3,) DCS mm of that voxel centre
    views : dict plane -> View, for "yz", "xz", "xy"
    """

    index: tuple[int, int, int]
    point_dcs: np.ndarray
    views: dict[str, View]

    def __getitem__(self, plane: str) -> View:
        return self.views[plane]


_LABELS = ("x_DCS (mm)", "y_DCS (mm)", "z_DCS (mm)")


def mpr_slices(volume: Volume, point_dcs=None, *, index=None) -> OrthogonalViews:
    """The three orthogonal slices through a DCS point (nearest voxel) or a voxel index.

    Parameters
    ----------
    volume : Volume
    point_dcs : (3,) DCS mm, optional
        Rounded to the nearest voxel centre. Default: the volume centre.
    index : (3,) int (k, i, j), optional
        Instead of ``point_dcs``.

    Returns
    -------
    OrthogonalViews

    Raises
    ------
    ValueError
        A point or index outside the volume, or both given.

    Examples
    --------
    >>> import numpy as np
    >>> from sunram_lab.imaging import Volume
    >>> vol = Volume(np.zeros((10, 20, 30)), [3.0, 1.0, 0.5], np.eye(4))
    >>> views = mpr_slices(vol, [9.0, 4.0, 5.0])
    >>> views.index
    (3, 4, 10)
    >>> views["xz"].image.shape, views["xz"].extent_mm   # columns j (0.5 mm), rows k (3 mm)
    ((10, 30), (-0.25, 14.75, 28.5, -1.5))

    Plot with ``ax.imshow(view.image, **view.imshow_kwargs())`` for each view; a click's
    ``(xdata, ydata)`` maps back with ``view.pixel_from_mm`` and :func:`dcs_from_pixel`.
    """
    if point_dcs is not None and index is not None:
        raise ValueError("mpr_slices: give point_dcs or index, not both")
    shape = np.array(volume.shape)
    if index is None:
        p = (
            volume.extent_dcs_mm / 2
            if point_dcs is None
            else frames.check_points(point_dcs, "point_dcs")
        )
        if p.shape != (3,):
            raise ValueError(f"point_dcs: expected shape (3,), got {p.shape}")
        frac = volume.index_from_dcs(p)
        _check_inside(volume, frac, "point_dcs")
        idx = np.clip(np.rint(frac), 0, shape - 1).astype(int)
    else:
        idx = np.asarray(index)
        if idx.shape != (3,) or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"index: expected 3 integers (k, i, j), got {index!r}")
        if np.any(idx < 0) or np.any(idx >= shape):
            raise ValueError(f"index: {idx.tolist()} outside the volume of shape {tuple(shape)}")
    sp = volume.spacing_mm
    views = {}
    for plane in PLANES:
        fixed, row_axis, col_axis = _AXES[plane]
        image = np.take(volume.voxels, idx[fixed], axis=fixed)
        dx, dy = sp[col_axis], sp[row_axis]
        rows, cols = image.shape
        views[plane] = View(
            plane=plane,
            slice_index=int(idx[fixed]),
            image=image,
            pixel_spacing_mm=np.array([dx, dy]),
            dcs_from_pixel=dcs_from_pixel_matrix(volume, plane),
            extent_mm=(
                float(-dx / 2),
                float((cols - 0.5) * dx),
                float((rows - 0.5) * dy),
                float(-dy / 2),
            ),
            axis_labels=(_LABELS[col_axis], _LABELS[row_axis]),
            crosshair_mm=np.array([idx[col_axis] * dx, idx[row_axis] * dy]),
        )
    return OrthogonalViews(index=tuple(int(i) for i in idx), point_dcs=idx * sp, views=views)


def anatomical_name(volume: Volume, plane: str) -> str:
    """ "axial", "sagittal" or "coronal": the PCS axis nearest the view's normal (L, P or S)."""
    fixed, _, _ = _check_plane(plane)
    normal_pcs = volume.pcs_from_dcs[:3, fixed]
    return ("sagittal", "coronal", "axial")[int(np.argmax(np.abs(normal_pcs)))]
