"""``sunram-lab session``: the procedure headless on the twin as its own process; the process
killed (SIGKILL) mid-procedure and resumed from its log ends at the target as if uninterrupted."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sunram_lab.cli import main
from sunram_lab.session.log import read_events

CLI = [sys.executable, "-c", "import sys; from sunram_lab.cli import main; sys.exit(main())"]
ENV = {k: v for k, v in os.environ.items() if "proxy" not in k.lower()}


def _gone(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] == "Z"


pytestmark = pytest.mark.usefixtures("nothing_left_behind")


def _twin_pid(folder: Path) -> int:
    config = next(e for e in read_events(folder) if e["kind"] == "config")
    return int(config["twin"]["pid"])


def _intraop_dones(folder: Path) -> int:
    path = folder / "events.jsonl"
    if not path.exists():
        return 0
    text = path.read_text()
    return sum(1 for line in text.splitlines() if '"kind": "done"' in line and "intraop" in line)


def test_sigkill_mid_procedure_then_resume_ends_as_if_uninterrupted(tmp_path):
    # the classical segmenter (stateless): over the wire which frames arrive depends on the
    # machine's load, and the finder's memory of them makes a resumed run's decisions follow
    # that more (once 3 re-insertions against 1); its resume is pinned in process
    # (tests/session/test_needle_calibration.py: the calibration back, the replayed frames shown)
    common = ["session", "--twin", "--seed", "1", "--json", "--segmenter", "classical"]
    whole = subprocess.run(
        CLI + common + ["--log", str(tmp_path / "whole")],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=240,
    )
    assert whole.returncode == 0, whole.stderr
    reference = json.loads(whole.stdout)
    assert reference["status"] == "completed" and reference["tip_error_source"] == "twin truth"
    assert set(reference["phases"]) == {"scan", "preop", "intraop", "postop"}
    assert _gone(_twin_pid(tmp_path / "whole"))  # the session that finished stopped its twin

    folder = tmp_path / "killed"
    proc = subprocess.Popen(
        CLI + common + ["--log", str(folder)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    try:
        deadline = time.monotonic() + 180
        while _intraop_dones(folder) < 8:
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    twin = _twin_pid(folder)
    assert not _gone(twin)  # the twin outlived the session, holding the robot
    before = read_events(folder)
    acknowledged = [e["steps"] for e in before if e["kind"] == "done" and e["phase"] == "intraop"]
    try:
        resumed = subprocess.run(
            CLI + ["session", "--resume", str(folder), "--json"],
            capture_output=True,
            text=True,
            env=ENV,
            timeout=240,
        )
    finally:
        if not _gone(twin):
            os.kill(twin, signal.SIGTERM)
    assert resumed.returncode == 0, resumed.stderr
    out = json.loads(resumed.stdout)
    assert out["status"] == "completed" and out["log"] == str(folder)
    assert abs(out["final_tip_error_mm"] - reference["final_tip_error_mm"]) <= 0.5
    assert out["reinsertions"] == reference["reinsertions"]
    assert _gone(twin)  # the resumed session stopped the twin the first one started
    events = read_events(folder)
    sent = [e["steps"] for e in events if e["kind"] == "command" and e["phase"] == "intraop"]
    # no acknowledged move sent again: the log's commands are the loop's, in order, the one in
    # flight at the kill (if any) completed once after the resync
    assert sent[: len(acknowledged)] == acknowledged
    rest = sent[len(acknowledged) :]
    unacknowledged = len(
        [e for e in before if e["kind"] == "command" and e["phase"] == "intraop"]
    ) - len(acknowledged)
    assert unacknowledged in (0, 1)
    if unacknowledged:
        assert rest[0] == rest[1]
    loop = next(e for e in events if e["kind"] == "loop")
    assert loop["commands"] == len(sent) - unacknowledged
    assert [e["kind"] for e in events].count("resume") == 1
    assert sum(out["phases"].values()) > 0


def test_session_needs_devices_and_a_log_to_resume(tmp_path, capsys):
    assert main(["session"]) == 2
    assert "--twin or --config" in capsys.readouterr().err
    assert main(["session", "--config", str(tmp_path / "none.json")]) == 2
    assert "lab config" in capsys.readouterr().err
    assert main(["session", "--resume", str(tmp_path)]) == 2
    assert "no session log" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["session", "--twin", "--config", "x.json"])  # one or the other


def test_the_needle_calibration_follows_the_segmenter_and_the_devices(tmp_path, capsys):
    import argparse

    import numpy as np

    from sunram_lab.cli.session import (
        UNCALIBRATED_NEEDLE,
        _needle_calibration,
        _recorded_calibration,
    )
    from sunram_lab.session.lab import LabConfig

    def args(**kw):
        return argparse.Namespace(**{"needle_calibration": None, "no_needle_calibration": False,
                                     **kw})  # fmt: skip

    twin = LabConfig("tty", "https://h:1", "wss://h:2", insecure=True, needle_segmenter="finder",
                     twin={"seed": 3, "preset": "thesis", "world": None})  # fmt: skip
    assert callable(_needle_calibration(args(), twin))  # the twin images its own needle
    assert capsys.readouterr().err == ""
    recorded = object()
    assert _needle_calibration(args(), twin, recorded) is recorded
    lab = LabConfig("tty", "https://h:1", "wss://h:2", insecure=True, needle_segmenter="finder")
    for config, kw in (
        (lab, {}),  # the lab without its recording
        (twin, {"no_needle_calibration": True}),
        (LabConfig("tty", "https://h:1", "wss://h:2", insecure=True, twin=twin.twin), {}),
    ):
        assert _needle_calibration(args(**kw), config) is None
        assert capsys.readouterr().err.strip() == UNCALIBRATED_NEEDLE
    # a recording that cannot be used is refused before anything is scanned
    path = tmp_path / "needle.npz"
    path.write_bytes(b"")
    for kw, segmenter, service, match in (
        ({"no_needle_calibration": True}, "finder", "", "not both"),
        ({}, "finder", "127.0.0.1:9", "segmentation service"),
        ({}, "classical", "", "classical segmenter cannot be calibrated"),
        ({}, "finder", "", "not readable"),
    ):
        loaded, problem = _recorded_calibration(args(needle_calibration=path, **kw), segmenter,
                                                service)  # fmt: skip
        assert loaded is None and match in problem
    assert _recorded_calibration(args(), "classical", "") == (None, None)
    np.savez(tmp_path / "partial.npz", pixels=np.zeros((1, 4, 4)))
    _, problem = _recorded_calibration(args(needle_calibration=tmp_path / "partial.npz"),
                                       "finder", "")  # fmt: skip
    assert "missing" in problem
