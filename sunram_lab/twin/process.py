"""The twin as a process of its own, as the lab's devices are to a session.

``TwinProcess`` starts ``sunram-lab twin`` in its own process (a new process group, its output
in files of the log folder, not a pipe): like the lab's devices it outlives a crash of the
session (the board holds its position), and ``--resume`` reconnects to the endpoints the log
recorded (``session.LabConfig.of_twin``). The log knows the process again by its token and
start time (``twin_identity``), never by its PID alone; until the log names it, the twin dies
with its parent (PR_SET_PDEATHSIG). ``pace`` (``PACES``): "fast" runs the twin's board
``FAST_FACTOR`` times the lab's step rate; "realtime" keeps 10 Hz (and the calibration scan its
acquisition time, ``twin.lab.twin_calibration_scan``).

Light to import: the twin's servers run in the child, not here.
"""

from __future__ import annotations

import atexit
import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

from ..errors import SessionError

__all__ = ["PACES", "FAST_FACTOR", "TwinProcess", "twin_identity", "TWIN_TOKEN_VAR"]

#: how fast the twin runs: "realtime" (the lab's rates) or "fast"
PACES = ("realtime", "fast")
#: the twin's board and the link at "fast" pace: this many times the lab's rates
FAST_FACTOR = 200.0


#: the environment variable that carries a twin's token (``TwinProcess``): read back from
#: /proc/PID/environ, it tells that twin from any process that got its PID since
TWIN_TOKEN_VAR = "SUNRAM_LAB_TWIN_TOKEN"

#: what the twin's process runs: PR_SET_PDEATHSIG first, so a session killed (even SIGKILL)
#: before it has logged this twin takes it along; SIGUSR1 (``TwinProcess.outlive``) disarms
#: it once the log names the twin, so from then on it outlives a crash for ``--resume``
_TWIN_BOOT = """\
import ctypes, os, signal, sys
libc = ctypes.CDLL(None, use_errno=True)
libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
if os.getppid() != int(os.environ["SUNRAM_LAB_TWIN_PARENT"]):
    sys.exit(3)  # the session died before the prctl
signal.signal(signal.SIGUSR1, lambda *_: libc.prctl(1, 0))
from sunram_lab.cli import main
sys.exit(main())
"""


