"""The real-time scan plane that holds the needle in-plane (thesis II-F, eq. 23-24).

From a joint configuration, FK gives the needle tip and direction in RBF (eq. 1-7); the
calibration ``rbf_from_pcs`` (II-C, eq. 16 followed by eq. 23) takes them to PCS, the scanner's
patient frame (DICOM LPS), where the scanner is told where to image.

The slice
---------
A plane that contains the needle axis contains the tip and every point behind it, in
particular the needle's entry into tissue (its *base*, eq. 24), as long as the needle is
straight. One degree of freedom is left: the rotation of the plane about the needle. The rule
here: **the plane through the needle whose normal is closest to a scanner axis** — by default
the sagittal normal (PCS +x, L), i.e. of all planes through the needle the one nearest the
scanner's sagittal plane. The normal is the part of the preferred axis perpendicular to the
needle, ``n = (e − (e·d)d) / |e − (e·d)d|``. With the robot in the bore as in the lab (RBF up
is PCS posterior), the sagittal choice keeps the needle's vertical plane in view, where the
Sunram 7's largest errors lie (J3/J4 sag: III-5, IV-E). When the needle is within 1° of the
preferred axis the next one (sagittal → coronal → axial) is used.

Access-i conventions: the slice position is the *slice-group centre* (the centre of the field of
view, not DICOM's first pixel), orientation by (normal, phase, read) with ``phase = normal ×
read``; here ``read`` runs along the needle (tip − base), so the needle is a horizontal line
in the image with its tip at the centre and the shaft towards column 0.

Frames
------
- **ICS** (2D slice, mm), as in ``imaging.reslice``: pixel (row, col) sits at ICS
  ``(col·Δc, row·Δr, 0)``, origin at pixel (0, 0) (DICOM's ImagePositionPatient), so
  ``pcs_from_ics = [read, phase, normal | p00]`` (right-handed).
- **PCS**: DICOM/Siemens patient LPS. **RAS** (OpenIGTLink, 3D Slicer) only through
  ``frames.ras_from_lps``.
- Siemens Access-i calls the scanner's *device* frame "DCS"; that is not the thesis's DCS (the
  volume array frame of eq. 23). In this package the Siemens frame is ``scanner_device``.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from .. import frames
from ..errors import FeedbackError
from ..imaging.reslice import Plane
from ..robot.kinematics import forward
from ..robot.model import SUNRAM7, RobotModel

__all__ = [
    "ScanPlane",
    "SliceSettings",
    "scan_plane",
    "plane_through_needle",
    "PREFERRED_AXES_PCS",
]

#: Scanner axes in PCS (LPS) a plane's normal may be chosen closest to.
PREFERRED_AXES_PCS = {
    "sagittal": np.array([1.0, 0.0, 0.0]),
    "coronal": np.array([0.0, 1.0, 0.0]),
    "axial": np.array([0.0, 0.0, 1.0]),
}
_FALLBACK = {"sagittal": "coronal", "coronal": "axial", "axial": "sagittal"}
_PARALLEL_SIN = np.sin(np.radians(1.0))
_ORTHO_TOL = 1e-6


def _xyz(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _sag_cor_tra(v) -> dict:
    """A PCS (LPS) vector in Access-i's naming: sag = x (L), cor = y (P), tra = z (H)."""
    return {"sag": float(v[0]), "cor": float(v[1]), "tra": float(v[2])}


