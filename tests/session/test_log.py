"""The event log: durable lines, numbering that continues, a crash-cut last line dropped."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sunram_lab.session.log import EventLog, read_events


def test_events_are_numbered_timed_and_jsonable(tmp_path):
    with EventLog(tmp_path) as log:
        log.append("command", steps=np.array([1, 2, 3, 4, -5]), seq_no=np.int64(7))
        log.append("ack", steps=[1, 2, 3, 4, -5])
    events = read_events(tmp_path)
    assert [e["seq"] for e in events] == [0, 1]
    assert events[0]["steps"] == [1, 2, 3, 4, -5] and events[0]["seq_no"] == 7
    assert events[1]["t_mono_s"] >= events[0]["t_mono_s"]


def test_a_reopened_log_continues_its_numbering(tmp_path):
    with EventLog(tmp_path) as log:
        log.append("a")
    with EventLog(tmp_path) as log:
        assert log.append("b")["seq"] == 1
    assert [e["kind"] for e in read_events(tmp_path)] == ["a", "b"]


def test_a_line_cut_by_a_crash_is_dropped_and_the_log_goes_on(tmp_path):
    with EventLog(tmp_path) as log:
        log.append("done", steps=[0, 0, 0, 0, 0])
    with open(tmp_path / "events.jsonl", "a") as fh:
        fh.write('{"seq": 1, "kind": "comm')  # the process died mid-write
    assert [e["kind"] for e in read_events(tmp_path)] == ["done"]
    with EventLog(tmp_path) as log:
        log.append("resumed")
    assert [e["kind"] for e in read_events(tmp_path)] == ["done", "resumed"]


def test_an_event_survives_a_killed_process(tmp_path):
    """Written in a child that is SIGKILLed right after ``append`` returns: the line is there."""
    code = (
        "import os, signal, sys\n"
        "from sunram_lab.session.log import EventLog\n"
        f"log = EventLog({str(tmp_path)!r})\n"
        "log.append('command', steps=[5, 0, 0, 0, 0])\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], timeout=60)
    assert proc.returncode == -9
    assert read_events(tmp_path)[0]["steps"] == [5, 0, 0, 0, 0]


def test_frames_go_to_a_side_file(tmp_path):
    with EventLog(tmp_path) as log:
        event = log.save_frame(np.arange(12, dtype=np.uint16).reshape(3, 4), t_acquired_s=1.5)
    with np.load(tmp_path / event["pixels_file"]) as data:
        assert data["pixels"].shape == (3, 4)
    assert read_events(tmp_path)[0]["t_acquired_s"] == 1.5


def test_a_damaged_log_is_refused_with_its_line(tmp_path):
    (tmp_path / "events.jsonl").write_text(json.dumps({"seq": 0}) + "\nnot json\n{}\n")
    with pytest.raises(ValueError, match="line 2 is not JSON"):
        read_events(tmp_path)


def test_a_missing_log_says_what_to_give(tmp_path):
    with pytest.raises(FileNotFoundError, match="--log DIR"):
        read_events(tmp_path / "nowhere")


def test_non_finite_values_are_refused(tmp_path):
    with EventLog(tmp_path) as log, pytest.raises(ValueError):
        log.append("estimate", tip_rbf_mm=[float("nan"), 0.0, 0.0])
