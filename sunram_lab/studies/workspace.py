"""Experiment III-1 (Fig. 9-10): the workspace maps and the thesis's readings of them.

The maps themselves (eq. 10 Monte Carlo quality, the IK quality map) are methods of
``sunram_lab.robot.workspace``; this module holds what III-1 measures on them: the share of
samples in the centre region (17.78 %), the voxel count under each reading of the grid origin,
and the IK map under each reading of the "cone of 90°", with the experiment's settings
(``WorkspaceStudySettings``: the maps' ``WorkspaceSettings``, the seeds, the region, the readings).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from .. import thesis
from ..report import Comparison
from ..robot.model import SUNRAM7, RobotModel
from ..robot.workspace import VoxelGrid, WorkspaceSettings, ik_quality_map, monte_carlo_map

__all__ = [
    "CENTRE_REGION_MM",
    "WorkspaceStudySettings",
    "monte_carlo",
    "share_in_box",
    "workspace_numbers",
    "grid_origin_readings",
    "ik_cone_readings",
    "ik_comparisons",
]

#: III-1's centre region p = ([−40, 40], [0, 75], [20, 75]) mm in RBF, as (3, 2) bounds.
CENTRE_REGION_MM = np.array([[-40.0, 40.0], [0.0, 75.0], [20.0, 75.0]])


@dataclasses.dataclass(frozen=True)
class WorkspaceStudySettings:
    """III-1's measurements on the maps (defaults: the thesis's, and notebook 01's seeds).

    Attributes
    ----------
    maps : the maps' own settings (``robot.workspace.WorkspaceSettings``: II-B.3's 100,000
        samples, 10 mm voxels and 100 IK directions, III-1's opaque threshold 0.4).
    seed : seed of the Monte Carlo map the numbers are read from (``monte_carlo``).
    n_seeds_spread : seeds of the spread of the voxel count and centre share over seeds
        (``grid_origin_readings``).
    first_spread_seed : the first of those seeds (``spread_seeds``).
    centre_region_mm : III-1's centre region ([−40, 40], [0, 75], [20, 75]) mm in RBF, as (3, 2)
        bounds (``CENTRE_REGION_MM``).
    cone_half_angles_deg : the readings of the "cone of 90°" (``ik_cone_readings``): a 90° apex
        (45° half-angle) and a 90° half-angle (a hemisphere).
    ik_normalisations : the readings of the IK map's normalisation (``ik_cone_readings``,
        ``WorkspaceSettings.ik_normalisation``).
    """

    maps: WorkspaceSettings = WorkspaceSettings()
    seed: int = 7
    n_seeds_spread: int = 10
    first_spread_seed: int = 1000
    centre_region_mm: tuple = tuple(tuple(b) for b in CENTRE_REGION_MM.tolist())
    cone_half_angles_deg: tuple = (45.0, 90.0)
    ik_normalisations: tuple = ("max", "n_directions")

    def __post_init__(self):
        if np.shape(self.centre_region_mm) != (3, 2):
            raise ValueError(
                f"centre_region_mm: expected (3, 2) bounds, got {self.centre_region_mm}"
            )
        if self.n_seeds_spread < 0:
            raise ValueError("n_seeds_spread must not be negative")

    @property
    def spread_seeds(self) -> range:
        """The seeds of ``grid_origin_readings``: ``n_seeds_spread`` from ``first_spread_seed``."""
        return range(self.first_spread_seed, self.first_spread_seed + self.n_seeds_spread)


def monte_carlo(
    settings: WorkspaceStudySettings = WorkspaceStudySettings(),  # noqa: B008 (frozen)
    model: RobotModel = SUNRAM7,
):
    """The Monte Carlo map III-1 reads its numbers from (``robot.workspace.monte_carlo_map``
    seeded ``settings.seed``): ``(VoxelGrid, tips (n, 3))``."""
    return monte_carlo_map(np.random.default_rng(settings.seed), settings.maps, model)


def share_in_box(points_mm, box_mm=CENTRE_REGION_MM) -> float:
    """Fraction of points (n, 3) inside an axis-aligned box (3, 2) (III-1's centre region)."""
    p = np.asarray(points_mm, float)
    box = np.asarray(box_mm, float)
    inside = np.all((p >= box[:, 0]) & (p <= box[:, 1]), axis=1)
    return float(inside.mean())


#: III-1's 4.1 L is not a result of its own analysis: why the volume numbers cannot reproduce
_VOLUME_REASON = "the thesis's own 5,100 voxels of 10 mm make 5.1 L; its 4.1 L is cited from [22]"


def workspace_numbers(
    mc_grid: VoxelGrid,
    mc_tips,
    settings: WorkspaceStudySettings = WorkspaceStudySettings(),  # noqa: B008 (frozen)
):
    """III-1's numbers of the Monte Carlo map beside ours (centre share, voxels, volumes).

    Parameters
    ----------
    mc_grid, mc_tips : the map and its sampled tips (``monte_carlo``).
    settings : ``WorkspaceStudySettings``: the centre region, the number of samples.

    Returns
    -------
    table : pandas DataFrame indexed by quantity: ``thesis``, ``ours`` (rounded to 3 digits).
    comparisons : list of ``report.Comparison``, one per row: the centre-region share (±0.5 %),
        its sample count (±500) and the voxel count (±60, the spread over seeds and grid
        origins) reproduce; the box's volume is III-1's printed box (by construction); the
        workspace volume and the box's share of it are not reproducible (``_VOLUME_REASON``).
    """
    box = np.asarray(settings.centre_region_mm, float)
    centre_share = 100 * share_in_box(mc_tips, box)
    box_volume_l = float(np.prod(np.diff(box, axis=1))) / 1e6
    rows = [  # quantity, thesis key, ours, unit, verdict and its tolerance or reason
        ("centre-region share (%)", "workspace_centre_share", centre_share, "%",
         dict(verdict="reproduced", tolerance=0.5)),
        ("samples in centre region", "workspace_centre_count",
         int(round(centre_share * settings.maps.n_samples / 100)), "samples",
         dict(verdict="reproduced", tolerance=500)),
        ("voxels", "workspace_voxels", len(mc_grid), "voxels",
         dict(verdict="reproduced", tolerance=60)),
        ("workspace volume (L)", "workspace_volume", mc_grid.volume_l, "L",
         dict(verdict="not reproducible", reason=_VOLUME_REASON)),
        ("centre region volume (L)", "workspace_centre_volume", box_volume_l, "L",
         dict(verdict="consistent by construction", tolerance=0.005,
              reason="the volume of III-1's printed box")),
        ("centre region share of workspace (%)", "workspace_centre_volume_share",
         100 * box_volume_l / mc_grid.volume_l, "%",
         dict(verdict="not reproducible", reason="follows from the 4.1 L: " + _VOLUME_REASON)),
    ]  # fmt: skip
    table = pd.DataFrame(
        {"thesis": [thesis.value(k) for _, k, *_ in rows], "ours": [r[2] for r in rows]},
        index=[r[0] for r in rows],
    ).round(3)
    comparisons = [
        Comparison(name, row["thesis"], row["ours"], unit, "III-1", **kw)
        for (name, _, _, unit, kw), (_, row) in zip(rows, table.iterrows(), strict=True)
    ]
    return table, comparisons


def grid_origin_readings(
    seeds=None,
    settings: WorkspaceStudySettings = WorkspaceStudySettings(),  # noqa: B008 (frozen)
    model: RobotModel = SUNRAM7,
):
    """Voxel count and centre-region share of the Monte Carlo map for each seed and each
    reading of the grid origin ("rbf", "samples"): one row per (reading, seed).

    ``seeds`` default ``settings.spread_seeds``."""
    seeds = settings.spread_seeds if seeds is None else seeds
    rows = []
    for seed in seeds:
        for origin in ("rbf", "samples"):
            grid, tips = monte_carlo_map(
                np.random.default_rng(seed),
                dataclasses.replace(settings.maps, grid_origin=origin),
                model,
            )
            rows.append(
                {
                    "grid_origin": origin,
                    "seed": seed,
                    "voxels": len(grid),
                    "centre share (%)": 100 * share_in_box(tips, settings.centre_region_mm),
                }
            )
    return pd.DataFrame(rows)


def ik_cone_readings(
    mc_grid: VoxelGrid,
    settings: WorkspaceStudySettings = WorkspaceStudySettings(),  # noqa: B008 (frozen)
    model: RobotModel = SUNRAM7,
):
    """The IK map under each reading of the "cone of 90°" and of its normalisation
    (``settings.cone_half_angles_deg`` x ``settings.ik_normalisations``).

    Returns
    -------
    table : pandas DataFrame, one row per reading: voxels and volume reachable from any
        direction, the best voxel's count, voxels at or above the opaque threshold, and their
        overlap with the Monte Carlo map's (Jaccard, and the share inside it) — IV-A's
        "significant overlap" is the only statement the thesis makes about this map.
    maps : dict (half_angle_deg, normalisation) -> VoxelGrid
    """
    study, maps_settings = settings, settings.maps
    mc_opaque = mc_grid.quality >= maps_settings.opaque_threshold
    rows, maps = [], {}
    for half_angle_deg in study.cone_half_angles_deg:
        for norm in study.ik_normalisations:
            s = dataclasses.replace(
                maps_settings, cone_half_angle_rad=np.radians(half_angle_deg), ik_normalisation=norm
            )
            ik = ik_quality_map(mc_grid, s, model)
            maps[(half_angle_deg, norm)] = ik
            opaque = ik.quality >= maps_settings.opaque_threshold
            reachable = ik.counts > 0
            rows.append(
                {
                    "cone half-angle (°)": half_angle_deg,
                    "normalisation": norm,
                    "voxels reachable from any direction": int(reachable.sum()),
                    "volume reachable from any direction (L)": reachable.sum()
                    * maps_settings.voxel_mm**3
                    / 1e6,
                    f"best voxel (of {maps_settings.n_directions})": int(ik.counts.max()),
                    f"voxels >= {maps_settings.opaque_threshold:g}": int(opaque.sum()),
                    "overlap with MC (Jaccard)": (mc_opaque & opaque).sum()
                    / max((mc_opaque | opaque).sum(), 1),
                    "IK opaque inside MC opaque": (mc_opaque & opaque).sum() / max(opaque.sum(), 1),
                }
            )
    return pd.DataFrame(rows), maps


def ik_comparisons(readings: pd.DataFrame) -> list:
    """What the IK map's readings (``ik_cone_readings``' table) say beside the thesis: the
    volume reachable from some direction of the 45° cone (max-normalised), a reading of its own
    and not the 4.1 L the thesis cites from [22]."""
    reach = readings.loc[
        (readings["cone half-angle (°)"] == 45.0) & (readings["normalisation"] == "max"),
        "volume reachable from any direction (L)",
    ].item()
    return [
        Comparison(
            "volume reachable from some 45° cone direction",
            None,
            reach,
            "L",
            "II-B.3",
            verdict="beyond the thesis",
            reason="a reading of the IK map, a different quantity from the 4.1 L the thesis "
            "cites from [22]",
        )
    ]
