"""How a run is scored (II-G.5, III-5, IV-F), written once: tip errors, the evaluation line,
orthogonal distances and angles.

II-G.5 scores a path against "the manually observed needle position in a 3D evaluation scan
after insertion": the planned tips' (and the segmented tips') mean perpendicular distance from
the line along that needle, with its SD, and the angle between the planned direction and that
line (III-5: 8.81 ± 1.93 mm, 7.48°). ``evaluation_line`` is that line on the twin.
"""

from __future__ import annotations

import numpy as np

from .. import frames
from ..frames import angle_deg

__all__ = [
    "angle_deg",
    "fit_line",
    "orthogonal_distances_mm",
    "tip_error_mm",
    "in_tissue_points",
    "evaluation_line",
    "path_error_mm",
]


def fit_line(points) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares line through points (n ≥ 2, 3): ``(centroid, unit direction)``, the
    direction oriented from the first point towards the last."""
    p = frames.check_points(points, "points")
    if p.ndim != 2 or len(p) < 2:
        raise ValueError(f"points: expected (n ≥ 2, 3), got {p.shape}")
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c)
    d = vt[0]
    if (p[-1] - p[0]) @ d < 0:
        d = -d
    return c, d


def orthogonal_distances_mm(points, line_point, line_direction) -> np.ndarray:
    """Orthogonal distances (n,) of points (n, 3) from a line, mm."""
    p = np.asarray(points, float) - np.asarray(line_point, float)
    d = frames.unit(line_direction, "line_direction")
    return np.linalg.norm(p - np.outer(p @ d, d), axis=1)


def tip_error_mm(tip_rbf_mm, target_rbf_mm) -> float:
    """Euclidean distance of a tip from a target (same frame), mm."""
    return float(np.linalg.norm(np.asarray(tip_rbf_mm, float) - np.asarray(target_rbf_mm, float)))


def in_tissue_points(needle_points_rbf_mm, entry_rbf_mm) -> np.ndarray:
    """The needle's part in tissue: the points of its polyline (base → tip, (n, 3)) whose
    distance from the tip *along the needle* is at most the tip's distance from the entry;
    the last two points when there is no entry (``None``) or fewer than two are inside."""
    pts = frames.check_points(needle_points_rbf_mm, "needle_points_rbf_mm").reshape(-1, 3)
    if entry_rbf_mm is None:
        return pts[-2:]
    dist_from_tip = np.cumsum(np.r_[0, np.linalg.norm(np.diff(pts[::-1], axis=0), axis=1)])
    depth = np.linalg.norm(pts[-1] - np.asarray(entry_rbf_mm, float))
    keep = dist_from_tip[::-1] <= depth + 1e-9
    return pts[keep] if keep.sum() >= 2 else pts[-2:]


def evaluation_line(needle_points_rbf_mm, entry_rbf_mm, to_system=None):
    """II-G.5's evaluation-scan needle: the least-squares line ``(point, unit direction)``
    through the needle's part in tissue (``in_tissue_points``), seen in the system's RBF
    (``to_system``: (4, 4) true RBF -> system RBF, the calibration's error; None: identity).

    Of the two definitions the package had, this keeps ``studies.path_execution``'s (the part in
    tissue cut by arc length from the tip along the needle), not ``studies.closed_loop``'s (cut
    by the projection on the tip direction past the entry): the evaluation scan shows the
    needle itself, deflected or not, from where it enters the tissue, and the arc length follows
    the needle while the projection cuts a bent needle short; it is also the definition the
    ``thesis`` robot error preset was fitted with (8.81 mm, 7.48°), so III-5's numbers stand.
    """
    pts = in_tissue_points(needle_points_rbf_mm, entry_rbf_mm)
    if to_system is not None:
        pts = frames.apply(frames.check_transform(to_system), pts)
    return fit_line(pts)


def path_error_mm(planned_tips_rbf_mm, line) -> float:
    """II-G.5's path error: mean orthogonal distance of the planned insertion tips (n, 3) from
    the evaluation line ``(point, direction)``, mm."""
    return float(orthogonal_distances_mm(planned_tips_rbf_mm, *line).mean())
