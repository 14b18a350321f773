"""Experiment III-1 (Fig. 9-10): the workspace maps and the thesis's readings of them.

The maps themselves (eq. 10 Monte Carlo quality, the IK quality map) are methods of
``sunram_lab.robot.workspace``; this module holds what III-1 measures on them: the share of
samples in the centre region (17.78 %), the voxel count under each reading of the grid origin,
and the IK map under each reading of the "cone of 90°".
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from ..robot.model import SUNRAM7, RobotModel
from ..robot.workspace import VoxelGrid, WorkspaceSettings, ik_quality_map, monte_carlo_map

__all__ = ["CENTRE_REGION_MM", "share_in_box", "grid_origin_readings", "ik_cone_readings"]

#: III-1's centre region p = ([−40, 40], [0, 75], [20, 75]) mm in RBF, as (3, 2) bounds.
CENTRE_REGION_MM = np.array([[-40.0, 40.0], [0.0, 75.0], [20.0, 75.0]])


def share_in_box(points_mm, box_mm=CENTRE_REGION_MM) -> float:
    """Fraction of points (n, 3) inside an axis-aligned box (3, 2) (III-1's centre region)."""
    p = np.asarray(points_mm, float)
    box = np.asarray(box_mm, float)
    inside = np.all((p >= box[:, 0]) & (p <= box[:, 1]), axis=1)
    return float(inside.mean())


def grid_origin_readings(
    seeds, settings: WorkspaceSettings = WorkspaceSettings(), model: RobotModel = SUNRAM7
):
    """Voxel count and centre-region share of the Monte Carlo map for each seed and each
    reading of the grid origin ("rbf", "samples"): one row per (reading, seed)."""
    rows = []
    for seed in seeds:
        for origin in ("rbf", "samples"):
            grid, tips = monte_carlo_map(
                np.random.default_rng(seed),
                dataclasses.replace(settings, grid_origin=origin),
                model,
            )
            rows.append(
                {
                    "grid_origin": origin,
                    "seed": seed,
                    "voxels": len(grid),
                    "centre share (%)": 100 * share_in_box(tips),
                }
            )
    return pd.DataFrame(rows)


def ik_cone_readings(
    mc_grid: VoxelGrid,
    settings: WorkspaceSettings = WorkspaceSettings(),
    half_angles_deg=(45.0, 90.0),
    normalisations=("max", "n_directions"),
    model: RobotModel = SUNRAM7,
):
    """The IK map under each reading of the "cone of 90°" and of its normalisation.

    Returns
    -------
    table : pandas DataFrame, one row per reading: voxels and volume reachable from any
        direction, the best voxel's count, voxels at or above the opaque threshold, and their
        overlap with the Monte Carlo map's (Jaccard, and the share inside it) — IV-A's
        "significant overlap" is the only statement the thesis makes about this map.
    maps : dict (half_angle_deg, normalisation) -> VoxelGrid
    """
    mc_opaque = mc_grid.quality >= settings.opaque_threshold
    rows, maps = [], {}
    for half_angle_deg in half_angles_deg:
        for norm in normalisations:
            s = dataclasses.replace(
                settings, cone_half_angle_rad=np.radians(half_angle_deg), ik_normalisation=norm
            )
            ik = ik_quality_map(mc_grid, s, model)
            maps[(half_angle_deg, norm)] = ik
            opaque = ik.quality >= settings.opaque_threshold
            reachable = ik.counts > 0
            rows.append(
                {
                    "cone half-angle (°)": half_angle_deg,
                    "normalisation": norm,
                    "voxels reachable from any direction": int(reachable.sum()),
                    "volume reachable from any direction (L)": reachable.sum()
                    * settings.voxel_mm**3
                    / 1e6,
                    f"best voxel (of {settings.n_directions})": int(ik.counts.max()),
                    f"voxels >= {settings.opaque_threshold:g}": int(opaque.sum()),
                    "overlap with MC (Jaccard)": (mc_opaque & opaque).sum()
                    / max((mc_opaque | opaque).sum(), 1),
                    "IK opaque inside MC opaque": (mc_opaque & opaque).sum() / max(opaque.sum(), 1),
                }
            )
    return pd.DataFrame(rows), maps
