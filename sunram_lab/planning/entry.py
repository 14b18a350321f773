"""Targets and entry points (thesis II-D.1-2, Algorithm 1, eq. 20, Fig. 8).

``check_target``
    Is a target inside the breast, and from which needle directions can the Sunram 7 reach it?
``automatic_entry``
    Algorithm 1: the breast-surface vertices inside the workspace mask (the thresholded IK
    quality map of II-B.3), nearest the target first; the first whose needle line reaches both
    the entry and the target within the joint limits.
``manual_entry``
    eq. 20: for a chosen direction, the 25 surface vertices nearest the line through the target
    weighted by the inverse of their distance to it.
``line_entry``
    Where the needle line itself crosses the surface (ray-mesh intersection), for a chosen
    direction: the geometric limit of eq. 20, used to reproduce Table II.

Every method returns an ``Entry``: the entry point on the needle line, the direction, the
depth J5 travels from the entry to the target, the tissue crossed, and the IK solutions at
both ends (same J1-J4; only J5 differs, II-D.3).

Reading of eq. 20 (the thesis leaves it open): the line is the half-line from the target
against the needle direction (the side the needle comes from), so vertices of the far side of
the breast are not averaged in; the weighted point ``p_e`` is generally a little off the line,
so the entry used is its projection on the line (``Entry.off_line_mm`` says how far off).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from .. import frames
from ..errors import PlanningError
from ..robot.kinematics import REASONS, inverse_batch
from ..robot.model import SUNRAM7, RobotModel
from ..robot.workspace import VoxelGrid, cone_directions
from .mesh import contains, depth_along_line_mm, ray_intersections

__all__ = [
    "Entry",
    "TargetReach",
    "check_point",
    "check_target",
    "require_inside",
    "automatic_entry",
    "manual_entry",
    "line_entry",
    "MANUAL_VERTICES",
]

#: eq. 20 / Fig. 8: vertices averaged for a manual entry.
MANUAL_VERTICES = 25


def _fmt(p) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in np.asarray(p, float).reshape(3)) + ")"


def check_point(value, name: str) -> np.ndarray:
    """One finite point or vector as a float (3,) array, or ``PlanningError``.

    A planner plans one target at a time: an array of several points, the wrong length or a
    NaN is refused here with its name and shape, not deep inside numpy.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise PlanningError(
            f"{name}: expected one point (x, y, z) in RBF mm, got {type(value).__name__} "
            f"{value!r:.60}"
        ) from None
    if arr.size != 3 or arr.shape[-1:] != (3,):
        raise PlanningError(
            f"{name}: expected one point (x, y, z) in RBF mm, shape (3,), got an array of "
            f"shape {arr.shape}; plan one target at a time (loop over several)"
        )
    arr = arr.reshape(3)
    if not np.all(np.isfinite(arr)):
        raise PlanningError(f"{name}: contains NaN or inf ({arr.tolist()}); give finite mm")
    return arr


def _vertices(mesh) -> np.ndarray:
    if isinstance(mesh, trimesh.Trimesh):
        return np.asarray(mesh.vertices, dtype=float)
    return frames.check_points(mesh, "vertices").reshape(-1, 3)


@dataclasses.dataclass(frozen=True, eq=False)
class TargetReach:
    """A target and the needle directions that reach it.

    Attributes
    ----------
    target_rbf_mm : (3,) RBF mm.
    inside : True inside the breast mesh (None without a mesh).
    directions : (n, 3) the directions tried (a cone about +y, ``workspace.cone_directions``).
    reachable : (n,) bool, IK within the joint limits for each direction.
    reasons : (n,) int, ``kinematics.REASONS`` index per direction (0 = reachable).
    """

    target_rbf_mm: np.ndarray
    inside: bool | None
    directions: np.ndarray
    reachable: np.ndarray
    reasons: np.ndarray

    @property
    def n_reachable(self) -> int:
        return int(self.reachable.sum())

    @property
    def share(self) -> float:
        """Share of the directions tried that reach the target (the IK quality, II-B.3)."""
        return float(self.reachable.mean())

    def angles_deg(self) -> dict:
        """Ranges of yaw (θ1+θ2, about z from +y) and pitch (θ3−θ4) of the reachable
        directions, degrees: what "from which directions" means on a display."""
        d = self.directions[self.reachable]
        if len(d) == 0:
            return {"yaw_deg": (np.nan, np.nan), "pitch_deg": (np.nan, np.nan)}
        yaw = np.degrees(np.arctan2(-d[:, 0], d[:, 1]))
        pitch = np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))
        return {
            "yaw_deg": (float(yaw.min()), float(yaw.max())),
            "pitch_deg": (float(pitch.min()), float(pitch.max())),
        }


