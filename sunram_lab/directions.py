"""Unit directions spread evenly over a spherical cap (a Fibonacci spiral): the IK map's cone
of needle directions (II-B.3) and the rays of the marker refinement (the whole sphere)."""

from __future__ import annotations

import numpy as np

__all__ = ["fibonacci_directions"]


def fibonacci_directions(n: int, half_angle_rad: float = np.pi) -> np.ndarray:
    """``n`` unit vectors (n, 3) spread with equal area over the cap of ``half_angle_rad`` about +y.

    The i-th vector sits at cos α_i = 1 − (i + 0.5)/n · (1 − cos half_angle) from +y, at
    azimuth i · golden angle about it; ``half_angle_rad = π`` (the default) covers the sphere.

    >>> d = fibonacci_directions(100, np.radians(45.0))
    >>> d.shape, bool(np.allclose(np.linalg.norm(d, axis=1), 1.0)), bool(d[:, 1].min() > 0.7)
    ((100, 3), True, True)
    """
    if n < 1:
        raise ValueError(f"n: expected a positive number of directions, got {n}")
    if not 0.0 < half_angle_rad <= np.pi:
        raise ValueError(f"half_angle_rad: expected in (0, π], got {half_angle_rad}")
    i = np.arange(n)
    cos_a = 1.0 - (i + 0.5) / n * (1.0 - np.cos(half_angle_rad))
    sin_a = np.sqrt(np.clip(1.0 - cos_a**2, 0.0, None))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([sin_a * np.cos(phi), cos_a, sin_a * np.sin(phi)], axis=1)
