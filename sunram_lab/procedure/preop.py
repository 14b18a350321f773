"""The pre-operative half of a procedure, written once (Fig. 3, II-A, II-B.3, II-C, II-D, II-E):
calibration scan → calibration → target → entry → path → integer steps, one ``plan`` call, one
frozen ``Plan``.

``plan`` is what the session (``Session.plan_target``), the closed-loop study
(``studies.closed_loop.run_procedure``), III-5's open-loop run (``studies.path_execution``) and
the CLI (through the session) call. The entry comes from one of three rules, chosen by the
arguments:

- **Algorithm 1** (``planning.automatic_entry``) inside the IK workspace mask
  (``workspace_map``, II-B.3) — no ``direction``;
- **the line along a given direction** (``planning.line_entry``: where the needle line through
  the target last crosses the breast surface of the scan) — ``direction``;
- **a given entry point** on the needle line (``entry_rbf_mm`` with ``direction``): III-5's
  run, whose entry is where its line enters the twin phantom's tissue (``world.realtime.
  tissue_entry_rbf``, which lies above this floor, so the study passes the point). That run has
  no scan: the surface of a scan would put the entry a fraction of a millimetre elsewhere, and
  the ``thesis`` robot error preset is fitted (to 0.01 steps) to that run's 8.81 mm / 7.48°, so
  the point stays the phantom's own.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np

from .. import frames
from ..calibration.pipeline import calibrate
from ..errors import CalibrationError, PlanningError
from ..imaging.dicom import read_series
from ..imaging.volume import Volume
from ..planning.entry import Entry, automatic_entry, check_target, line_entry
from ..planning.mesh import breast_mesh_from_scan
from ..planning.path import PathSettings, discretise_path, plan_from_entry
from ..robot.kinematics import inverse
from ..robot.model import SUNRAM7, RobotModel
from ..robot.workspace import WorkspaceSettings, ik_quality_map, monte_carlo_map

__all__ = [
    "PreopSettings",
    "Plan",
    "LOGGED",
    "workspace_map",
    "calibrate_scan",
    "residual_refusal",
    "plan",
]


@dataclasses.dataclass(frozen=True)
class PreopSettings:
    """Attributes
    ----------
    max_residual_mm : a calibration whose largest marker residual is larger is refused, mm.
    workspace_threshold : Algorithm 1's IK quality mask (IV-A: 0.4).
    max_angle_deg : orientation tolerance of the discretised target pose (II-E), deg.
    path : the Table II sequence's ``PathSettings`` (10 mm stages, II-D.3).
    """

    max_residual_mm: float = 1.5
    workspace_threshold: float = 0.4
    max_angle_deg: float = 2.0
    path: PathSettings = PathSettings()


#: the fields of a ``Plan`` a session logs (and ``Plan.from_event`` reads back)
LOGGED = (
    "rbf_from_pcs",
    "target_rbf_mm",
    "entry_rbf_mm",
    "direction",
    "path_steps",
    "entry_pose",
    "q_target",
    "calibration_residual_mm",
)


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """The pre-operative result the intra-operative phase needs.

    Attributes
    ----------
    rbf_from_pcs : (4, 4) the system's calibration (None: planned in RBF without one).
    target_rbf_mm : (3,) RBF mm.
    entry_rbf_mm, direction : the entry and the unit needle direction, RBF.
    path_steps : (P, 5) int, the discretised path; ``entry_pose`` its entry.
    q_target : (5,) rad/mm, the continuous target configuration.
    calibration_residual_mm : the largest marker residual of the calibration, mm (NaN: none).
    entry, path, discrete : the ``planning`` objects behind them (None when read from a log).
    calibration, mesh : the ``Calibration`` and the breast surface (RBF), when there was a scan.
    """

    rbf_from_pcs: np.ndarray | None
    target_rbf_mm: np.ndarray
    entry_rbf_mm: np.ndarray
    direction: np.ndarray
    path_steps: np.ndarray
    entry_pose: int
    q_target: np.ndarray
    calibration_residual_mm: float
    entry: Entry | None = None
    path: object = None
    discrete: object = None
    calibration: object = None
    mesh: object = None

    def fields(self) -> dict:
        """The logged fields (``LOGGED``) by name."""
        return {name: getattr(self, name) for name in LOGGED}

    @classmethod
    def from_event(cls, e: dict) -> Plan:
        """The plan a ``plan`` log event holds (without the ``planning`` objects)."""
        return cls(
            np.array(e["rbf_from_pcs"], float),
            np.array(e["target_rbf_mm"], float),
            np.array(e["entry_rbf_mm"], float),
            np.array(e["direction"], float),
            np.array(e["path_steps"], dtype=np.int64),
            int(e["entry_pose"]),
            np.array(e["q_target"], float),
            float(e["calibration_residual_mm"]),
        )


@functools.lru_cache(maxsize=1)
def workspace_map(seed: int = 0):
    """The IK workspace quality map (II-B.3) of Algorithm 1, computed once per process."""
    settings = WorkspaceSettings()
    mc = monte_carlo_map(np.random.default_rng(seed), settings)[0]
    return ik_quality_map(mc, settings)


def calibrate_scan(scan, max_residual_mm: float | None = None):
    """``(volume, calibration)`` of a calibration scan (a ``Volume`` or its DICOM folder).

    With ``max_residual_mm`` a calibration whose largest marker residual exceeds it is refused
    (``CalibrationError``); without, the calibration is returned whatever its residual.
    """
    volume = scan if isinstance(scan, Volume) else read_series(Path(scan))
    if max_residual_mm is None:
        return volume, calibrate(volume, workers=1)
    cal = calibrate(volume, max_residual_mm=max_residual_mm, workers=1)
    if not cal.ok:
        raise CalibrationError(residual_refusal(cal, max_residual_mm))
    return volume, cal


def residual_refusal(calibration, max_residual_mm: float) -> str:
    """Why a calibration with too large a marker residual is refused, and what to do."""
    return (
        f"the calibration's largest marker residual is {calibration.max_residual_found_mm:.2f} "
        f"mm, above the {max_residual_mm} mm accepted: the markers or the scan cannot be "
        "trusted; check the marker fills and that the robot did not move during the scan, then "
        "scan again"
    )


def _given_entry(entry_rbf_mm, target, direction, model) -> Entry:
    """The entry on the needle line at a given point: IK at the target, J5 backed off by the
    depth (J1-J4 equal by construction)."""
    q_t = inverse(target, direction, model)
    entry = frames.check_points(entry_rbf_mm, "entry_rbf_mm").reshape(3)
    depth = float((target - entry) @ direction)
    if depth <= 0:
        raise PlanningError(
            f"entry_rbf_mm {np.round(entry, 2).tolist()} is not before the target along the "
            "needle direction: give the point where the needle line enters the tissue"
        )
    q_e = q_t.copy()
    q_e[4] -= depth
    return Entry("given", entry, target, direction, depth, float("nan"), q_e, q_t)


def plan(
    target,
    *,
    scan=None,
    calibration=None,
    rbf_from_pcs=None,
    target_frame: str = "rbf",
    mesh=None,
    direction=None,
    entry_rbf_mm=None,
    workspace=None,
    settings: PreopSettings = PreopSettings(),  # noqa: B008 (frozen)
    model: RobotModel = SUNRAM7,
) -> Plan:
    """Scan → calibration → target → entry → path → steps (module docstring); the ``Plan``.

    Parameters
    ----------
    target : (3,) the target, RBF mm (``target_frame="rbf"``) or PCS mm as the picker gives it
        (``"pcs"``, taken to RBF through the system's calibration).
    scan : the calibration scan (a ``Volume`` or its DICOM folder), calibrated here
        (``calibrate_scan`` with ``settings.max_residual_mm``) unless ``calibration`` is given.
    calibration : a ``Calibration`` already made from ``scan``.
    rbf_from_pcs : (4, 4) the system's calibration, when it is not ``calibration``'s own (the
        closed-loop study perturbs it by the error model's term (f)).
    mesh : the breast surface (RBF) to reuse; default: from the scan through ``rbf_from_pcs``.
    direction : (3,) needle direction (RBF): the line entry; None for Algorithm 1.
    entry_rbf_mm : (3,) the entry point on the line along ``direction`` (no scan needed).
    workspace : Algorithm 1's IK workspace map (``workspace_map()``), needed without direction.
    settings : ``PreopSettings``.

    Raises
    ------
    CalibrationError
        the scan's calibration fails or its residual is too large.
    PlanningError, UnreachableError
        target outside the breast or unreachable, no entry, no workspace map for Algorithm 1.
    """
    volume = None
    if calibration is None and scan is not None:
        volume, calibration = calibrate_scan(scan, settings.max_residual_mm)
    elif scan is not None:
        volume = scan if isinstance(scan, Volume) else read_series(Path(scan))
    t = rbf_from_pcs if rbf_from_pcs is not None else getattr(calibration, "rbf_from_pcs", None)
    t = None if t is None else frames.check_transform(t)
    if target_frame not in ("rbf", "pcs"):
        raise ValueError(f"target_frame: expected 'rbf' or 'pcs', got {target_frame!r}")
    if target_frame == "pcs":
        if t is None:
            raise PlanningError("a PCS target needs the calibration: give the scan or calibration")
        target = frames.apply(t, frames.check_points(target, "target_pcs_mm"))
    target = frames.check_points(target, "target_rbf_mm").reshape(3)
    if mesh is None and volume is not None and t is not None:
        mesh = breast_mesh_from_scan(volume, t @ volume.pcs_from_dcs)
    if entry_rbf_mm is not None:
        if direction is None:
            raise PlanningError("entry_rbf_mm: a given entry needs the needle direction too")
        d = frames.unit(direction, error=PlanningError)
        entry = _given_entry(entry_rbf_mm, target, d, model)
    else:
        if mesh is None:
            raise PlanningError(
                "no breast surface to find the entry on: give the calibration scan (or the "
                "mesh), or the entry point with the direction"
            )
        check_target(target, mesh)
        if direction is not None:
            entry = line_entry(mesh, target, direction, model)
        elif workspace is None:
            raise PlanningError(
                "no needle direction and no workspace map for Algorithm 1: give a direction "
                "or the workspace (procedure.workspace_map())"
            )
        else:
            entry = automatic_entry(mesh, target, workspace, settings.workspace_threshold)
    path = plan_from_entry(entry, settings.path, model)
    discrete = discretise_path(path, "optimal", settings.max_angle_deg, model=model)
    residual = getattr(calibration, "max_residual_found_mm", float("nan"))
    return Plan(
        rbf_from_pcs=t,
        target_rbf_mm=target,
        entry_rbf_mm=np.asarray(entry.entry_rbf_mm, float),
        direction=np.asarray(entry.direction, float),
        path_steps=np.asarray(discrete.steps, dtype=np.int64),
        entry_pose=int(path.entry_pose),
        q_target=np.asarray(path.q_target, float),
        calibration_residual_mm=float(residual),
        entry=entry,
        path=path,
        discrete=discrete,
        calibration=calibration,
        mesh=mesh,
    )