def check_target(
    target_rbf_mm,
    mesh: trimesh.Trimesh | None = None,
    n_directions: int = 100,
    cone_half_angle_rad: float = np.pi / 4,
    model: RobotModel = SUNRAM7,
) -> TargetReach:
    """Check a target: inside the breast (when a mesh is given) and reachable from at least
    one of ``n_directions`` needle directions in the cone about +y (II-B.3's IK set).

    Raises
    ------
    PlanningError
        The target is outside the breast surface, or no direction reaches it (behind the
        robot, beyond J5's stroke, out of the workspace); the message says which and what to do.
    """
    target = check_point(target_rbf_mm, "target_rbf_mm")
    inside = None
    if mesh is not None:
        require_inside(mesh, target)
        inside = True
    dirs = cone_directions(n_directions, cone_half_angle_rad)
    res = inverse_batch(np.broadcast_to(target, dirs.shape), dirs, model)
    if not res.reachable.any():
        common = np.bincount(res.reason, minlength=len(REASONS))
        why = REASONS[int(np.argmax(common))]
        where = "behind the robot's needle guide" if target[1] < 0 else "outside the workspace"
        raise PlanningError(
            f"target {_fmt(target)} RBF is reachable from none of {n_directions} needle "
            f"directions within {np.degrees(cone_half_angle_rad):.0f}° of +y ({where}; most "
            f"often: {why}): pick a target in front of the robot, inside its workspace"
        )
    return TargetReach(
        target_rbf_mm=target,
        inside=inside,
        directions=dirs,
        reachable=res.reachable,
        reasons=res.reason,
    )


@dataclasses.dataclass(frozen=True, eq=False)
class Entry:
    """An entry point and the needle line through it to the target.

    Attributes
    ----------
    method : "automatic" (Algorithm 1), "manual" (eq. 20) or "line" (ray-surface crossing).
    entry_rbf_mm : (3,) the entry on the needle line, RBF mm.
    target_rbf_mm : (3,) RBF mm.
    direction : (3,) unit needle direction (entry -> target), RBF.
    depth_mm : J5's travel from the entry to the target along the needle, mm.
    tissue_depth_mm : tissue the segment entry -> target crosses (Fig. 8's blue line), mm;
        NaN without a mesh.
    q_entry, q_target : (5,) IK at both ends, rad/mm (equal J1-J4).
    vertex_index : Algorithm 1's chosen vertex (None otherwise).
    candidates : Algorithm 1: vertices inside the mask; manual: vertices on the entry side.
    tried : Algorithm 1: vertices tested before (and including) the chosen one.
    vertex_indices : eq. 20: the ``n`` vertices averaged (nearest the line first).
    vertex_distances_mm : eq. 20: their distances d_i to the line, mm.
    weights : eq. 20: their weights (1/d_i normalised).
    weighted_point_rbf_mm : eq. 20's p_e before projection on the line (manual only).
    off_line_mm : distance of p_e from the needle line, mm (manual only; 0 otherwise).
    """

    method: str
    entry_rbf_mm: np.ndarray
    target_rbf_mm: np.ndarray
    direction: np.ndarray
    depth_mm: float
    tissue_depth_mm: float
    q_entry: np.ndarray
    q_target: np.ndarray
    vertex_index: int | None = None
    candidates: int = 0
    tried: int = 0
    vertex_indices: np.ndarray | None = None
    vertex_distances_mm: np.ndarray | None = None
    weights: np.ndarray | None = None
    weighted_point_rbf_mm: np.ndarray | None = None
    off_line_mm: float = 0.0

    def summary(self) -> dict:
        """One row for a table: method, entry, direction, depths (mm, rounded to 0.01)."""
        return {
            "method": self.method,
            "entry_x_mm": round(float(self.entry_rbf_mm[0]), 2),
            "entry_y_mm": round(float(self.entry_rbf_mm[1]), 2),
            "entry_z_mm": round(float(self.entry_rbf_mm[2]), 2),
            "dir_x": round(float(self.direction[0]), 3),
            "dir_y": round(float(self.direction[1]), 3),
            "dir_z": round(float(self.direction[2]), 3),
            "depth_mm": round(self.depth_mm, 2),
            "tissue_depth_mm": round(self.tissue_depth_mm, 2),
            "j5_entry_mm": round(float(self.q_entry[4]), 2),
            "j5_target_mm": round(float(self.q_target[4]), 2),
        }