@dataclasses.dataclass(frozen=True, eq=False)
class ScanPlane:
    """One real-time slice in PCS (LPS), Access-i style.

    Attributes
    ----------
    centre_pcs_mm : (3,) PCS mm, the slice-group centre (centre of the field of view).
    read : (3,) unit PCS direction of increasing column (along the needle, tip − base).
    phase : (3,) unit PCS direction of increasing row, ``phase = normal × read``.
    normal : (3,) unit PCS slice normal, ``normal = read × phase``.
    pixel_spacing_mm : (2,) mm, (Δrow, Δcol) (DICOM PixelSpacing order).
    shape : (rows, columns).
    thickness_mm : slice thickness, mm (the real-time slab).

    Examples
    --------
    >>> p = ScanPlane([0, 0, 0], read=[0, 0, -1], phase=[0, 1, 0], normal=[1, 0, 0],
    ...               pixel_spacing_mm=(1.0, 1.0), shape=(4, 4))
    >>> p.pcs_from_pixel([1.5, 1.5]).tolist()
    [0.0, 0.0, 0.0]
    """

    centre_pcs_mm: np.ndarray
    read: np.ndarray
    phase: np.ndarray
    normal: np.ndarray
    pixel_spacing_mm: np.ndarray
    shape: tuple[int, int]
    thickness_mm: float = 5.0

    def __post_init__(self):
        c = np.asarray(self.centre_pcs_mm, dtype=float)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise FeedbackError(f"centre_pcs_mm: expected a finite (3,) PCS point, got {c!r}")
        read, phase, normal = (
            frames.unit(v, n, FeedbackError, shape=(3,))
            for v, n in ((self.read, "read"), (self.phase, "phase"), (self.normal, "normal"))
        )
        if abs(read @ phase) > _ORTHO_TOL or np.linalg.norm(np.cross(normal, read) - phase) > 1e-6:
            raise FeedbackError(
                "read, phase, normal: expected an orthonormal right-handed set with phase = "
                f"normal × read, got read·phase = {read @ phase:.3g}, "
                f"|normal × read − phase| = {np.linalg.norm(np.cross(normal, read) - phase):.3g}; "
                "build the plane with plane_through_needle"
            )
        sp = np.asarray(self.pixel_spacing_mm, dtype=float)
        if sp.shape != (2,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
            raise FeedbackError(f"pixel_spacing_mm: expected 2 positive mm (Δrow, Δcol), got {sp}")
        shape = tuple(int(s) for s in np.asarray(self.shape).reshape(-1))
        if len(shape) != 2 or min(shape) < 1:
            raise FeedbackError(f"shape: expected (rows, columns) ≥ 1, got {self.shape}")
        if not self.thickness_mm >= 0:
            raise FeedbackError(f"thickness_mm: expected ≥ 0 mm, got {self.thickness_mm}")
        for name, v in (
            ("centre_pcs_mm", c),
            ("read", read),
            ("phase", phase),
            ("normal", normal),
            ("pixel_spacing_mm", sp),
        ):
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "thickness_mm", float(self.thickness_mm))

    # ------------------------------------------------------------------ geometry

    @property
    def fov_mm(self) -> np.ndarray:
        """(2,) mm, (rows·Δr, columns·Δc)."""
        return self.pixel_spacing_mm * np.asarray(self.shape)

    @functools.cached_property
    def pcs_from_ics(self) -> np.ndarray:
        """(4, 4): ICS mm ``(col·Δc, row·Δr, normal offset)`` -> PCS mm (columns read, phase,
        normal; translation the centre of pixel (0, 0)). Read-only, computed once per plane
        (the plane is frozen; every pixel mapping uses it)."""
        dr, dc = self.pixel_spacing_mm
        rows, cols = self.shape
        p00 = (
            self.centre_pcs_mm - (cols - 1) / 2 * dc * self.read - (rows - 1) / 2 * dr * self.phase
        )
        m = frames.make_transform(np.stack([self.read, self.phase, self.normal], 1), p00)
        m.setflags(write=False)
        return m

    @functools.cached_property
    def ics_from_pcs(self) -> np.ndarray:
        """(4, 4) the inverse of ``pcs_from_ics`` (rigid); read-only, computed once."""
        m = frames.invert(self.pcs_from_ics)
        m.setflags(write=False)
        return m

    def rbf_from_ics(self, rbf_from_pcs) -> np.ndarray:
        """(4, 4): ICS mm -> RBF mm through the calibration ``rbf_from_pcs``."""
        return frames.check_transform(rbf_from_pcs, "rbf_from_pcs") @ self.pcs_from_ics

    def ics_mm_from_pixel(self, rc) -> np.ndarray:
        """ICS mm (..., 3) of fractional pixels (row, col) (..., 2) (z = 0)."""
        rc = _check_rc(rc)
        dr, dc = self.pixel_spacing_mm
        return np.stack([rc[..., 1] * dc, rc[..., 0] * dr, np.zeros(rc.shape[:-1])], axis=-1)

    def pixel_from_ics_mm(self, points_ics) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (row, col) (..., 2) and normal offset mm (...) of ICS points (..., 3)."""
        p = frames.check_points(points_ics, "points_ics")
        dr, dc = self.pixel_spacing_mm
        return np.stack([p[..., 1] / dr, p[..., 0] / dc], axis=-1), p[..., 2]

    def pcs_from_pixel(self, rc) -> np.ndarray:
        """PCS mm (..., 3) of fractional pixels (row, col) (..., 2)."""
        return frames.apply(self.pcs_from_ics, self.ics_mm_from_pixel(rc))

    def pixel_from_pcs(self, points_pcs) -> tuple[np.ndarray, np.ndarray]:
        """``(rc, offset_mm)``: fractional (row, col) (..., 2) of the projection of PCS points
        (..., 3) into the plane, and their signed distance from it along ``normal`` (...)."""
        ics = frames.apply(self.ics_from_pcs, frames.check_points(points_pcs, "points_pcs"))
        return self.pixel_from_ics_mm(ics)

    def rbf_from_pixel(self, rc, rbf_from_pcs) -> np.ndarray:
        """RBF mm (..., 3) of fractional pixels (row, col) (..., 2)."""
        return frames.apply(rbf_from_pcs, self.pcs_from_pixel(rc))

    def pixel_from_rbf(self, points_rbf, rbf_from_pcs) -> tuple[np.ndarray, np.ndarray]:
        """``(rc, offset_mm)`` of RBF points (..., 3) (see ``pixel_from_pcs``)."""
        pcs = frames.apply(frames.invert(rbf_from_pcs), frames.check_points(points_rbf))
        return self.pixel_from_pcs(pcs)

    def pixel_grid_pcs(self) -> np.ndarray:
        """(rows, cols, 3) PCS mm of every pixel centre."""
        rows, cols = self.shape
        rr, cc = np.meshgrid(
            np.arange(rows, dtype=float), np.arange(cols, dtype=float), indexing="ij"
        )
        return self.pcs_from_pixel(np.stack([rr, cc], axis=-1))

    def as_reslice_plane(self) -> Plane:
        """The same slice as an ``imaging.reslice.Plane`` (to sample a 3D volume)."""
        return Plane(
            self.centre_pcs_mm, self.read, self.phase, self.fov_mm, self.shape, self.thickness_mm
        )

    # ------------------------------------------------------------------ encodings

    def accessi_slice_group(self, scanner_device_from_pcs=None) -> dict:
        """Access-i's slice-group encoding: the centre and (normal, phase, read) in PCS.

        Vectors use Access-i's names ``sag, cor, tra`` for PCS (LPS) x, y, z. With
        ``scanner_device_from_pcs`` (4, 4), the position is also given in the scanner's device
        frame (Siemens' "DCS", keys ``x, y, z``), the frame the public client sets positions in.

        Returns
        -------
        dict with ``position_pcs``, ``normal``, ``phase``, ``read`` (and ``position_scanner_
        device``), plus ``fov_mm`` (phase, read) and ``matrix`` (rows, columns).
        """
        out = {
            "position_pcs": _sag_cor_tra(self.centre_pcs_mm),
            "normal": _sag_cor_tra(self.normal),
            "phase": _sag_cor_tra(self.phase),
            "read": _sag_cor_tra(self.read),
            "fov_mm": [float(v) for v in self.fov_mm],
            "matrix": [int(v) for v in self.shape],
            "thickness_mm": self.thickness_mm,
        }
        if scanner_device_from_pcs is not None:
            t = frames.check_transform(scanner_device_from_pcs, "scanner_device_from_pcs")
            out["position_scanner_device"] = _xyz(frames.apply(t, self.centre_pcs_mm))
        return out

    @classmethod
    def from_accessi_slice_group(cls, group: dict) -> ScanPlane:
        """The plane of an ``accessi_slice_group`` dict (PCS position and vectors)."""
        try:
            vec = {
                k: np.array([group[k]["sag"], group[k]["cor"], group[k]["tra"]], dtype=float)
                for k in ("position_pcs", "normal", "phase", "read")
            }
            fov = np.asarray(group["fov_mm"], dtype=float)
            matrix = tuple(int(v) for v in group["matrix"])
        except (KeyError, TypeError, ValueError) as err:
            raise FeedbackError(
                "Access-i slice group: expected position_pcs, normal, phase, read (each with "
                f"sag, cor, tra), fov_mm and matrix; got keys {sorted(group)}: {err}"
            ) from err
        return cls(
            vec["position_pcs"],
            vec["read"],
            vec["phase"],
            vec["normal"],
            fov / np.asarray(matrix),
            matrix,
            float(group.get("thickness_mm", 5.0)),
        )

    def igtl_plane_transform(self) -> np.ndarray:
        """The OpenIGTLink PLANE TRANSFORM (4, 4) in RAS: columns (read, phase, normal) and
        the slice centre, each converted with ``frames.ras_from_lps`` (as 3D Slicer's MRI-robot
        bridges send a scan plane)."""
        rot = np.stack([frames.ras_from_lps(v) for v in (self.read, self.phase, self.normal)], 1)
        return frames.make_transform(rot, frames.ras_from_lps(self.centre_pcs_mm))

    @classmethod
    def from_igtl_plane_transform(
        cls, ras_matrix, pixel_spacing_mm, shape, thickness_mm: float = 5.0
    ) -> ScanPlane:
        """The plane of a PLANE TRANSFORM (4, 4) in RAS (inverse of ``igtl_plane_transform``)."""
        m = frames.check_transform(ras_matrix, "ras_matrix")
        read, phase, normal = (frames.lps_from_ras(m[:3, i]) for i in range(3))
        return cls(
            frames.lps_from_ras(m[:3, 3]),
            read,
            phase,
            normal,
            pixel_spacing_mm,
            shape,
            thickness_mm,
        )


def _check_rc(rc) -> np.ndarray:
    a = np.asarray(rc, dtype=float)
    if a.ndim == 0 or a.shape[-1] != 2:
        raise FeedbackError(f"rc: expected fractional pixels (..., 2) = (row, col), got {a.shape}")
    return a


def plane_through_needle(
    tip_pcs_mm,
    direction_pcs,
    *,
    prefer: str = "sagittal",
    fov_mm=(300.0, 300.0),
    matrix=(256, 256),
    thickness_mm: float = 5.0,
    centre_offset_mm: float = 0.0,
) -> ScanPlane:
    """The slice through a needle in PCS by the module's rule (normal nearest ``prefer``).

    Parameters
    ----------
    tip_pcs_mm : (3,) needle tip, PCS mm.
    direction_pcs : (3,) needle direction (base -> tip), PCS; normalised here.
    prefer : "sagittal", "coronal" or "axial": the scanner plane the slice is turned towards.
    fov_mm : (rows·Δr, columns·Δc) = (phase FOV, read FOV), mm.
    matrix : (rows, columns).
    thickness_mm : slice thickness, mm.
    centre_offset_mm : the slice-group centre sits this far from the tip along the needle
        (negative: behind the tip, towards the base).
    """
    if prefer not in PREFERRED_AXES_PCS:
        raise FeedbackError(f"prefer: expected one of {sorted(PREFERRED_AXES_PCS)}, got {prefer!r}")
    tip = np.asarray(tip_pcs_mm, dtype=float)
    d = frames.unit(direction_pcs, "direction_pcs", FeedbackError, shape=(3,))
    axis = prefer
    e = PREFERRED_AXES_PCS[axis]
    if np.linalg.norm(np.cross(e, d)) < _PARALLEL_SIN:
        axis = _FALLBACK[axis]
        e = PREFERRED_AXES_PCS[axis]
    n = e - (e @ d) * d
    n /= np.linalg.norm(n)
    phase = np.cross(n, d)  # Access-i: phase = normal × read
    fov = np.asarray(fov_mm, dtype=float)
    mat = tuple(int(v) for v in matrix)
    if fov.shape != (2,) or np.any(fov <= 0) or len(mat) != 2:
        raise FeedbackError(f"fov_mm, matrix: expected 2 positive values each, got {fov}, {mat}")
    return ScanPlane(
        tip + centre_offset_mm * d, d, phase, n, fov / np.asarray(mat), mat, thickness_mm
    )


def scan_plane(
    q,
    rbf_from_pcs,
    *,
    model: RobotModel = SUNRAM7,
    fov_mm=(300.0, 300.0),
    matrix=(256, 256),
    prefer: str = "sagittal",
    thickness_mm: float = 5.0,
    centre_offset_mm: float = 0.0,
) -> ScanPlane:
    """The slice that holds the needle of configuration ``q`` in-plane (II-F).

    FK gives the tip and needle direction in RBF (eq. 1-7); ``pcs_from_rbf`` (the inverse of
    the calibration, eq. 16 and 23) takes them to PCS; ``plane_through_needle`` turns the
    plane about the needle towards ``prefer`` and centres it on the tip.

    Parameters
    ----------
    q : (5,) joint configuration, rad/mm.
    rbf_from_pcs : (4, 4) PCS (LPS) mm -> RBF mm, the calibration.

    Returns
    -------
    ScanPlane

    Examples
    --------
    >>> import numpy as np
    >>> plane = scan_plane([0, 0, 0, 0, 0], np.eye(4))
    >>> plane.read.tolist(), plane.normal.tolist()
    ([0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (5,) or not np.all(np.isfinite(q)):
        raise FeedbackError(f"q: expected one finite configuration (5,) rad/mm, got {q!r}")
    t = frames.check_transform(rbf_from_pcs, "rbf_from_pcs")
    tip_rbf, dir_rbf = forward(q, model)
    pcs_from_rbf = frames.invert(t)
    tip_pcs = frames.apply(pcs_from_rbf, tip_rbf)
    dir_pcs = frames.apply_direction(pcs_from_rbf, dir_rbf)
    return plane_through_needle(
        tip_pcs,
        dir_pcs,
        prefer=prefer,
        fov_mm=fov_mm,
        matrix=matrix,
        thickness_mm=thickness_mm,
        centre_offset_mm=centre_offset_mm,
    )


@dataclasses.dataclass(frozen=True)
class SliceSettings:
    """The real-time slice's geometry: the one settings class for it (the loop, the session,
    the studies and the scanner links all take this).

    Attributes
    ----------
    prefer : "sagittal", "coronal" or "axial": the scanner plane the slice is turned towards
        (``plane_through_needle``'s rule; the loop's ``plane_orientation="pitch"`` turns it
        about the needle instead).
    fov_mm : (phase FOV, read FOV), mm (square for Access-i).
    matrix : (rows, columns).
    thickness_mm : slice thickness, mm.
    centre_offset_mm : the slice-group centre this far from the tip along the needle, mm.

    >>> SliceSettings().keywords()["matrix"]
    (256, 256)
    >>> SliceSettings.of({"fov_mm": (200, 200), "model": 1})
    Traceback (most recent call last):
    ...
    sunram_lab.errors.FeedbackError: slice settings: unknown keys ['model']; the slice takes only ['prefer', 'fov_mm', 'matrix', 'thickness_mm', 'centre_offset_mm'] (SliceSettings)
    """

    prefer: str = "sagittal"
    fov_mm: tuple = (300.0, 300.0)
    matrix: tuple = (256, 256)
    thickness_mm: float = 5.0
    centre_offset_mm: float = 0.0

    def __post_init__(self):
        if self.prefer not in PREFERRED_AXES_PCS:
            raise FeedbackError(
                f"SliceSettings.prefer: expected one of {sorted(PREFERRED_AXES_PCS)}, "
                f"got {self.prefer!r}"
            )
        fov = tuple(float(v) for v in np.ravel(self.fov_mm))
        mat = tuple(int(v) for v in np.ravel(self.matrix))
        if len(fov) != 2 or len(mat) != 2 or min(fov) <= 0 or min(mat) <= 0:
            raise FeedbackError(
                f"SliceSettings: fov_mm and matrix take 2 positive values each, got "
                f"{self.fov_mm!r}, {self.matrix!r}"
            )
        if not (np.isfinite(self.thickness_mm) and self.thickness_mm > 0):
            raise FeedbackError(
                f"SliceSettings.thickness_mm: expected a finite value > 0, got {self.thickness_mm!r}"
            )
        object.__setattr__(self, "fov_mm", fov)
        object.__setattr__(self, "matrix", mat)
        object.__setattr__(self, "thickness_mm", float(self.thickness_mm))
        object.__setattr__(self, "centre_offset_mm", float(self.centre_offset_mm))

    @classmethod
    def of(cls, value) -> SliceSettings:
        """``value`` as ``SliceSettings``: itself, None (the defaults) or a dict of its fields
        (an unknown key is refused, naming it)."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            names = [f.name for f in dataclasses.fields(cls)]
            unknown = sorted(set(value) - set(names))
            if unknown:
                raise FeedbackError(
                    f"slice settings: unknown keys {unknown}; the slice takes only {names} "
                    "(SliceSettings)"
                )
            return cls(**value)
        raise FeedbackError(
            f"slice settings: expected SliceSettings, a dict or None, got {type(value).__name__}"
        )

    def keywords(self) -> dict:
        """The keywords of ``plane_through_needle`` / ``scan_plane``."""
        return dataclasses.asdict(self)
