"""One function per thesis figure; notebooks call these and nothing else draws.

Every function takes an optional matplotlib ``ax`` (3D where the figure is 3D) and returns
the figure, so a notebook can save it through ``Report.figure``.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..robot.kinematics import joint_points
from ..robot.model import SUNRAM7, RobotModel
from ..robot.workspace import VoxelGrid

__all__ = [
    "MARKER_COLOURS",
    "workspace_scatter",
    "fig9_monte_carlo_workspace",
    "fig10_ik_workspace",
    "robot_chain",
    "fig11_marker_cross_section",
    "mpr_target",
    "fig8_entry_point",
    "planning_scene",
    "joint_effect_error_over_iterations",
    "discretisation_pareto_fronts",
    "fig12_realtime_frame",
    "fig13_path_vs_needle",
    "fig14_kalman_replay",
    "final_tip_error_distribution",
    "final_tip_error_by_world",
]

#: Display colours of the six markers (Table III, Fig. 6).
MARKER_COLOURS = {
    "red": "tab:red",
    "green": "tab:green",
    "blue": "tab:blue",
    "yellow": "gold",
    "purple": "tab:purple",
    "cyan": "tab:cyan",
}


def _equal_axes(ax) -> None:
    """Equal scaling on the three axes of a 3D plot: the box's sides in the ratio of the
    limits actually shown (after every artist is drawn), so a millimetre is a millimetre."""
    limits = np.array([ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()])
    ax.set_box_aspect(np.maximum(np.diff(limits, axis=1).ravel(), 1e-9))


def _axes3d(ax):
    if ax is None:
        fig = plt.figure(figsize=(7.5, 6))
        ax = fig.add_subplot(projection="3d")
    return ax.figure, ax


def workspace_scatter(
    grid: VoxelGrid,
    threshold: float = 0.4,
    ax=None,
    title: str = "",
    transparent_alpha: float = 0.04,
    markers: bool = True,
    model: RobotModel = SUNRAM7,
):
    """Voxel centres in RBF coloured by quality; opaque at or above ``threshold`` (III-1)."""
    fig, ax = _axes3d(ax)
    c = grid.centres_mm
    opaque = grid.quality >= threshold
    norm = plt.Normalize(0.0, 1.0)
    ax.scatter(
        *c[~opaque].T,
        c=grid.quality[~opaque],
        cmap="viridis",
        norm=norm,
        s=6,
        alpha=transparent_alpha,
        linewidths=0,
    )
    sc = ax.scatter(
        *c[opaque].T,
        c=grid.quality[opaque],
        cmap="viridis",
        norm=norm,
        s=10,
        alpha=0.9,
        linewidths=0,
    )
    if markers:
        for name, p in zip(model.marker_names, model.markers_rbf_mm, strict=True):
            ax.scatter(*p, color=MARKER_COLOURS.get(name, "k"), s=60, edgecolors="k")
    fig.colorbar(sc, ax=ax, shrink=0.6, label="normalised quality")
    ax.set_xlabel("RBF x (mm)")
    ax.set_ylabel("RBF y (mm)")
    ax.set_zlabel("RBF z (mm)")
    ax.set_title(title or grid.name)
    _equal_axes(ax)
    return fig


def fig9_monte_carlo_workspace(grid: VoxelGrid, threshold: float = 0.4, ax=None):
    """Fig. 9: the Monte Carlo workspace, colour = normalised std of the insertion angles."""
    return workspace_scatter(
        grid, threshold, ax, title=f"Fig. 9: Monte Carlo workspace ({len(grid)} voxels)"
    )


def fig10_ik_workspace(grid: VoxelGrid, threshold: float = 0.4, ax=None):
    """Fig. 10: the IK workspace, colour = normalised count of reachable directions."""
    return workspace_scatter(
        grid, threshold, ax, title=f"Fig. 10: IK workspace ({len(grid)} voxels)"
    )


def robot_chain(
    q, model: RobotModel = SUNRAM7, ax=None, markers: bool = True, label: str = "", color: str = "k"
):
    """A 3D view of the kinematic chain at ``q`` (a surrogate of Fig. 1/5) with the markers."""
    fig, ax = _axes3d(ax)
    pts = joint_points(q, model)
    chain = np.vstack([[0.0, 0.0, 0.0], pts])
    ax.plot(*chain.T, "-o", color=color, label=label or "kinematic chain", ms=4)
    ax.scatter(*pts[-1], color="red", s=40, label="needle tip")
    for n, p in enumerate(pts[:4]):
        ax.text(*p, f" J{n + 1}", fontsize=8)
    if markers:
        for name, p in zip(model.marker_names, model.markers_rbf_mm, strict=True):
            ax.scatter(*p, color=MARKER_COLOURS.get(name, "k"), s=60, edgecolors="k")
            ax.text(*p, f" {name}", fontsize=7)
    ax.set_xlabel("RBF x (mm)")
    ax.set_ylabel("RBF y (mm)")
    ax.set_zlabel("RBF z (mm)")
    allp = np.vstack([chain, model.markers_rbf_mm]) if markers else chain
    _equal_axes(ax)
    ax.legend(loc="upper left", fontsize=8)
    return fig


def fig11_marker_cross_section(
    volume,
    centre_dcs_mm,
    found_dcs_mm=None,
    half_width_vox: int = 10,
    ax=None,
    title: str = "Fig. 11: marker, slice through its centre",
):
    """Fig. 11: the slice of ``volume`` through a marker's centre (DCS mm), with the true
    centre (white +) and, if given, the detected one (red +)."""
    if ax is None:
        fig, ax = plt.subplots(figsize=(4, 4))
    fig = ax.figure
    spacing = volume.spacing_mm
    k, i, j = np.round(np.asarray(centre_dcs_mm) / spacing).astype(int)
    i0, j0 = max(i - half_width_vox, 0), max(j - half_width_vox, 0)
    patch = volume.voxels[k, i0 : i + half_width_vox + 1, j0 : j + half_width_vox + 1]
    extent = (
        j0 * spacing[2],
        (j0 + patch.shape[1]) * spacing[2],
        (i0 + patch.shape[0]) * spacing[1],
        i0 * spacing[1],
    )
    ax.imshow(
        patch,
        cmap="gray",
        extent=[e - s / 2 for e, s in zip(extent, spacing[[2, 2, 1, 1]], strict=True)],
    )
    points = [(centre_dcs_mm, "white", "truth")]
    if found_dcs_mm is not None:
        points.append((found_dcs_mm, "red", "detected"))
    for p, colour, label in points:
        ax.plot(p[2], p[1], "+", color=colour, ms=14, label=label)
    ax.set_xlabel("column direction, DCS z (mm)")
    ax.set_ylabel("row direction, DCS y (mm)")
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title(title)
    return fig


# ---------------------------------------------------------------------------- II-D: planning


def mpr_target(views, target_dcs=None, axes=None, titles=None):
    """The three linked MPR views (II-D.1) with the crosshair and the picked target.

    Parameters
    ----------
    views : ``imaging.OrthogonalViews`` (``mpr_slices``).
    target_dcs : (3,) DCS mm, optional: drawn as a red ring where its slice is shown.
    axes : three matplotlib axes, optional (re-drawn in place, for the picker widget).
    titles : dict plane -> title, optional.
    """
    if axes is None:
        fig, axes = plt.subplots(1, 3, figsize=(11, 3.8))
    fig = axes[0].figure
    dcs_axis = {"x_DCS (mm)": 0, "y_DCS (mm)": 1, "z_DCS (mm)": 2}
    for ax, plane in zip(axes, ("yz", "xz", "xy"), strict=True):
        view = views[plane]
        ax.clear()
        ax.imshow(view.image, **view.imshow_kwargs())
        cx, cy = view.crosshair_mm
        ax.axvline(cx, color="yellow", lw=0.6, alpha=0.8)
        ax.axhline(cy, color="yellow", lw=0.6, alpha=0.8)
        if target_dcs is not None:
            t = np.asarray(target_dcs, float)
            tx, ty = (t[dcs_axis[label]] for label in view.axis_labels)
            normal = ({0, 1, 2} - {dcs_axis[label] for label in view.axis_labels}).pop()
            spacing = view.dcs_from_pixel[normal, 2]
            on_slice = abs(t[normal] / spacing - view.slice_index) <= 0.5 + 1e-9
            ax.scatter(  # solid in the target's slice, faint in the others
                [tx],
                [ty],
                s=80,
                facecolors="none",
                edgecolors="red",
                linewidths=1.5,
                alpha=1.0 if on_slice else 0.35,
            )
        ax.set_xlabel(view.axis_labels[0])
        ax.set_ylabel(view.axis_labels[1])
        ax.set_title((titles or {}).get(plane, f"{plane}, slice {view.slice_index}"), fontsize=9)
    fig.tight_layout()
    return fig


def _mesh_surface(ax, mesh, color=(0.82, 0.71, 0.55), alpha=0.22):
    """Draw a trimesh surface, Lambert-shaded, translucent, under everything else."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    normals = np.asarray(mesh.face_normals)
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    shade = 0.55 + 0.45 * np.clip(normals @ light, 0.0, 1.0)
    colours = np.column_stack([np.outer(shade, color), np.full(len(shade), alpha)])
    faces = Poly3DCollection(np.asarray(mesh.triangles), facecolors=colours, edgecolors="none")
    faces.set_zorder(0)
    ax.computed_zorder = False  # lines and points stay visible through the surface
    ax.add_collection3d(faces)
    lo, hi = np.asarray(mesh.bounds)
    for setter, a, b in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), lo, hi, strict=True):
        setter(a, b)


