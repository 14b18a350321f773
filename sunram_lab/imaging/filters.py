"""Generic image steps on voxel arrays: Gaussian smoothing in mm, Otsu's threshold.

Marker detection (II-C.1 steps 1-2) and the breast mask of the planner both use them.
"""

from __future__ import annotations

import numpy as np
import scipy.ndimage as ndi

__all__ = ["smooth", "otsu_threshold"]


def smooth(voxels, spacing_mm, sigma_mm: float) -> np.ndarray:
    """Gaussian filter (step 1) with σ given in mm, so anisotropic voxels are handled.

    Returns float32 (K, I, J).
    """
    sigma_vox = float(sigma_mm) / np.asarray(spacing_mm, dtype=float)
    return ndi.gaussian_filter(np.asarray(voxels, dtype=np.float32), sigma_vox, mode="nearest")


def otsu_threshold(values, bins: int = 256) -> float:
    """Otsu's threshold [29]: the level maximising the between-class variance.

    Parameters
    ----------
    values : array of intensities (any shape).
    bins : histogram bins.

    Returns the threshold (intensity units); voxels ``> threshold`` are foreground.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    lo, hi = float(v.min()), float(v.max())
    if hi <= lo:
        return lo
    hist, edges = np.histogram(v, bins=bins, range=(lo, hi))
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centres)
    mean0 = m0 / np.maximum(w0, 1)
    mean1 = (m0[-1] - m0) / np.maximum(w1, 1)
    between = w0 * w1 * (mean0 - mean1) ** 2
    return float(edges[1:][int(np.argmax(between[:-1]))])
