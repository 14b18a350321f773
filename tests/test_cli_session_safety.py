"""``sunram-lab session`` as a process, against the twin as its own process: a signal ends in a
safe stop and no twin left (SIGTERM mid-procedure, SIGINT in the pre-operative phase, either
or SIGKILL during the twin's start); resume trusts nothing a log says; a log folder is never
reused."""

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
from sunram_lab.session.log import EventLog, read_events

CLI = [sys.executable, "-c", "import sys; from sunram_lab.cli import main; sys.exit(main())"]
ENV = {k: v for k, v in os.environ.items() if "proxy" not in k.lower()}

pytestmark = pytest.mark.usefixtures("nothing_left_behind")


def _gone(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] == "Z"


def _twins_of(folder: Path) -> list[int]:
    """The live twin processes of the session logging to ``folder`` (their command line names
    the tty link in ``folder/twin``)."""
    link = str(folder / "twin" / "sunram-tty").encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if link in cmdline and not _gone(int(entry.name)):
            pids.append(int(entry.name))
    return pids


def _wait_for(predicate, proc, timeout_s: float = 180.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def _count(folder: Path, needle: str) -> int:
    path = folder / "events.jsonl"
    if not path.exists():
        return 0
    return sum(1 for line in path.read_text().splitlines() if needle in line)


def _session(folder: Path) -> subprocess.Popen:
    return subprocess.Popen(
        CLI + ["session", "--twin", "--seed", "1", "--json", "--log", str(folder)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )


def _finish(proc: subprocess.Popen, timeout_s: float = 60.0) -> tuple[str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return out, err


@pytest.fixture
def folder(tmp_path):
    """The session's log folder; after the test (its assertions), any twin of it is killed, so
    none is left even by a failing test."""
    yield tmp_path / "log"
    for pid in _twins_of(tmp_path / "log"):
        os.kill(pid, signal.SIGKILL)


def _no_twin_within(folder: Path, seconds: float = 15.0) -> None:
    deadline = time.monotonic() + seconds
    while _twins_of(folder) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _twins_of(folder)


def _start_time(pid: int) -> int:
    """/proc/PID/stat field 22: the process's start, clock ticks after boot."""
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])


def _twin_pid(folder: Path) -> int:
    return int(next(e for e in read_events(folder) if e["kind"] == "config")["twin"]["pid"])


def test_sigterm_mid_procedure_stops_safely_exits_143_and_stops_the_twin(folder):
    proc = _session(folder)
    try:
        _wait_for(lambda: _count(folder, '"kind": "done"') >= 6, proc)
        twin = _twin_pid(folder)
        proc.send_signal(signal.SIGTERM)
    finally:
        out, err = _finish(proc)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "SIGTERM" in err
    assert f"twin (pid {twin}) stopped" in err
    events = read_events(folder)
    abort = [e for e in events if e["kind"] == "abort"]
    assert len(abort) == 1 and abort[0]["signal"] == "SIGTERM"
    assert abort[0]["phase"] == "intraop" and abort[0]["action"] == "hold"
    assert abort[0]["scanner_released"]
    after = events[events.index(abort[0]) - 3 :]
    assert any(e["kind"] == "stop" and e["sent"] for e in after)  # STOP to the board
    assert any(e["kind"] == "wire" and e.get("frame") == "STOP" for e in events)
    assert _gone(twin)
    _no_twin_within(folder, 1.0)


def test_sigint_in_the_preoperative_phase_exits_130_and_stops_the_twin(folder):
    proc = _session(folder)
    try:
        _wait_for(lambda: _count(folder, '"phase": "preop", "state": "start"') >= 1, proc)
        twin = _twin_pid(folder)
        proc.send_signal(signal.SIGINT)
    finally:
        out, err = _finish(proc)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    abort = [e for e in read_events(folder) if e["kind"] == "abort"]
    assert len(abort) == 1 and abort[0]["signal"] == "SIGINT" and abort[0]["phase"] == "preop"
    assert abort[0]["action"] == "none" and abort[0]["scanner_released"]  # nothing had moved
    assert _gone(twin)
    _no_twin_within(folder, 1.0)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_a_kill_during_the_twins_start_leaves_no_twin(folder, sig):
    proc = _session(folder)
    try:
        _wait_for(lambda: _twins_of(folder), proc, 60.0)  # the twin is starting
        assert not (folder / "twin" / "twin.out").read_text()  # not ready yet
        proc.send_signal(sig)
    finally:
        out, err = _finish(proc)
    assert proc.returncode == (143 if sig == signal.SIGTERM else -9), err
    assert "Traceback" not in err
    _no_twin_within(folder)


def test_resume_never_signals_a_process_the_log_names_that_is_not_its_twin(tmp_path, capsys):
    foreign = subprocess.Popen(["sleep", "60"])
    try:
        start = _start_time(foreign.pid)
        cases = {
            "old": {"pid": foreign.pid},  # a log without the twin's identity
            "token": {"pid": foreign.pid, "token": "0" * 32, "start_time": start},
            "start": {"pid": foreign.pid, "token": "0" * 32, "start_time": start + 1},
        }
        for name, twin in cases.items():
            folder = tmp_path / name
            with EventLog(folder) as log:
                config = {"serial": "/dev/null", "accessi": "https://127.0.0.1:1"}
                config |= {"accessi_ws": "wss://127.0.0.1:2", "accessi_certificate": "c.pem"}
                twin |= {"seed": 1, "preset": "thesis", "pace": "fast"}
                log.append("config", pace="fast", **config, twin=twin)
                log.append("plan", target_rbf_mm=[0, 0, 0])
            assert main(["session", "--resume", str(folder)]) == 2
            err = capsys.readouterr().err
            assert f"pid {foreign.pid}" in err and "not signalled" in err, err
            time.sleep(0.2)
            assert foreign.poll() is None, name  # alive: never signalled
    finally:
        foreign.kill()
        foreign.wait()
    # a twin that died is reported as dead, not as "keeps running"
    from sunram_lab.twin.process import TwinProcess

    assert "is dead" in (TwinProcess.check_identity({"pid": foreign.pid}) or "")


def test_a_log_folder_that_holds_a_session_is_refused_unless_resumed(tmp_path, capsys):
    folder = tmp_path / "log"
    with EventLog(folder) as log:
        log.append("config", pace="fast", serial="x")
    before = (folder / "events.jsonl").read_text()
    assert main(["session", "--twin", "--log", str(folder)]) == 2
    err = capsys.readouterr().err
    assert "already holds a session" in err and f"--resume {folder}" in err
    assert (folder / "events.jsonl").read_text() == before  # nothing appended
    assert not (folder / "twin").exists()  # no twin started
    # two sessions in one folder (an older version appended): resume refuses to guess
    with EventLog(folder) as log:
        log.append("config", pace="fast", serial="y")
    assert main(["session", "--resume", str(folder)]) == 2
    assert "2 sessions" in capsys.readouterr().err
    json.loads(json.dumps(read_events(folder)))