def fig8_entry_point(mesh, entry, ax=None, line_mm: float = 40.0, model: RobotModel = SUNRAM7):
    """Fig. 8: the line along the chosen orientation (red), the vertices nearest it (eq. 20),
    the entry point and the distance through the tissue (blue), in RBF.

    Parameters
    ----------
    mesh : breast surface (trimesh) in RBF mm.
    entry : ``planning.Entry`` (manual: its 25 vertices are drawn; otherwise the entry vertex).
    line_mm : how far the red line extends beyond the entry and the target, mm.
    """
    fig, ax = _axes3d(ax)
    _mesh_surface(ax, mesh)
    e, t, d = entry.entry_rbf_mm, entry.target_rbf_mm, entry.direction
    line = np.stack([e - line_mm * d, t + line_mm * d])
    ax.plot(*line.T, color="red", lw=1.5, label="line along the orientation")
    if entry.vertex_indices is not None:
        v = np.asarray(mesh.vertices)[entry.vertex_indices]
        ax.scatter(*v.T, color="k", s=8, label=f"{len(v)} nearest vertices (eq. 20)")
    ax.plot(
        *np.stack([e, t]).T,
        color="blue",
        lw=3,
        label=f"through tissue: {entry.tissue_depth_mm:.1f} mm",
    )
    ax.scatter(*e, color="orange", s=50, edgecolors="k", label=f"entry ({entry.method})")
    ax.scatter(*t, color="red", s=50, edgecolors="k", label="target")
    ax.set_xlabel("RBF x (mm)")
    ax.set_ylabel("RBF y (mm)")
    ax.set_zlabel("RBF z (mm)")
    _equal_axes(ax)
    ax.set_title("Fig. 8: entry point from the chosen orientation")
    ax.legend(loc="upper left", fontsize=7)
    return fig


