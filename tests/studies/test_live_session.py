"""Notebook 07's numbers from its log: the lab's pace and the live plot (issue 17)."""

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from sunram_lab.figures.live import LiveNeedlePlot
from sunram_lab.studies.live_session import LabPace, lab_pace, session_comparisons

EVENTS = [
    {"kind": "done", "phase": "intraop", "cycles": 30, "seconds": 0.3, "t_mono_s": 1.0},
    {"kind": "done", "phase": "intraop", "cycles": 20, "seconds": 0.2, "t_mono_s": 2.0},
    {"kind": "done", "phase": "postop", "cycles": 10, "seconds": 0.1, "t_mono_s": 3.0},
]
TIMES = {"scan": 1.0, "preop": 4.0, "intraop": 6.0, "postop": 0.5}


def test_a_fast_run_is_put_back_at_the_boards_pace():
    t = lab_pace(EVENTS, TIMES, realtime=False, pace=LabPace(cycle_s=0.1, scan_s=92.0))
    # intraop: 50 cycles at 100 ms, plus the 5.5 s that were not moves
    assert t.at_lab_pace["intraop"] == pytest.approx(50 * 0.1 + (6.0 - 0.5))
    assert t.at_lab_pace["postop"] == pytest.approx(10 * 0.1 + 0.4)
    assert t.at_lab_pace["scan"] == 92.0 and t.at_lab_pace["preop"] == 4.0
    assert t.operation_s == pytest.approx(92.0 + 4.0 + 10.5)
    assert t.as_run == TIMES


def test_a_realtime_run_is_the_labs_pace_already():
    t = lab_pace(EVENTS, TIMES, realtime=True)
    assert t.at_lab_pace == TIMES and t.operation_s == pytest.approx(11.0)
    quantities = [c.quantity for c in session_comparisons(t, 0.5, 1, True, 632.0, 92.0)]
    assert "calibration scan time" in quantities  # checked against III-5's 1:32 only then


def test_the_default_scan_time_is_the_thesis_s():
    from sunram_lab import thesis

    assert LabPace().scan_s == thesis.value("path_calibration_scan_time")


class Handle:
    def __init__(self):
        self.updates = 0

    def update(self, fig):
        self.updates += 1


def test_live_plot_redraws_on_stages_at_most_every_interval():
    track = {
        "entry_rbf_mm": np.zeros(3),
        "direction": np.array([0.0, 1.0, 0.0]),
        "target_rbf_mm": np.array([0.0, 50.0, 0.0]),
        "commanded_tips": np.zeros((0, 3)),
        "measured_tips": np.zeros((0, 3)),
        "estimated_tips": np.zeros((0, 3)),
    }
    seen = []
    handle = Handle()
    plot = LiveNeedlePlot(lambda events: seen.append(len(events)) or track, handle=handle)
    for t, kind in [
        (0.0, "loop"),
        (0.2, "segment"),
        (0.3, "command"),
        (0.8, "loop"),
        (0.9, "loop"),
    ]:
        plot({"kind": kind, "t_mono_s": t})
    assert plot.redraws == 2 and handle.updates == 2  # at 0.0 and 0.8: 0.2 and 0.9 too soon
    assert seen == [1, 4]
    plot.finish()
    assert plot.redraws == 3 and seen[-1] == 5
