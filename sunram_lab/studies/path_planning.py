"""Experiment III-5, planning half (Table II, Fig. 8): the thesis's path rerun from its own target.

``reproduce_table_ii`` plans the Table II pose sequence back from the table's last pose and
compares it with the printed one; ``table_ii_q`` reads a Table II-layout frame as joint
configurations; ``compare_table_ii`` puts any planned path beside the table. The planning
methods (Algorithm 1, eq. 20, the Table II sequence) are in ``sunram_lab.planning``; the run's
settings (``PathPlanningSettings``) give them the workspace maps Algorithm 1 masks with
(``workspace_maps``), its threshold, and the tolerance and rate of the discretised path
(``discretise_and_schedule``).
``table_ii_comparisons`` and ``planning_run_comparisons`` hand notebook 05 its
``report.Comparison`` lists (verdicts and reasons live here, the notebook only records them).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from .. import thesis as thesis_values
from ..planning.entry import Entry
from ..planning.path import (
    DiscretePath,
    PlannedPath,
    Schedule,
    discretise_path,
    plan_path,
    schedule,
)
from ..report import Comparison
from ..robot.kinematics import forward, inverse
from ..robot.model import SUNRAM7, RobotModel
from ..robot.workspace import VoxelGrid, WorkspaceSettings, ik_quality_map, monte_carlo_map

__all__ = [
    "PathPlanningSettings",
    "workspace_maps",
    "discretise_and_schedule",
    "table_ii_q",
    "compare_table_ii",
    "reproduce_table_ii",
    "table_ii_comparisons",
    "planning_run_comparisons",
]

#: why our entry depth differs from Table II's
_SURFACE_REASON = "Table II's line through our phantom's surface, not the thesis's"


@dataclasses.dataclass(frozen=True)
class PathPlanningSettings:
    """III-5's planning run (defaults: the thesis's, and notebook 05's seed).

    Attributes
    ----------
    seed : seed of the Monte Carlo workspace map behind Algorithm 1's mask (``workspace_maps``).
    workspace : the maps' ``robot.workspace.WorkspaceSettings`` (II-B.3: 100,000 samples,
        10 mm voxels, 100 IK directions).
    mask_threshold : IK quality a surface vertex's voxel needs to be one of Algorithm 1's
        candidates (``planning.automatic_entry``); None: IV-A's,
        ``thesis.value("planning_entry_mask_threshold")`` (0.4).
    max_angle_deg : orientation tolerance of the discretised target pose (II-E), deg.
    stepper_hz : the controller's set-point rate (``planning.schedule``); None: II-D.3's,
        ``thesis.value("planning_stepper_hz")`` (10 Hz).
    """

    seed: int = 5
    workspace: WorkspaceSettings = WorkspaceSettings()
    mask_threshold: float | None = None
    max_angle_deg: float = 2.0
    stepper_hz: float | None = None

    def __post_init__(self):
        for name, key in (
            ("mask_threshold", "planning_entry_mask_threshold"),
            ("stepper_hz", "planning_stepper_hz"),
        ):
            if getattr(self, name) is None:
                object.__setattr__(self, name, thesis_values.value(key))
        if self.max_angle_deg <= 0 or self.stepper_hz <= 0:
            raise ValueError("max_angle_deg and stepper_hz must be positive")


def workspace_maps(
    settings: PathPlanningSettings = PathPlanningSettings(),  # noqa: B008 (frozen)
    model: RobotModel = SUNRAM7,
) -> tuple[VoxelGrid, VoxelGrid]:
    """The Monte Carlo workspace map (seeded ``settings.seed``) and the IK quality map of its
    voxels (``robot.workspace``), the mask of Algorithm 1 (``planning.automatic_entry``
    with ``settings.mask_threshold``)."""
    mc_grid, _ = monte_carlo_map(np.random.default_rng(settings.seed), settings.workspace, model)
    return mc_grid, ik_quality_map(mc_grid, settings.workspace, model)


def discretise_and_schedule(
    path: PlannedPath,
    settings: PathPlanningSettings = PathPlanningSettings(),  # noqa: B008 (frozen)
    model: RobotModel = SUNRAM7,
) -> tuple[DiscretePath, Schedule]:
    """A planned path's integer steps (``planning.discretise_path``, the exact optimiser within
    ``settings.max_angle_deg``) and their set-points at ``settings.stepper_hz``
    (``planning.schedule``)."""
    steps = discretise_path(path, "optimal", settings.max_angle_deg, model)
    return steps, schedule(steps.steps, settings.stepper_hz)


def table_ii_q(frame: pd.DataFrame) -> np.ndarray:
    """(P, 5) rad/mm of a Table II-layout frame (``thesis.load("table_ii")`` or
    ``PlannedPath.table()``)."""
    cols = ["j1_deg", "j2_deg", "j3_deg", "j4_deg", "j5_mm"]
    missing = [c for c in cols if c not in frame.columns]
    if missing:
        raise ValueError(f"frame: missing columns {missing}; expected {cols}")
    v = frame[cols].to_numpy(dtype=float)
    return np.column_stack([np.radians(v[:, :4]), v[:, 4]])


def compare_table_ii(path: PlannedPath, thesis: pd.DataFrame) -> pd.DataFrame:
    """Ours beside the thesis's poses (``<joint>`` ours, ``<joint> thesis``), with the largest
    J1-J4 difference (°) and the J5 difference (mm) per pose, rounded to 0.001."""
    ours = path.table()
    if len(ours) != len(thesis):
        raise ValueError(f"{len(ours)} poses planned, the thesis lists {len(thesis)}")
    cols = ["j1_deg", "j2_deg", "j3_deg", "j4_deg", "j5_mm"]
    t = thesis.set_index("pose")[cols] if "pose" in thesis.columns else thesis[cols]
    out = pd.DataFrame(index=ours.index)
    for c in cols:
        out[c] = ours[c].to_numpy()
        out[f"{c} thesis"] = t[c].to_numpy()
    diff = np.abs(ours[cols].to_numpy() - t.to_numpy())
    out["max_diff_deg"] = diff[:, :4].max(axis=1)
    out["diff_j5_mm"] = diff[:, 4]
    out["move"] = ours["move"]
    return out.round(3)


def reproduce_table_ii(
    table_ii: pd.DataFrame, entry_pose: int = 4, model: RobotModel = SUNRAM7
) -> pd.DataFrame:
    """Table II from its own target: ``compare_table_ii`` of the path planned back from pose 8.

    FK of the last pose gives the target tip and needle direction; the IK of those (eq. 8-9)
    gives the target configuration, and the table's own depth (J5 of the last pose minus J5 of
    the entry pose, 37.88 mm in Table II) the entry one; ``plan_path`` of the two.

    Parameters
    ----------
    table_ii : a Table II-layout frame (``thesis.load("table_ii")``), the target pose last.
    entry_pose : the index of its entry pose (4 in Table II).

    Returns
    -------
    The ``compare_table_ii`` frame of that path against ``table_ii``.

    Raises
    ------
    UnreachableError
        If the IK cannot reach the table's target.

    Examples
    --------
    >>> from sunram_lab import thesis
    >>> diff = reproduce_table_ii(thesis.load("table_ii"))
    >>> bool(diff["max_diff_deg"].max() < 0.005 and diff["diff_j5_mm"].max() < 0.005)
    True
    """
    q = table_ii_q(table_ii)
    target, direction = forward(q[-1], model)
    q_target = inverse(target, direction, model)
    q_entry = q_target.copy()
    q_entry[4] -= q[-1, 4] - q[entry_pose, 4]
    return compare_table_ii(plan_path(q_entry, q_target, model=model), table_ii)


def table_ii_comparisons(table_ii_ours: pd.DataFrame, mesh_entry: Entry) -> list[Comparison]:
    """Table II replanned from its own target, and J5 at the entry from our phantom's surface.

    Parameters
    ----------
    table_ii_ours : ``reproduce_table_ii`` of Table II (poses 0-8, the entry pose 4).
    mesh_entry : the entry on Table II's needle line through our phantom's mesh
        (``planning.line_entry``).

    Returns
    -------
    list of ``report.Comparison``: the largest J1-J4 difference over the poses and J5 at the
    entry and at the target (consistent by construction: from Table II's own last pose and
    printed depth), then J5 at the mesh entry (documented deviation: our phantom's surface).
    """
    return [
        Comparison(
            "Table II, max joint difference over poses 0-8 (printed depth)",
            None,
            float(table_ii_ours["max_diff_deg"].max()),
            "deg",
            "Table II",
            verdict="consistent by construction",
            tolerance=(0.0, 0.005),
            reason="Table II replanned from its own last pose and printed depth",
        ),
        Comparison(
            "Table II pose 4, J5 at the entry (printed depth)",
            thesis_values.value("planning_table_ii_entry_j5"),
            float(table_ii_ours.loc[4, "j5_mm"]),
            "mm",
            "Table II",
            verdict="consistent by construction",
            tolerance=0.005,
            reason="from Table II's own printed depth",
        ),
        Comparison(
            "Table II pose 8, J5 at the target",
            thesis_values.value("planning_table_ii_target_j5"),
            float(table_ii_ours.loc[8, "j5_mm"]),
            "mm",
            "Table II",
            verdict="consistent by construction",
            tolerance=0.005,
            reason="IK of the FK of Table II's own pose 8",
        ),
        Comparison(
            "Table II pose 4, J5 at the entry from the simulated scan's mesh",
            thesis_values.value("planning_table_ii_entry_j5"),
            float(mesh_entry.q_entry[4]),
            "mm",
            "Table II",
            "our phantom's surface, not the thesis's",
            verdict="documented deviation",
            reason=_SURFACE_REASON,
        ),
    ]


def planning_run_comparisons(
    pick_error_mm: float,
    manual: Entry,
    automatic: Entry,
    steps: DiscretePath,
    plan_schedule: Schedule,
) -> list[Comparison]:
    """The planning run's key numbers: the pick, the two entries, the discretised target pose
    and the schedule.

    Parameters
    ----------
    pick_error_mm : distance of the picked target from the aimed one (voxel quantisation and
        calibration), mm.
    manual : the eq. 20 entry with Table II's direction (``planning.manual_entry``).
    automatic : Algorithm 1's entry (``planning.automatic_entry``).
    steps : the manual path's integer steps (``planning.discretise_path``).
    plan_schedule : their 10 Hz schedule (``planning.schedule``).

    Returns
    -------
    list of ``report.Comparison``: the manual entry's depth beside Table II's (documented
    deviation: our phantom's surface); the rest beyond the thesis.
    """
    return [
        Comparison(
            "pick error vs the aimed target (voxel quantisation + calibration)",
            None,
            float(pick_error_mm),
            "mm",
            "II-D.1",
            verdict="beyond the thesis",
        ),
        Comparison(
            "entry depth, eq. 20 with Table II's direction",
            thesis_values.value("planning_table_ii_depth"),
            float(manual.depth_mm),
            "mm",
            "Table II",
            verdict="documented deviation",
            reason=_SURFACE_REASON,
        ),
        Comparison(
            "entry depth, Algorithm 1",
            None,
            float(automatic.depth_mm),
            "mm",
            "Algorithm 1",
            verdict="beyond the thesis",
        ),
        Comparison(
            "discretised target tip error",
            None,
            float(steps.tip_error_mm),
            "mm",
            "II-E",
            verdict="beyond the thesis",
        ),
        Comparison(
            "path duration at 10 Hz",
            None,
            float(plan_schedule.seconds),
            "s",
            "II-D.3",
            verdict="beyond the thesis",
        ),
    ]