def planning_scene(
    q,
    mesh=None,
    markers_rbf_mm=None,
    path_tips_mm=None,
    target_rbf_mm=None,
    ax=None,
    model: RobotModel = SUNRAM7,
):
    """A 3D scene in RBF: the robot's chain at ``q``, the phantom mesh, the markers (ground
    truth and, if given, the calibrated ones) and the planned tip path (Fig. 5 surrogate)."""
    fig = robot_chain(q, model, ax=ax, markers=True, label="Sunram 7 at the target")
    ax = fig.axes[0]
    pts = [np.vstack([[0.0, 0.0, 0.0], joint_points(q, model)]), model.markers_rbf_mm]
    if mesh is not None:
        _mesh_surface(ax, mesh)
        pts.append(np.asarray(mesh.vertices))
    if markers_rbf_mm is not None:
        m = np.asarray(markers_rbf_mm, float)
        ax.scatter(*m.T, marker="x", color="k", s=40, label="markers (calibrated)")
    if path_tips_mm is not None:
        p = np.asarray(path_tips_mm, float)
        ax.plot(*p.T, "-", color="green", lw=1.5, label="planned tip path")
        ax.scatter(*p.T, color="green", s=10)
    if target_rbf_mm is not None:
        ax.scatter(*np.asarray(target_rbf_mm, float), color="red", s=60, marker="*", label="target")
    allp = np.vstack(pts)
    lo, hi = allp.min(axis=0) - 5.0, allp.max(axis=0) + 5.0
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    _equal_axes(ax)
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title("Robot, phantom and markers in RBF")
    return fig


