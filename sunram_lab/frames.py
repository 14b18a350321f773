"""4x4 homogeneous transforms, named ``<to>_from_<from>`` so chains read right to left.

Frames (thesis II-A): DCS (volume array, mm), PCS (scanner patient frame, DICOM LPS),
ICS (2D slice pixels), RBF (robot base), TCP (needle tip). 3D Slicer and OpenIGTLink use
RAS; the LPS <-> RAS flip lives here and nowhere else.

Every function takes leading axes: points ``(..., 3)``, transforms ``(..., 4, 4)``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "check_points",
    "check_transform",
    "unit",
    "angle_deg",
    "make_transform",
    "invert",
    "apply",
    "apply_direction",
    "ras_from_lps",
    "lps_from_ras",
]

#: LPS <-> RAS: x and y negated (DICOM/Siemens are LPS; Slicer, OpenIGTLink are RAS).
RAS_FROM_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


def check_points(points, name: str = "points") -> np.ndarray:
    """Return ``points`` as a float64 array of shape (..., 3); raise ValueError otherwise."""
    arr = np.asarray(points, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf; pass finite values")
    return arr


def check_transform(transform, name: str = "transform") -> np.ndarray:
    """Return ``transform`` as float64 (..., 4, 4) with a last row (0, 0, 0, 1)."""
    arr = np.asarray(transform, dtype=float)
    if arr.ndim < 2 or arr.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected shape (..., 4, 4), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf")
    if not np.allclose(arr[..., 3, :], [0.0, 0.0, 0.0, 1.0], atol=1e-12):
        raise ValueError(f"{name}: last row must be (0, 0, 0, 1), got {arr[..., 3, :]}")
    return arr


def unit(vectors, name: str = "direction", error: type[Exception] = ValueError, shape=None):
    """``vectors`` (..., 3) scaled to unit length (the package's one ``unit``).

    ``error`` is the exception raised for a bad vector (non-finite, wrong ``shape`` when one is
    asked, zero length): each layer passes its own (``PlanningError``, ``FeedbackError``, ...).

    >>> unit([0.0, 3.0, 4.0]).tolist()
    [0.0, 0.6, 0.8]
    """
    try:
        v = check_points(vectors, name)
    except ValueError as err:
        raise error(str(err)) from None
    if shape is not None and v.shape != tuple(shape):
        raise error(f"{name}: expected a {tuple(shape)} vector, got shape {v.shape}")
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise error(
            f"{name}: expected a non-zero direction, got one of zero length; pass a non-zero "
            "direction vector"
        )
    return v / norm


def angle_deg(direction_a, direction_b) -> np.ndarray:
    """Angle (...) in degrees between directions (..., 3) of any non-zero length: the package's
    one ``angle_deg``, atan2(|a × b|, a · b), accurate at every angle (arccos of the dot
    product loses digits near 0° and 180°, where its slope is unbounded).

    >>> round(float(angle_deg([1.0, 0.0, 0.0], [1.0, 1.0, 0.0])), 6)
    45.0
    """
    a, b = unit(direction_a, "direction_a"), unit(direction_b, "direction_b")
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def make_transform(rotation=None, translation=None) -> np.ndarray:
    """Build (..., 4, 4) from a (..., 3, 3) linear part and a (..., 3) translation."""
    rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=float)
    translation = np.zeros(3) if translation is None else np.asarray(translation, dtype=float)
    batch = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    out = np.zeros(batch + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def invert(transform) -> np.ndarray:
    """Inverse of an affine (..., 4, 4) transform (rigid, similarity or general)."""
    t = np.asarray(transform, dtype=float)
    linear_inv = np.linalg.inv(t[..., :3, :3])
    return make_transform(linear_inv, -np.einsum("...ij,...j->...i", linear_inv, t[..., :3, 3]))


def apply(b_from_a, points_a) -> np.ndarray:
    """Map points (..., 3) in frame a to frame b with ``b_from_a`` (4, 4) or (..., 4, 4)."""
    t = np.asarray(b_from_a, dtype=float)
    p = np.asarray(points_a, dtype=float)
    return np.einsum("...ij,...j->...i", t[..., :3, :3], p) + t[..., :3, 3]


def apply_direction(b_from_a, directions_a) -> np.ndarray:
    """Map direction vectors (..., 3) with the linear part only, renormalised to unit length."""
    t = np.asarray(b_from_a, dtype=float)
    d = np.einsum("...ij,...j->...i", t[..., :3, :3], np.asarray(directions_a, dtype=float))
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def ras_from_lps(points_lps) -> np.ndarray:
    """LPS (DICOM) points to RAS (Slicer, OpenIGTLink): negate x and y."""
    return np.asarray(points_lps, dtype=float) * np.array([-1.0, -1.0, 1.0])


def lps_from_ras(points_ras) -> np.ndarray:
    """RAS points to LPS: negate x and y (the flip is its own inverse)."""
    return ras_from_lps(points_ras)
