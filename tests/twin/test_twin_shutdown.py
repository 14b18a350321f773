"""``sunram-lab twin`` ends within 3 s of SIGTERM or SIGINT whatever its clients do (issue 20):
idle peers, half-open connections and half-sent messages on every port, a host holding the
tty; afterwards no port listens, and the pty symlink and the certificate are gone."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.usefixtures("nothing_left_behind")

CLI = [sys.executable, "-c", "import sys; from sunram_lab.cli import main; sys.exit(main())"]
ENDED_WITHIN_S = 3.0


def _hostport(url: str) -> tuple[str, int]:
    host, port = url.split("//")[-1].rsplit(":", 1)
    return host, int(port)


def _listening(url: str) -> bool:
    try:
        with socket.create_connection(_hostport(url), timeout=0.5):
            return True
    except OSError:
        return False


def _peers(url: str, partial: bytes) -> list[socket.socket]:
    """An idle peer, a half-open one (its write side shut) and one that stops mid-message."""
    idle = socket.create_connection(_hostport(url), timeout=5)
    half_open = socket.create_connection(_hostport(url), timeout=5)
    half_open.shutdown(socket.SHUT_WR)
    mid = socket.create_connection(_hostport(url), timeout=5)
    mid.sendall(partial)
    return [idle, half_open, mid]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_the_twin_ends_within_3_s_whatever_its_clients_do(tmp_path, sig):
    link = tmp_path / "sunram-tty"
    env = {k: v for k, v in os.environ.items() if "proxy" not in k.lower()}
    proc = subprocess.Popen(
        CLI
        + ["twin", "--serial-link", str(link), "--accessi-port", "0", "--accessi-ws-port", "0"]
        + ["--igtl-port", "0", "--preset", "ideal"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    peers, tty = [], None
    try:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        ends = json.loads(line)
        tls_hello = b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03"  # a ClientHello, cut short
        peers += _peers(ends["accessi"], tls_hello)
        peers += _peers(ends["accessi_ws"], tls_hello)
        peers += _peers(ends["igtl"], b"\x00\x01STRING\0\0\0\0\0\0CMD")  # half a header
        tty = os.open(link, os.O_RDWR | os.O_NOCTTY)
        os.write(tty, b"\x02M\x01")  # the start of a frame, never finished
        time.sleep(0.3)  # every peer accepted
        t0 = time.monotonic()
        proc.send_signal(sig)
        code = proc.wait(timeout=20)
        elapsed = time.monotonic() - t0
        err = proc.stderr.read()
        assert elapsed < ENDED_WITHIN_S, f"ended {elapsed:.1f} s after {sig.name}: {err}"
        assert code == 0, err
        assert "Traceback" not in err
        for key in ("accessi", "accessi_ws", "igtl"):
            assert not _listening(ends[key]), key
        assert not os.path.lexists(link)
        assert not Path(ends["accessi_certificate"]).parent.exists()
    finally:
        for s in peers:
            s.close()
        if tty is not None:
            os.close(tty)
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stderr.close()