def joint_effect_error_over_iterations(histories, threshold_mm: float = 0.2, ax=None):
    """III-4: the best tip error so far over the iterations of Algorithm 2, one line a trial."""
    if ax is None:
        _, ax = plt.subplots(figsize=(7, 3.6))
    for n, h in enumerate(histories, start=1):
        ax.plot(np.minimum.accumulate(h), label=f"trial {n}", lw=1)
    ax.axhline(threshold_mm, color="k", ls=":", lw=0.8)
    ax.set(
        xscale="symlog",
        yscale="log",
        xlabel="iteration",
        ylabel="best tip error so far (mm)",
        title="Joint-effect search (Algorithm 2): error over iterations",
    )
    ax.legend(ncol=2, fontsize=7)
    return ax.figure


def discretisation_pareto_fronts(
    fronts, table, mean_error_curve, thesis_error_mm: float, match_deg: float, max_angle_deg: float
):
    """Left: tip error against needle angle, the exact Pareto front of each trial with the
    grid and joint-effect results; right: the mean optimal error against the tolerance, with
    the thesis's joint-effect mean and the tolerance at which ours matches it.

    ``mean_error_curve(angles_deg) -> errors_mm`` gives the right panel's curve.
    """
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for n, f in enumerate(fronts, start=1):
        axes[0].step(f["angle_deg"], f["tip_error_mm"], where="post", label=f"trial {n}", lw=1)
    jm = table[table.method == "joint_effect"]
    gm = table[table.method == "grid"]
    axes[0].scatter(
        jm["angle_deg"], jm["tip_error_mm"], marker="x", c="k", label="joint effect", zorder=3
    )
    axes[0].scatter(gm["angle_deg"], gm["tip_error_mm"], marker="+", c="r", label="grid", zorder=3)
    axes[0].set(
        yscale="log", xlabel="needle angle (°)", ylabel="tip error (mm)", title="Pareto fronts"
    )
    axes[0].legend(ncol=2, fontsize=6)
    a = np.linspace(0.05, max_angle_deg, 400)
    axes[1].plot(a, mean_error_curve(a))
    axes[1].axhline(
        thesis_error_mm, color="k", ls=":", label=f"thesis joint effect, {thesis_error_mm:g} mm"
    )
    axes[1].axvline(match_deg, color="g", ls="--", label=f"ours matches at {match_deg:.2f}°")
    axes[1].set(
        xlabel="tolerance (°)",
        ylabel="mean optimal tip error (mm)",
        yscale="log",
        title="Ten trials: optimum against tolerance",
    )
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    return fig