def _ik_pair(entry, target, direction, model, what: str):
    res = inverse_batch(np.stack([entry, target]), np.stack([direction, direction]), model)
    for n, name in enumerate(("entry", "target")):
        if not res.reachable[n]:
            code = int(res.reason[n])
            detail = REASONS[code]
            if 3 <= code <= 7:
                detail = model.limit_violation(code - 3, res.q[n, code - 3])
            raise PlanningError(
                f"{what}: the {name} {_fmt((entry, target)[n])} RBF cannot be reached along "
                f"direction {_fmt(direction)} ({detail}): choose another direction, or the "
                "automatic entry"
            )
    return res.q[0], res.q[1]


def _make_entry(method, entry, target, direction, mesh, model, what, **extra) -> Entry:
    q_e, q_t = _ik_pair(entry, target, direction, model, what)
    tissue = (
        depth_along_line_mm(mesh, entry, target)
        if isinstance(mesh, trimesh.Trimesh)
        else float("nan")
    )
    return Entry(
        method=method,
        entry_rbf_mm=np.asarray(entry, float),
        target_rbf_mm=np.asarray(target, float),
        direction=np.asarray(direction, float),
        depth_mm=float(q_t[4] - q_e[4]),
        tissue_depth_mm=float(tissue),
        q_entry=q_e,
        q_target=q_t,
        **extra,
    )


def require_inside(mesh, target_rbf_mm) -> None:
    """Raise ``PlanningError`` when the target lies outside the breast mesh (a no-op for a
    bare vertex array, which has no inside)."""
    target = check_point(target_rbf_mm, "target_rbf_mm")
    if isinstance(mesh, trimesh.Trimesh) and not bool(contains(mesh, target)):
        raise PlanningError(
            f"target {_fmt(target)} RBF is outside the breast surface: pick a point inside the "
            "phantom"
        )


def automatic_entry(
    mesh,
    target_rbf_mm,
    workspace: VoxelGrid,
    threshold: float = 0.4,
    model: RobotModel = SUNRAM7,
    check_inside: bool = True,
) -> Entry:
    """Algorithm 1: the nearest breast-surface vertex, inside the workspace mask, from which
    the needle reaches both the entry and the target within the joint limits.

    Parameters
    ----------
    mesh : trimesh.Trimesh in RBF mm (or an (N, 3) array of vertices).
    target_rbf_mm : (3,) RBF mm.
    workspace : the IK quality map (``workspace.ik_quality_map``); ``workspace.mask(threshold)``
        is the mask (IV-A: quality threshold 0.4).
    threshold : quality threshold of the mask.
    check_inside : with a mesh, refuse a target outside it.

    Returns
    -------
    Entry (method "automatic"); the orientation is ``target − vertex`` (Algorithm 1).

    Raises
    ------
    PlanningError
        The target is outside the breast, no vertex lies in the mask, or none reaches.

    Notes
    -----
    The loop of Algorithm 1 is evaluated for all candidates at once (``inverse_batch``) and the
    first success in distance order taken: the same vertex the loop breaks at.
    """
    target = check_point(target_rbf_mm, "target_rbf_mm")
    if check_inside:
        require_inside(mesh, target)
    verts = _vertices(mesh)
    in_mask = workspace.mask(threshold).contains(verts)  # "Find vertices within voxel mask"
    idx = np.flatnonzero(in_mask)
    if len(idx) == 0:
        raise PlanningError(
            f"no surface vertex inside the workspace mask (quality >= {threshold:g}): lower the "
            "mask threshold or choose a manual entry"
        )
    dist = np.linalg.norm(verts[idx] - target, axis=1)
    keep = dist > 1e-9
    idx, dist = idx[keep], dist[keep]
    order = np.argsort(dist, kind="stable")  # "Sort vertices ... ascending distance"
    idx, dist = idx[order], dist[order]
    direction = (target - verts[idx]) / dist[:, None]  # "Orientation = target − vertex"
    at_vertex = inverse_batch(verts[idx], direction, model)
    at_target = inverse_batch(np.broadcast_to(target, direction.shape), direction, model)
    ok = at_vertex.reachable & at_target.reachable
    if not ok.any():
        raise PlanningError(
            f"no surface vertex inside the workspace mask reaches the target {_fmt(target)} RBF "
            f"({len(idx)} tried): lower the mask threshold or choose a manual entry"
        )
    n = int(np.argmax(ok))
    return _make_entry(
        "automatic",
        verts[idx[n]],
        target,
        direction[n],
        mesh,
        model,
        "automatic entry",
        vertex_index=int(idx[n]),
        candidates=len(idx),
        tried=n + 1,
    )


