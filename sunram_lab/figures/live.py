"""Figures of the feedback experiments (thesis Fig. 12 and Fig. 13), in the style of
``sunram_lab.figures``: each takes an optional ``ax`` and returns the figure."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

__all__ = [
    "fig12_realtime_frame",
    "fig13_path_vs_needle",
    "fig14_kalman_replay",
    "final_tip_error_distribution",
    "session_needle_vs_plan",
    "session_phase_times",
]


def fig12_realtime_frame(frame, planned_px, segment=None, true_tip_px=None, ax=None, crop_mm=80.0):
    """Fig. 12: a real-time frame at the commanded plane with the planned path in ICS (green).

    Parameters
    ----------
    frame : a ``sim.realtime.RealtimeFrame`` (or anything with ``pixels`` and ``plane``).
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


def final_tip_error_distribution(open_table, closed_table, ax=None, thresholds_mm=(1.5, 3.0)):
    """The final tip error of seeded procedures, open loop against closed (beyond the thesis):
    empirical distribution functions with the 1.5 mm and 3 mm marks.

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
        ax.step(
            e,
            np.arange(1, len(e) + 1) / len(e),
            where="post",
            color=color,
            label=f"{label}, n = {len(e)}",
        )
    for t in thresholds_mm:
        ax.axvline(t, color="grey", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_xlabel("final tip error to the lesion centre (mm)")
    ax.set_ylabel("share of procedures")
    ax.set_title("Final tip error of simulated procedures")
    ax.legend(fontsize=8)
    return fig


def session_needle_vs_plan(track: dict, ax=None):
    """A session's needle against its plan: depth along the planned needle line from the entry
    (mm) against the distance from that line (mm), for the commanded tip (grey, the forward
    kinematics of every acknowledged set-point), the segmented tips (red, each frame's needle
    through the calibration) and the filter's estimates (blue, one per stage); the target at
    the end of the line (green). Drawn live while a session runs (call again with the events
    so far) and at its end.

    Parameters
    ----------
    track : ``{"entry_rbf_mm", "direction", "target_rbf_mm"}`` (3,) each, and (N, 3) RBF mm
        arrays ``"commanded_tips"``, ``"measured_tips"``, ``"estimated_tips"`` (any may be
        empty), as ``session.procedure.needle_track`` gives them.
    """
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 3.6))
    else:
        fig = ax.figure
        ax.clear()
    entry = np.asarray(track["entry_rbf_mm"], float)
    d = np.asarray(track["direction"], float)
    d = d / np.linalg.norm(d)

    def along_off(points):
        p = np.asarray(points, float).reshape(-1, 3) - entry
        a = p @ d
        return a, np.linalg.norm(p - np.outer(a, d), axis=1)

    depth = float((np.asarray(track["target_rbf_mm"], float) - entry) @ d)
    ax.plot([0.0, depth], [0.0, 0.0], "-", color="lime", lw=2, label="planned line")
    ax.plot(depth, 0.0, "*", color="green", ms=12, label="target")
    a, o = along_off(track["commanded_tips"])
    ax.plot(a, o, ".-", color="0.6", lw=0.8, ms=3, label="commanded tip")
    a, o = along_off(track["measured_tips"])
    ax.plot(a, o, "x", color="tab:red", label="segmented tip")
    a, o = along_off(track["estimated_tips"])
    ax.plot(a, o, "o", mfc="none", color="tab:blue", label="estimate (filter)")
    ax.set_xlim(-0.25 * depth, 1.15 * depth)
    ax.set_ylim(bottom=-1.0)
    ax.set_xlabel("depth along the planned needle line from the entry (mm)")
    ax.set_ylabel("distance from the line (mm)")
    ax.set_title("needle against the plan")
    ax.legend(loc="upper left", fontsize=8, ncol=2)
    return fig


def session_phase_times(runs: dict, thesis_total_s: float, thesis_scan_s: float, ax=None):
    """Phase wall times of sessions beside the thesis's operation time (III-5: 10:32 min, of
    it the calibration scan 1:32 min): one stacked bar per run.

    Parameters
    ----------
    runs : ``{label: {phase: seconds}}`` (``session.procedure.phase_times``).
    thesis_total_s, thesis_scan_s : the thesis's operation and calibration-scan times, s.
    """
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 2.8))
    else:
        fig = ax.figure
    rows = {"thesis III-5": {"scan": thesis_scan_s, "rest": thesis_total_s - thesis_scan_s}}
    rows.update(runs)
    colours = {"scan": "tab:purple", "preop": "tab:blue", "intraop": "tab:orange"}
    colours.update({"postop": "tab:green", "rest": "0.7"})
    labelled = set()
    for y, phases in enumerate(rows.values()):
        left = 0.0
        for name, seconds in phases.items():
            ax.barh(
                y,
                seconds / 60.0,
                left=left,
                color=colours.get(name, "0.4"),
                label=None if name in labelled else name,
            )
            labelled.add(name)
            left += seconds / 60.0
        m, sec = divmod(int(round(left * 60.0)), 60)
        ax.text(left, y, f" {m}:{sec:02d} min", va="center", fontsize=8)
    ax.set_yticks(range(len(rows)), list(rows))
    ax.invert_yaxis()
    ax.set_xlabel("wall time (min)")
    ax.set_title("phase times beside the thesis's operation time")
    ax.legend(loc="lower right", fontsize=8, ncol=5)
    return fig
