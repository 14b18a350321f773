"""What the browser tests share: Debian's chromium, Playwright's launch, a JupyterLab server.

The browser is Debian's ``chromium`` package at ``/usr/bin/chromium`` (``.ci/run`` installs it
with apt-get when it is missing). Playwright drives it through ``executable_path``; Playwright's
own browser download is never used. Where chromium is not installed the browser tests skip with
that reason: a missing external tool, not a fault of the toolkit. ``SUNRAM_LAB_CHROMIUM`` names
another chromium executable (or a missing one, to see the skip).

``JupyterLab`` starts a JupyterLab server headless on loopback (a free port, a random token,
a temporary root folder and temporary Jupyter, JupyterLab and IPython folders) and stops
it again, kernels included, leaving no process and no listening port behind.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

#: Debian's chromium package puts its launcher here.
CHROMIUM = Path("/usr/bin/chromium")

#: Chromium's switches: headless, no sandbox (root in CI), no GPU, no traffic of its own.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

#: Screenshots of failed browser tests go here (the repository's reports folder).
REPORTS_DIR = Path(__file__).resolve().parents[2] / "reports" / "browser"

SERVER_START_TIMEOUT_S = 90.0
SERVER_STOP_TIMEOUT_S = 30.0


def chromium_path() -> Path:
    """The chromium executable the tests use: ``$SUNRAM_LAB_CHROMIUM`` or ``CHROMIUM``."""
    return Path(os.environ.get("SUNRAM_LAB_CHROMIUM") or CHROMIUM)


def require_chromium() -> Path:
    """The chromium executable, or a pytest skip that says it is not installed and how to get it."""
    path = chromium_path()
    if not (path.is_file() and os.access(path, os.X_OK)):
        pytest.skip(
            f"chromium not installed: no executable at {path}. The browser tests drive Debian's "
            "chromium package; install it with `apt-get install chromium` (.ci/run does)"
        )
    return path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_is_open(port: int) -> bool:
    """Something accepts connections on 127.0.0.1:port."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _proc_table() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, state) of every process (Linux ``/proc``)."""
    table = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:  # ended meanwhile
            continue
        fields = text.rsplit(")", 1)[1].split()  # after "pid (comm)": state ppid ...
        table[int(stat.parent.name)] = (int(fields[1]), fields[0])
    return table


def descendants(pid: int) -> list[int]:
    """The live (not zombie) processes started by ``pid``, children and theirs."""
    table = _proc_table()
    found, frontier = [], [pid]
    while frontier:
        parent = frontier.pop()
        children = [p for p, (ppid, _) in table.items() if ppid == parent]
        found += [p for p in children if table[p][1] != "Z"]
        frontier += children
    return found


def alive(pids) -> list[int]:
    """Those of ``pids`` that still run (not zombies)."""
    table = _proc_table()
    return [p for p in pids if p in table and table[p][1] != "Z"]


class JupyterLab:
    """A JupyterLab server on 127.0.0.1 serving ``root``, started and stopped by the test.

    ``stop`` shuts it down through its REST API (kernels first) and then makes sure that
    neither the server nor any process it started survives, and that the port is closed.
    """

    def __init__(self, root: Path, state: Path):
        self.root = Path(root)
        self.state = Path(state)
        self.port = free_port()
        self.token = secrets.token_hex(16)
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None
        self.log_path = self.state / "jupyterlab.log"

    def _env(self) -> dict:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("JUPYTER", "MPL"))}
        for name in ("config", "data", "runtime", "settings", "workspaces", "ipython"):
            (self.state / name).mkdir(parents=True, exist_ok=True)
        env.update(
            JUPYTER_CONFIG_DIR=str(self.state / "config"),
            JUPYTER_DATA_DIR=str(self.state / "data"),
            JUPYTER_RUNTIME_DIR=str(self.state / "runtime"),
            JUPYTERLAB_SETTINGS_DIR=str(self.state / "settings"),
            JUPYTERLAB_WORKSPACES_DIR=str(self.state / "workspaces"),
            IPYTHONDIR=str(self.state / "ipython"),  # no profile or start-up files of the user
            PYTHONUNBUFFERED="1",
        )
        # no news or update toasts over the notebook
        notification = self.state / "settings" / "@jupyterlab" / "apputils-extension"
        notification.mkdir(parents=True, exist_ok=True)
        (notification / "notification.jupyterlab-settings").write_text(
            json.dumps({"fetchNews": "false", "checkForUpdates": False})
        )
        return env

    def start(self) -> JupyterLab:
        cmd = [
            sys.executable,
            "-m",
            "jupyterlab",
            "--no-browser",
            "--ServerApp.ip=127.0.0.1",
            f"--ServerApp.port={self.port}",
            "--ServerApp.port_retries=0",
            f"--ServerApp.root_dir={self.root}",
            f"--IdentityProvider.token={self.token}",
            "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
            "--LabApp.extension_manager=readonly",  # no look-ups of extensions on the network
            "--ServerApp.terminals_enabled=False",
        ]
        if os.geteuid() == 0:  # CI runs as root
            cmd.append("--allow-root")
        self._log = open(self.log_path, "w")  # noqa: SIM115  (closed in stop)
        self.proc = subprocess.Popen(
            cmd,
            cwd=self.root,
            env=self._env(),
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                code = self.proc.returncode
                self.stop()
                raise RuntimeError(f"JupyterLab exited with {code} on start:\n{self.log()}")
            try:
                self.api("GET", "/api/status")
                return self
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                time.sleep(0.3)
        self.stop()
        raise TimeoutError(
            f"JupyterLab did not answer in {SERVER_START_TIMEOUT_S:.0f} s:\n{self.log()}"
        )

    def api(self, method: str, path: str):
        """One REST call with the token; the decoded JSON answer (or None)."""
        req = urllib.request.Request(
            self.url + path, method=method, headers={"Authorization": f"token {self.token}"}
        )
        with urllib.request.urlopen(req, timeout=10) as resp:
            body = resp.read()
        return json.loads(body) if body else None

    def lab_url(self, notebook: str) -> str:
        return f"{self.url}/lab/tree/{notebook}?token={self.token}"

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-4000:]
        except OSError:
            return ""

    def stop(self) -> None:
        """Shut the server down (kernels first), then make sure its process group is gone and
        the port is closed."""
        if self.proc is None:
            return
        # the server and what it started: kernels run in sessions of their own, so they are
        # found as the server's descendants, not by its process group
        ours = [self.proc.pid, *descendants(self.proc.pid)]
        if self.proc.poll() is None:
            try:
                self.api("POST", "/api/shutdown")  # stops the kernels, then the server
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=SERVER_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout=10)
        deadline = time.monotonic() + 10
        while alive(ours) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = alive(ours)
        for pid in left:  # a kernel left behind: end it (this test started it)
            os.kill(pid, signal.SIGKILL)
        self._log.close()
        self.proc = None
        assert not left, f"JupyterLab left processes {left} behind (ended with SIGKILL)"
        assert not port_is_open(self.port), f"JupyterLab left port {self.port} open"
