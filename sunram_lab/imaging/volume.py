"""A 3D image with its geometry: the voxel array, spacing and ``pcs_from_dcs``.

DCS (thesis II-A, eq. 17-19 and 23 generalised): voxel (k, i, j) = (slice, row, column) has
DCS coordinates (k·Δk, i·Δr, j·Δc) in mm, origin at the centre of the first voxel of the
first slice. ``pcs_from_dcs`` maps DCS to the scanner's patient frame (DICOM LPS):

    pcs = p0 + n·x + c·y + r·z                                    (eq. 23)

with r the row direction (along a row, increasing column), c the column direction
(down a column, increasing row), n = r × c the slice normal, slices sorted by their
ImagePositionPatient projected on n (ascending), and p0 the first slice's position.
Since DCS axes are ordered (n, c, r), ``det(pcs_from_dcs[:3, :3]) = −1``: DCS is a
left-handed frame. Registration is therefore done in PCS (right-handed), and
``rbf_from_dcs = rbf_from_pcs @ pcs_from_dcs`` is derived from it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .. import frames

__all__ = ["Volume", "orthonormal_directions", "pcs_from_dcs_matrix"]


def pcs_from_dcs_matrix(row_dir, col_dir, first_position_mm, spacing_mm) -> np.ndarray:
    """``pcs_from_dcs`` (4, 4) of eq. 23 with the voxel spacing folded out.

    Parameters
    ----------
    row_dir, col_dir : (3,) ImageOrientationPatient's row and column direction cosines (LPS).
    first_position_mm : (3,) ImagePositionPatient of the first slice (sorted along n).
    spacing_mm : (3,) (Δk, Δr, Δc): slice spacing, row spacing, column spacing.

    DCS is already in mm, so the linear part has unit columns (n, c, r); spacing is only used
    to check it is positive. ``col_dir`` is made orthogonal to ``row_dir`` (Gram-Schmidt: c
    against r), so direction cosines rounded as scanners write them (e.g. 5 decimals) give an
    orthonormal matrix, as :func:`~sunram_lab.imaging.write_series` needs.

    >>> m = pcs_from_dcs_matrix([1, 0, 0], [0.0008, 1, 0], [0, 0, 0], [1, 1, 1])
    >>> bool(np.allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-12))
    True
    """
    r, c = orthonormal_directions(row_dir, col_dir)
    n = np.cross(r, c)
    if np.any(np.asarray(spacing_mm, dtype=float) <= 0):
        raise ValueError(f"spacing_mm must be positive, got {spacing_mm}")
    return frames.make_transform(np.stack([n, c, r], axis=1), first_position_mm)


def orthonormal_directions(row_dir, col_dir) -> tuple[np.ndarray, np.ndarray]:
    """(r, c) unit and orthogonal: r normalised, c Gram-Schmidt'ed against r, then normalised."""
    r = np.asarray(row_dir, dtype=float)
    c = np.asarray(col_dir, dtype=float)
    r = r / np.linalg.norm(r)
    c = c - (c @ r) * r
    c = c / np.linalg.norm(c)
    return r, c


@dataclasses.dataclass(frozen=True, eq=False)
class Volume:
    """A 3D scan: voxels (slice, row, column), spacing and geometry.

    Attributes
    ----------
    voxels : ndarray (K, I, J), float32 after rescale (slope/intercept applied).
    spacing_mm : ndarray (3,), (Δk, Δr, Δc) in mm: slice, row, column spacing.
    pcs_from_dcs : ndarray (4, 4): DCS mm -> PCS (LPS) mm, eq. 23.
    metadata : dict of source information (series UID, description, files, ...).
    """

    voxels: np.ndarray
    spacing_mm: np.ndarray
    pcs_from_dcs: np.ndarray
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        vox = np.asarray(self.voxels)
        if vox.ndim != 3:
            raise ValueError(f"voxels: expected a 3D array (slice, row, column), got {vox.shape}")
        sp = np.asarray(self.spacing_mm, dtype=float)
        if sp.shape != (3,) or np.any(sp <= 0) or not np.all(np.isfinite(sp)):
            raise ValueError(f"spacing_mm: expected 3 positive numbers (Δk, Δr, Δc), got {sp}")
        object.__setattr__(self, "spacing_mm", sp)
        object.__setattr__(
            self, "pcs_from_dcs", frames.check_transform(self.pcs_from_dcs, "pcs_from_dcs")
        )

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.voxels.shape)

    @property
    def dcs_from_pcs(self) -> np.ndarray:
        return frames.invert(self.pcs_from_dcs)

    def dcs_from_index(self, index) -> np.ndarray:
        """DCS mm (..., 3) of (fractional) voxel indices (..., 3) = (k, i, j)."""
        return np.asarray(index, dtype=float) * self.spacing_mm

    def index_from_dcs(self, points_dcs) -> np.ndarray:
        """Fractional voxel indices (..., 3) of DCS points (..., 3) mm."""
        return np.asarray(points_dcs, dtype=float) / self.spacing_mm

    def pcs_from_index(self, index) -> np.ndarray:
        """PCS (LPS) mm (..., 3) of voxel indices (..., 3)."""
        return frames.apply(self.pcs_from_dcs, self.dcs_from_index(index))

    @property
    def extent_dcs_mm(self) -> np.ndarray:
        """DCS coordinates (3,) of the last voxel centre: (K−1, I−1, J−1)·spacing."""
        return (np.array(self.shape) - 1) * self.spacing_mm

    def contains_index(self, index) -> np.ndarray:
        """Bool (...) for fractional voxel indices (..., 3): inside the voxels' extent.

        One convention for the whole package: voxel (k, i, j) covers its centre ± half a voxel,
        so the volume spans indices −0.5 … shape − 0.5 on every axis (what ``imshow`` shows).
        :mod:`~sunram_lab.imaging.mpr` rejects clicks outside it and
        :func:`~sunram_lab.imaging.reslice` fills samples outside it; in the half-voxel border
        beyond the outer centres, reslice takes the nearest edge voxel's value.
        """
        idx = np.asarray(index, dtype=float)
        shape = np.array(self.shape, dtype=float)
        slack = 1e-9  # round-off of a point exactly on the border stays inside
        return np.all((idx >= -0.5 - slack) & (idx <= shape - 0.5 + slack), axis=-1)

    @property
    def centre_pcs_mm(self) -> np.ndarray:
        """PCS position of the volume's centre (what OpenIGTLink and Access-i name)."""
        return frames.apply(self.pcs_from_dcs, self.extent_dcs_mm / 2.0)