def manual_entry(
    mesh,
    target_rbf_mm,
    direction,
    n_vertices: int = MANUAL_VERTICES,
    model: RobotModel = SUNRAM7,
    check_inside: bool = True,
) -> Entry:
    """eq. 20: the entry for a chosen needle direction, from the ``n_vertices`` surface
    vertices nearest the line, each weighted by 1/d_i (d_i its distance to the line).

    Parameters
    ----------
    mesh : trimesh.Trimesh in RBF mm (or (N, 3) vertices).
    target_rbf_mm : (3,) RBF mm.
    direction : (3,) needle direction (towards the target), RBF.
    n_vertices : n of eq. 20 (Fig. 8: 25).

    Returns
    -------
    Entry (method "manual"): ``weighted_point_rbf_mm`` is eq. 20's p_e, ``entry_rbf_mm`` its
    projection on the needle line (module docstring).

    Raises
    ------
    PlanningError
        Target outside the breast, fewer than ``n_vertices`` vertices on the entry side, or
        the entry or target unreachable along ``direction``.
    """
    target = check_point(target_rbf_mm, "target_rbf_mm")
    d = frames.unit(check_point(direction, "direction"), "direction", PlanningError)
    if check_inside:
        require_inside(mesh, target)
    verts = _vertices(mesh)
    rel = verts - target
    along = rel @ d
    side = np.flatnonzero(along < 0)  # behind the target: where the needle comes from
    if len(side) < n_vertices:
        raise PlanningError(
            f"manual entry: only {len(side)} surface vertices lie on the entry side of the "
            f"target along {_fmt(d)} (need {n_vertices}): check the mesh and the direction"
        )
    perp = np.linalg.norm(rel[side] - along[side, None] * d, axis=1)
    order = np.argsort(perp, kind="stable")[:n_vertices]
    near, di = side[order], perp[order]
    # eq. 20: p_e = Σ (1/d_i) / Σ_j (1/d_j) · p_i ; a vertex on the line (d = 0) takes it all
    inv = 1.0 / np.maximum(di, 1e-9)
    w = inv / inv.sum()
    p_e = w @ verts[near]
    depth = float((target - p_e) @ d)
    if depth <= 0:
        raise PlanningError(
            f"manual entry: eq. 20's point {_fmt(p_e)} lies beyond the target along "
            f"{_fmt(d)}: choose a direction pointing into the breast"
        )
    entry = target - depth * d
    off = float(np.linalg.norm(p_e - entry))
    return _make_entry(
        "manual",
        entry,
        target,
        d,
        mesh,
        model,
        "manual entry",
        candidates=len(side),
        vertex_indices=near,
        vertex_distances_mm=di,
        weights=w,
        weighted_point_rbf_mm=p_e,
        off_line_mm=off,
    )


def line_entry(
    mesh: trimesh.Trimesh,
    target_rbf_mm,
    direction,
    model: RobotModel = SUNRAM7,
    check_inside: bool = True,
) -> Entry:
    """The entry where the needle line through the target crosses the breast surface last
    before the target (ray-mesh intersection against ``direction``).

    Raises
    ------
    PlanningError
        Target outside the breast, the line does not cross the surface before the target, or
        the entry/target is unreachable along ``direction``.
    """
    target = check_point(target_rbf_mm, "target_rbf_mm")
    d = frames.unit(check_point(direction, "direction"), "direction", PlanningError)
    if check_inside:
        require_inside(mesh, target)
    t = ray_intersections(mesh, target, -d)
    t = t[t > 1e-9]
    if len(t) == 0:
        raise PlanningError(
            f"line entry: the needle line through {_fmt(target)} along {_fmt(d)} does not "
            "cross the breast surface before the target: pick a target inside the phantom"
        )
    entry = target - t[0] * d
    return _make_entry("line", entry, target, d, mesh, model, "line entry")
