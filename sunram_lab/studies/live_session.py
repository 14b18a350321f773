"""One live session (notebook 07): its times at the lab's pace, and its numbers beside III-5.

A session on the twin at ``pace="fast"`` runs the robot's cycles ten times faster than the
lab's board; ``lab_pace`` puts the run back at the lab's pace from its log: the calibration
scan takes III-5's 1:32, every intra-operative move its cycles at the board's 10 Hz
(``ControllerSettings.cycle_s``, II-D.3) and everything else (frames, segmentation, the
filter, planning) the wall time it took. On the real devices or the twin at
``pace="realtime"`` the log's wall times are the lab's already.

``session_comparisons`` says what the session's numbers are beside the thesis (III-5's
10:32 min operation, of it 1:32 the scan), with their verdicts and reasons.
"""

from __future__ import annotations

import dataclasses

from .. import thesis
from ..hardware.controller import ControllerSettings
from ..report import Comparison

__all__ = ["LabPace", "SessionTimes", "lab_pace", "session_comparisons"]


@dataclasses.dataclass(frozen=True)
class LabPace:
    """The lab's pace (the defaults: the thesis's).

    Attributes
    ----------
    cycle_s : the board's cycle, s (II-D.3: 10 Hz set-points).
    scan_s : the calibration scan's duration, s (III-5: 1:32).
    """

    cycle_s: float = ControllerSettings().cycle_s
    scan_s: float = dataclasses.field(
        default_factory=lambda: thesis.value("path_calibration_scan_time")
    )


@dataclasses.dataclass(frozen=True)
class SessionTimes:
    """A session's phase times as run and at the lab's pace (``lab_pace``).

    Attributes
    ----------
    as_run : ``{phase: wall s}`` (``session.session.phase_times``).
    at_lab_pace : the same phases at the lab's pace (equal to ``as_run`` for a real-time run).
    operation_s : calibration scan to needle at the target (scan + preop + intraop) at the
        lab's pace, s: III-5's "operation time".
    realtime : the log was written at the lab's pace (the real devices, or ``pace="realtime"``).
    """

    as_run: dict
    at_lab_pace: dict
    operation_s: float
    realtime: bool


def lab_pace(events, times: dict, realtime: bool, pace: LabPace = LabPace()) -> SessionTimes:
    """A session's phase times at the lab's pace (module docstring).

    Parameters
    ----------
    events : the session's log (``session.log.read_events``).
    times : its ``phase_times``.
    realtime : the log was written at the lab's pace.
    """
    if realtime:
        lab = dict(times)
    else:
        lab = dict(times)
        lab["scan"] = pace.scan_s
        for phase in ("intraop", "postop"):
            if phase not in times:
                continue
            moves = [e for e in events if e["kind"] == "done" and e.get("phase") == phase]
            other_s = times[phase] - sum(e["seconds"] for e in moves)  # frames, filter, ...
            lab[phase] = sum(e["cycles"] for e in moves) * pace.cycle_s + other_s
    operation = sum(lab.get(k, 0.0) for k in ("scan", "preop", "intraop"))
    return SessionTimes(dict(times), lab, operation, realtime)


def session_comparisons(
    times: SessionTimes,
    final_tip_error_mm: float,
    reinsertions: int,
    replay_exact: bool,
    thesis_operation_s: float,
    thesis_scan_s: float,
    truth: str = "twin truth",
) -> list:
    """The session's numbers beside III-5 (module docstring)."""
    out = [
        Comparison(
            f"final tip error of the closed-loop session ({truth})",
            None,
            final_tip_error_mm,
            "mm",
            "IV-F",
            verdict="beyond the thesis",
        ),
        Comparison("re-insertions of the session", None, reinsertions, "", "IV-F"),
        Comparison(
            "operation time, calibration scan to needle at the target (lab pace)",
            thesis_operation_s,
            times.operation_s,
            "s",
            "III-5",
            verdict="documented deviation",
            reason="no hand-picked target and orientation or manual steps (the click is "
            "replayed); the closed loop stages, re-inserts and retracts where III-5 ran its "
            "path once open loop",
        ),
    ]
    if times.realtime:
        out.append(
            Comparison(
                "calibration scan time",
                thesis_scan_s,
                times.as_run["scan"],
                "s",
                "III-5",
                verdict="consistent by construction",
                tolerance=10.0,
                reason="the twin's scan is paced to III-5's 1:32",
            )
        )
    else:
        out.append(
            Comparison(
                "whole session on the twin at full speed", None, sum(times.as_run.values()), "s"
            )
        )
    out.append(
        Comparison(
            "the replay rebuilds the logged estimates (1 = exactly)", None, float(replay_exact)
        )
    )
    return out
