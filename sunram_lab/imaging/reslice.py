"""Sample an arbitrary oblique plane of a :class:`Volume` (the digital twin scanner's slices).

Plane convention (Siemens Access-i, as its public client package uses it): a slice is given in PCS (LPS, mm) by its
*centre* (the slice-group centre, i.e. the centre of the field of view — not the first pixel as
in DICOM), a read direction and a phase direction, with

    normal = read × phase,  equivalently  phase = normal × read        (right-handed)

The image has ``matrix = (rows, columns)`` pixels over ``fov_mm = (rows·Δr, columns·Δc)``:
columns run along ``read`` (DICOM's row direction r) and rows along ``phase`` (DICOM's column
direction c), so ImageOrientationPatient = (read, phase) and the DICOM normal r × c is the
plane normal. Pixel (row, col) has its centre at

    p = centre + (col − (columns − 1)/2)·Δc·read + (row − (rows − 1)/2)·Δr·phase

ICS (the 2D slice frame, mm): (x, y, z) = (col·Δc, row·Δr, offset along normal), origin at
pixel (0, 0) — DICOM's ImagePositionPatient — so ``pcs_from_ics = [read, phase, normal | p00]``
is right-handed, and eq. 23's construction applied to a 1-slice stack.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import ndimage

from .. import frames
from .volume import Volume

__all__ = ["Plane", "Slice", "reslice"]


@dataclasses.dataclass(frozen=True, eq=False)
class Plane:
    """An oblique slice in PCS, Access-i style (centre, read, phase; normal = read × phase).

    Attributes
    ----------
    centre_pcs_mm : (3,) PCS mm, the centre of the field of view (slice-group centre)
    read : (3,) unit PCS direction of increasing column (normalised on construction)
    phase : (3,) unit PCS direction of increasing row; must be orthogonal to ``read``
    fov_mm : (2,) mm, (rows·Δr, columns·Δc) = (phase FOV, read FOV)
    matrix : (2,) int, (rows, columns)
    thickness_mm : float ≥ 0; > 0 averages the volume over the slab ±thickness/2 along normal

    Examples
    --------
    >>> p = Plane.from_normal_read([0, 0, 0], normal=[0, 0, 1], read=[1, 0, 0],
    ...                            fov_mm=(200, 200), matrix=(128, 128))
    >>> p.phase.tolist()
    [0.0, 1.0, 0.0]
    """

    centre_pcs_mm: np.ndarray
    read: np.ndarray
    phase: np.ndarray
    fov_mm: np.ndarray
    matrix: tuple[int, int]
    thickness_mm: float = 0.0

    def __post_init__(self):
        centre = frames.check_points(self.centre_pcs_mm, "centre_pcs_mm")
        if centre.shape != (3,):
            raise ValueError(f"centre_pcs_mm: expected shape (3,), got {centre.shape}")
        read = frames.unit(self.read, "read", shape=(3,))
        phase = frames.unit(self.phase, "phase", shape=(3,))
        if abs(read @ phase) > 1e-6:
            raise ValueError(
                f"read and phase must be orthogonal, got read·phase = {read @ phase:.3g}; build "
                "the plane with Plane.from_normal_read (phase = normal × read)"
            )
        fov = np.asarray(self.fov_mm, dtype=float)
        if fov.shape != (2,) or np.any(~np.isfinite(fov)) or np.any(fov <= 0):
            raise ValueError(f"fov_mm: expected 2 positive mm (rows, columns), got {fov}")
        matrix = np.asarray(self.matrix)
        if matrix.shape != (2,) or not np.all(matrix == np.round(matrix)) or np.any(matrix < 1):
            raise ValueError(f"matrix: expected 2 positive integers (rows, columns), got {matrix}")
        thickness = float(self.thickness_mm)
        if not math.isfinite(thickness) or thickness < 0:
            raise ValueError(f"thickness_mm: expected ≥ 0 mm, got {self.thickness_mm}")
        object.__setattr__(self, "centre_pcs_mm", centre)
        object.__setattr__(self, "read", read)
        object.__setattr__(self, "phase", phase)
        object.__setattr__(self, "fov_mm", fov)
        object.__setattr__(self, "matrix", (int(matrix[0]), int(matrix[1])))
        object.__setattr__(self, "thickness_mm", thickness)

    @classmethod
    def from_normal_read(cls, centre_pcs_mm, normal, read, fov_mm, matrix, thickness_mm=0.0):
        """Access-i's form: normal and read given, phase = normal × read (read is
        re-orthogonalised against the normal)."""
        n = frames.unit(normal, "normal", shape=(3,))
        r = frames.unit(read, "read", shape=(3,))
        r = r - (r @ n) * n
        if np.linalg.norm(r) < 1e-6:
            raise ValueError("read must not be parallel to normal")
        r /= np.linalg.norm(r)
        return cls(centre_pcs_mm, r, np.cross(n, r), fov_mm, matrix, thickness_mm)

    @property
    def normal(self) -> np.ndarray:
        """(3,) unit PCS normal = read × phase."""
        return np.cross(self.read, self.phase)

    @property
    def pixel_spacing_mm(self) -> np.ndarray:
        """(2,) mm (Δr, Δc) = fov_mm / matrix, DICOM PixelSpacing order."""
        return self.fov_mm / np.asarray(self.matrix)

    @property
    def pcs_from_ics(self) -> np.ndarray:
        """(4, 4): ICS mm (col·Δc, row·Δr, normal offset) -> PCS mm; columns read, phase, normal."""
        dr, dc = self.pixel_spacing_mm
        rows, cols = self.matrix
        p00 = (
            self.centre_pcs_mm - (cols - 1) / 2 * dc * self.read - (rows - 1) / 2 * dr * self.phase
        )
        return frames.make_transform(np.stack([self.read, self.phase, self.normal], 1), p00)

    @property
    def pcs_from_pixel_matrix(self) -> np.ndarray:
        """(4, 4): homogeneous pixel (row, col, 0, 1) -> PCS mm (third column: unit normal)."""
        dr, dc = self.pixel_spacing_mm
        t = self.pcs_from_ics
        return frames.make_transform(
            np.stack([t[:3, 1] * dr, t[:3, 0] * dc, t[:3, 2]], 1), t[:3, 3]
        )

    @property
    def image_position_patient(self) -> np.ndarray:
        """(3,) PCS mm of pixel (0, 0): DICOM ImagePositionPatient."""
        return self.pcs_from_ics[:3, 3]

    @property
    def image_orientation_patient(self) -> np.ndarray:
        """(6,) DICOM ImageOrientationPatient = (read, phase)."""
        return np.r_[self.read, self.phase]


@dataclasses.dataclass(frozen=True, eq=False)
class Slice:
    """A resliced 2D image with its geometry.

    Attributes
    ----------
    image : ndarray (rows, columns) float32
    plane : Plane it was sampled on
    """

    image: np.ndarray
    plane: Plane

    @property
    def pcs_from_ics(self) -> np.ndarray:
        return self.plane.pcs_from_ics

    def pcs_from_pixel(self, rc) -> np.ndarray:
        """PCS mm (..., 3) of fractional pixels (row, col) (..., 2)."""
        rc = np.asarray(rc, dtype=float)
        if rc.ndim == 0 or rc.shape[-1] != 2:
            raise ValueError(f"rc: expected (..., 2) (row, col), got shape {rc.shape}")
        m = self.plane.pcs_from_pixel_matrix
        return rc[..., 0:1] * m[:3, 0] + rc[..., 1:2] * m[:3, 1] + m[:3, 3]

    def pixel_from_pcs(self, points_pcs) -> tuple[np.ndarray, np.ndarray]:
        """``(rc (..., 2), offset_mm (...))``: fractional (row, col) and distance from the plane
        along the normal of PCS points (..., 3)."""
        ics = frames.apply(frames.invert(self.pcs_from_ics), frames.check_points(points_pcs))
        dr, dc = self.plane.pixel_spacing_mm
        return np.stack([ics[..., 1] / dr, ics[..., 0] / dc], axis=-1), ics[..., 2]


def reslice(
    volume: Volume,
    plane: Plane,
    *,
    fill_value: float = 0.0,
    order: int = 1,
    slab_samples: int | None = None,
) -> Slice:
    """Sample ``volume`` on an oblique ``plane`` (PCS) by interpolation.

    Parameters
    ----------
    volume : Volume
    plane : Plane
    fill_value : float
        Value of pixels whose sample point lies outside the voxels' extent (centres ± half a
        voxel, indices −0.5 … shape − 0.5: :meth:`Volume.contains_index`, the box
        :mod:`~sunram_lab.imaging.mpr` accepts clicks in). In the half-voxel border beyond the
        outer voxel centres the nearest edge voxel's value is used (no extrapolation).
    order : int
        Spline order for ``scipy.ndimage.map_coordinates`` (1 = trilinear).
    slab_samples : int, optional
        Sample planes averaged across ``plane.thickness_mm``; default ``ceil(thickness /
        (min spacing / 2))`` (1 when the thickness is 0).

    Returns
    -------
    Slice
        ``image`` (rows, columns) float32 and the plane; ``pcs_from_ics``/``pcs_from_pixel``
        give each pixel's PCS position.
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"volume: expected a Volume, got {type(volume).__name__}")
    if not isinstance(plane, Plane):
        raise TypeError(f"plane: expected a Plane, got {type(plane).__name__}")
    rows, cols = plane.matrix
    if slab_samples is None:
        step = volume.spacing_mm.min() / 2
        slab_samples = max(1, math.ceil(plane.thickness_mm / step)) if plane.thickness_mm else 1
    if slab_samples < 1:
        raise ValueError(f"slab_samples: expected ≥ 1, got {slab_samples}")
    offsets = (np.arange(slab_samples) + 0.5) / slab_samples - 0.5
    offsets *= plane.thickness_mm
    # one map: homogeneous pixel (row, col, normal offset) -> fractional voxel index (k, i, j)
    index_from_pixel = np.diag([*(1 / volume.spacing_mm), 1.0]) @ (
        volume.dcs_from_pcs @ plane.pcs_from_pixel_matrix
    )
    rr, cc = np.meshgrid(np.arange(rows, dtype=float), np.arange(cols, dtype=float), indexing="ij")
    acc = np.zeros((rows, cols))
    for off in offsets:
        idx = (
            index_from_pixel[:3, 0, None, None] * rr
            + index_from_pixel[:3, 1, None, None] * cc
            + (index_from_pixel[:3, 2] * off + index_from_pixel[:3, 3])[:, None, None]
        )
        # snap round-off at the edges (a plane through the first voxel centres is inside)
        for a in range(3):
            near = np.abs(idx[a] - np.rint(idx[a])) < 1e-6
            idx[a][near] = np.rint(idx[a][near])
        inside = volume.contains_index(np.moveaxis(idx, 0, -1))
        # the half-voxel border takes the edge voxels' values (clamped, for any spline order)
        clamped = np.clip(idx, 0, (np.array(volume.shape) - 1.0)[:, None, None])
        sample = ndimage.map_coordinates(
            volume.voxels, clamped, order=order, mode="nearest", prefilter=order > 1
        )
        acc += np.where(inside, sample, fill_value)
    return Slice(image=(acc / slab_samples).astype(np.float32), plane=plane)
