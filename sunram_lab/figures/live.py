"""The live session's plots (notebook 07, ``sunram-lab session``): the needle against the plan,
redrawn from the log as it is written, and the phases' wall times. Each takes an optional
``ax`` and returns the figure, like ``figures.thesis``."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

__all__ = ["session_needle_vs_plan", "session_phase_times", "LiveNeedlePlot"]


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
        empty), as ``session.session.needle_track`` gives them.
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
    runs : ``{label: {phase: seconds}}`` (``session.session.phase_times``).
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


class LiveNeedlePlot:
    """``session_needle_vs_plan`` redrawn while a session's log is written (notebook 07).

    Pass it to ``EventLog.observe``: every event is kept, and on a segmented frame or a loop
    stage, at most every ``min_interval_s`` of the log's clock, the figure is redrawn from the
    events so far and pushed to ``handle`` (IPython's ``display(fig, display_id=True)``; None:
    no display, e.g. in a script). ``finish`` draws the whole log once more and closes the
    figure.

    Parameters
    ----------
    track : events -> the track ``session_needle_vs_plan`` draws (``session.session.needle_track``).
    events : the log's events before observing starts (the plan's).
    handle : a display handle with ``update(fig)``, or None.
    min_interval_s : the shortest time between two redraws, s of the log's monotonic clock.
    """

    def __init__(self, track, events=(), handle=None, min_interval_s: float = 0.5, ax=None):
        if ax is None:
            self.figure, self.ax = plt.subplots(figsize=(8, 3.6))
        else:
            self.figure, self.ax = ax.figure, ax
        self.track, self.handle, self.min_interval_s = track, handle, float(min_interval_s)
        self.events = list(events)
        self.redraws = 0
        self._drawn_at = -np.inf

    def __call__(self, event: dict) -> None:
        self.events.append(event)
        if event["kind"] in ("segment", "loop") and (
            event["t_mono_s"] - self._drawn_at > self.min_interval_s
        ):
            self._drawn_at = event["t_mono_s"]
            self._draw(self.events)

    def _draw(self, events) -> None:
        session_needle_vs_plan(self.track(events), ax=self.ax)
        self.redraws += 1
        if self.handle is not None:
            self.handle.update(self.figure)

    def finish(self, events=None) -> None:
        """Draw ``events`` (default: all observed) once more and close the figure."""
        self._draw(self.events if events is None else list(events))
        plt.close(self.figure)