def twin_identity(pid: int) -> tuple[str | None, int | None]:
    """``(token, start_time)`` of process ``pid``: its ``TWIN_TOKEN_VAR`` (None without one)
    and its start time (/proc/PID/stat field 22, clock ticks after boot); ``(None, None)``
    for a process that does not exist or cannot be read."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        start = int(stat.rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None, None
    token = None
    try:
        environ = Path(f"/proc/{pid}/environ").read_bytes()
    except OSError:
        return None, start
    prefix = TWIN_TOKEN_VAR.encode() + b"="
    for item in environ.split(b"\0"):
        if item.startswith(prefix):
            token = item[len(prefix) :].decode(errors="replace")
    return token, start


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie (its parent died and nobody reaped it yet) is gone
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state != "Z"
    except OSError:
        return False


class TwinProcess:
    """``sunram-lab twin`` in its own process (module docstring); ``session.LabConfig.of_twin``
    gives the addresses a session connects to.

    Parameters
    ----------
    folder : where its tty symlink and output files go (the session's log folder).
    seed, preset : the twin's.
    world : the twin's world (``world.spec.World``, its dict, a preset name or a world file;
        ``sunram-lab twin --world``): None runs ``preset``'s own; a world is written to
        ``folder/world.json`` and the twin reads it from there.
    pace : "fast" or "realtime" (the board's step rate).
    stop_at_exit : stop the twin when this Python process exits (a notebook's kernel, so a cell
        that fails halfway leaves no twin behind). Off for ``sunram-lab session --twin``, whose
        twin outlives a crash of the session so that ``--resume`` can reconnect.
    """

    def __init__(
        self,
        folder,
        seed: int = 0,
        preset: str = "thesis",
        pace: str = "fast",
        stop_at_exit: bool = False,
        world=None,
    ):
        self.folder = Path(folder)
        self.seed, self.preset, self.pace = int(seed), preset, pace
        self.world = None
        if world is not None:
            from ..world.spec import World

            w = World.from_json(world) if isinstance(world, dict) else World.named(world)
            self.world = w.require_modelled()
        self.stop_at_exit = stop_at_exit
        self.proc: subprocess.Popen | None = None
        self.pid: int | None = None
        self.endpoints: dict | None = None
        self.token = secrets.token_hex(16)
        self.start_time: int | None = None

    def start(self, timeout_s: float = 60.0) -> dict:
        self.folder.mkdir(parents=True, exist_ok=True)
        out, err = self.folder / "twin.out", self.folder / "twin.err"
        hz = 10.0 * (FAST_FACTOR if self.pace == "fast" else 1.0)
        cmd = [sys.executable, "-c", _TWIN_BOOT]
        cmd += ["twin", "--serial-link", str(self.folder / "sunram-tty")]
        cmd += ["--accessi-port", "0", "--accessi-ws-port", "0", "--igtl-port", "0"]
        if self.world is None:
            cmd += ["--preset", self.preset]
        else:
            self.world.to_json(self.folder / "world.json")
            cmd += ["--world", str(self.folder / "world.json")]
        cmd += ["--seed", str(self.seed), "--stepper-hz", str(hz)]
        env = {k: v for k, v in os.environ.items() if "proxy" not in k.lower()}
        env[TWIN_TOKEN_VAR] = self.token
        env["SUNRAM_LAB_TWIN_PARENT"] = str(os.getpid())
        with open(out, "w") as fo, open(err, "w") as fe:
            self.proc = subprocess.Popen(
                cmd,
                stdout=fo,
                stderr=fe,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
            )
        self.pid = self.proc.pid
        self.start_time = twin_identity(self.pid)[1]
        if self.stop_at_exit:
            atexit.register(self.stop)
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                text = out.read_text()
                if text.endswith("\n"):
                    self.endpoints = json.loads(text.splitlines()[0])
                    return self.endpoints
                if self.proc.poll() is not None:
                    raise SessionError(f"the twin did not start: {err.read_text()[-2000:]}")
                time.sleep(0.05)
            raise SessionError(f"the twin printed no endpoints within {timeout_s} s")
        except BaseException:  # not started, or a signal meanwhile: no twin left behind
            self.stop()
            raise

    def outlive(self) -> None:
        """Let the twin outlive this process from now on (the log names it, ``--resume``
        can find it): disarm the parent-death signal it was started with."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.pid, signal.SIGUSR1)

    @staticmethod
    def check_identity(twin: dict | None) -> str | None:
        """None when the process ``twin["pid"]`` is the twin a log's ``twin`` settings name
        (its token and start time match), else why not (never signal it then)."""
        if not twin or not twin.get("pid"):
            return "the log names no twin process"
        pid = int(twin["pid"])
        token, start = twin_identity(pid)
        if start is None or not _alive(pid):
            return f"the twin (pid {pid}) is dead: no such process"
        if not twin.get("token") or twin.get("start_time") is None:
            return (
                f"the log names pid {pid} without the twin's token and start time (a log of an "
                "older version): it cannot be told from another process and is not signalled"
            )
        if token != twin["token"] or start != int(twin["start_time"]):
            return (
                f"pid {pid} is not the twin the log started (its start time or token differ: "
                "the twin died and the PID now belongs to another process); it is not signalled"
            )
        return None

    @staticmethod
    def stop_pid(pid: int, timeout_s: float = 10.0, proc=None) -> None:
        """SIGTERM the twin ``pid`` (it closes every port) and wait until it is gone."""
        if pid is None:
            return
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if proc is not None:
                if proc.poll() is not None:
                    return
            elif not _alive(pid):
                return
            time.sleep(0.05)
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        if proc is not None:
            proc.wait(timeout=5)

    def alive(self) -> bool:
        """The twin this object started is still running."""
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        if self.proc is not None:
            self.stop_pid(self.pid, proc=self.proc)
        if self.stop_at_exit:
            atexit.unregister(self.stop)