def fig12_realtime_frame(frame, planned_px, segment=None, true_tip_px=None, ax=None, crop_mm=80.0):
    """Fig. 12: a real-time frame at the commanded plane with the planned path in ICS (green).

    Parameters
    ----------
    frame : a ``world.realtime.RealtimeFrame`` (or anything with ``pixels`` and ``plane``).
    planned_px : (k, 2) planned tip positions in the frame's pixels (row, col).
    segment : optional ``feedback.NeedleSegment``: its tip (red) and base (orange).
    true_tip_px : optional (2,) the physical tip (twin only), a white cross.
    crop_mm : side of the square shown around the planned path, mm (None: the whole frame).
    """
    if ax is None:
        fig, ax = plt.subplots(figsize=(6, 6))
    else:
        fig = ax.figure
    planned_px = np.asarray(planned_px, float).reshape(-1, 2)
    sp = frame.plane.pixel_spacing_mm
    rows, cols = frame.pixels.shape
    extent = (-0.5 * sp[1], (cols - 0.5) * sp[1], (rows - 0.5) * sp[0], -0.5 * sp[0])
    ax.imshow(frame.pixels, cmap="gray", extent=extent, vmin=0.0)
    mm = planned_px * sp
    ax.plot(mm[:, 1], mm[:, 0], "-", color="lime", lw=1.5, label="planned path")
    if segment is not None:
        t, b = segment.tip_px * sp, segment.base_px * sp
        ax.plot([b[1], t[1]], [b[0], t[0]], "-", color="tab:red", lw=1.0)
        ax.plot(t[1], t[0], "o", mfc="none", color="tab:red", label="segmented tip")
        ax.plot(b[1], b[0], "s", mfc="none", color="tab:orange", label="segmented entry")
    if true_tip_px is not None:
        tt = np.asarray(true_tip_px) * sp
        ax.plot(tt[1], tt[0], "x", color="white", label="physical tip (twin)")
    if crop_mm is not None:
        c = mm.mean(axis=0)
        ax.set_xlim(c[1] - crop_mm / 2, c[1] + crop_mm / 2)
        ax.set_ylim(c[0] + crop_mm / 2, c[0] - crop_mm / 2)
    ax.set_xlabel("ICS x (mm, along read)")
    ax.set_ylabel("ICS y (mm, along phase)")
    ax.set_title("Fig. 12: real-time slice at the commanded plane")
    ax.legend(loc="lower right", fontsize=8)
    return fig


def fig13_path_vs_needle(data: dict, ax=None):
    """Fig. 13: the planned path (green), the segmented tips and their least-squares line
    (red), and the needle of the evaluation scan (purple), in RBF (mm).

    ``data`` is ``studies.path_execution.fig13_data(run)``.
    """
    if ax is None:
        fig = plt.figure(figsize=(7, 6))
        ax = fig.add_subplot(projection="3d")
    else:
        fig = ax.figure
    p = np.asarray(data["planned_tips_rbf_mm"])
    ax.plot(*p.T, "-o", color="tab:green", ms=3, label="planned path (FK)")
    o = np.asarray(data["observed_rbf_mm"])
    ax.plot(*o.T, "-", color="tab:purple", lw=2, label="needle in the evaluation scan")
    s = np.asarray(data["segmented_tips_rbf_mm"]).reshape(-1, 3)
    if len(s):
        ax.scatter(*s.T, color="tab:red", s=6, label="segmented tips")
    if "segmented_line_rbf_mm" in data:
        ax.plot(
            *np.asarray(data["segmented_line_rbf_mm"]).T,
            "-",
            color="tab:red",
            lw=1.5,
            label="least-squares line of the tips",
        )
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title("Fig. 13: planned path vs segmented tips vs the needle (RBF)")
    ax.legend(fontsize=8)
    return fig


