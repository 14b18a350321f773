"""Figures of the feedback experiments (thesis Fig. 12 and Fig. 13), in the style of
``sunram_lab.figures``: each takes an optional ``ax`` and returns the figure."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

__all__ = ["fig12_realtime_frame", "fig13_path_vs_needle"]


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