def fig14_kalman_replay(mset, result, axes=None):
    """Fig. 14 (a: re-orientation, b: insertion): measured states (red), estimates (blue),
    predictions (black), lighter to darker by iteration, with the planned path (green) and the
    evaluation-scan needle (purple), in RBF (mm).

    ``mset`` is a ``studies.kalman_replay.MeasurementSet``, ``result`` its ``ReplayResult``.
    """
    from matplotlib import cm

    if axes is None:
        fig = plt.figure(figsize=(12, 5.5))
        axes = [fig.add_subplot(1, 2, i + 1, projection="3d") for i in range(2)]
    fig = axes[0].figure
    n = len(mset.planned)
    shades = np.linspace(0.4, 1.0, n)
    point, direction = mset.needle
    for ax, strategy, letter in zip(axes, ("reorientation", "insertion"), "ab", strict=True):
        plan = mset.planned[:, :3]
        ax.plot(*plan.T, "-", color="tab:green", lw=1.5, label="planned path")
        s = np.linspace(-5.0, 50.0, 2)
        needle = point + s[:, None] * direction
        ax.plot(*needle.T, "-", color="tab:purple", lw=2, label="needle (evaluation scan)")
        z = result.measurements
        x = result.estimates[strategy]
        pr = result.predictions[strategy]
        for i in range(n):
            for state, cmap, length, lab in (
                (z[i], cm.Reds, 10.0, "measured"),
                (x[i], cm.Blues, 10.0, "estimated"),
                (pr[i], cm.Greys, 5.0, "predicted"),
            ):
                c = cmap(shades[i])
                o = state[3:] / np.linalg.norm(state[3:])
                seg = np.stack([state[:3] - length * o, state[:3]])
                ax.plot(*seg.T, "-", color=c, lw=1.2)
                ax.scatter(*state[:3], color=c, s=14, label=lab if i == n - 1 else None)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.set_title(f"Fig. 14{letter}: {strategy}")
    axes[0].legend(fontsize=7, loc="upper left")
    return fig


def final_tip_error_by_world(table, worlds=None):
    """``final_tip_error_distribution`` for every world of a ``studies.across_worlds.run_worlds``
    table, side by side (one panel a world, open and closed loop in each)."""
    worlds = list(dict.fromkeys(table["world"])) if worlds is None else list(worlds)
    fig, axes = plt.subplots(1, len(worlds), figsize=(4.6 * len(worlds), 4.2), sharey=True)
    for ax, world in zip(np.atleast_1d(axes), worlds, strict=True):
        t = table[table["world"] == world]
        final_tip_error_distribution(t[t["loop"] == "open"], t[t["loop"] == "closed"], ax=ax)
        ax.set_title(f"world {world!r}")
    fig.tight_layout()
    return fig


def final_tip_error_distribution(open_table, closed_table, ax=None, thresholds_mm=(1.5, 3.0)):
    """The final tip error of seeded procedures, open loop against closed (beyond the thesis):
    empirical distribution functions with the 1.5 mm and 3 mm marks; the legend counts the
    verified procedures (issue 19: an unverified one is no success, whatever its error).

    ``open_table`` and ``closed_table`` are ``studies.closed_loop.run_procedures`` tables.
    """
    if ax is None:
        fig, ax = plt.subplots(figsize=(7, 4.5))
    else:
        fig = ax.figure
    for table, label, color in (
        (open_table, "open loop (feed-forward)", "tab:red"),
        (closed_table, "closed loop", "tab:blue"),
    ):
        e = np.sort(table["final_tip_error_mm"].to_numpy(float))
        verified = int(table["verified"].sum()) if "verified" in table else 0
        ax.step(
            e,
            np.arange(1, len(e) + 1) / len(e),
            where="post",
            color=color,
            label=f"{label}, n = {len(e)}, {verified} verified",
        )
    for t in thresholds_mm:
        ax.axvline(t, color="grey", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_xlabel("final tip error to the lesion centre (mm)")
    ax.set_ylabel("share of procedures")
    ax.set_title("Final tip error of simulated procedures")
    ax.legend(fontsize=8)
    return fig
