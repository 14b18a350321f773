"""``sunram-lab twin`` and ``sunram-lab move``: the lab as a process, a move through the guard."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from sunram_lab.cli import main
from sunram_lab.hardware import wire
from sunram_lab.twin.board import SimulatedController

CLI = [sys.executable, "-c", "import sys; from sunram_lab.cli import main; sys.exit(main())"]


pytestmark = pytest.mark.usefixtures("nothing_left_behind")


@pytest.fixture
def twin_process(tmp_path):
    link = tmp_path / "sunram-tty"
    env = {k: v for k, v in os.environ.items() if "proxy" not in k.lower()}
    proc = subprocess.Popen(
        CLI
        + ["twin", "--serial-link", str(link), "--accessi-port", "0", "--accessi-ws-port", "0"]
        + ["--igtl-port", "0", "--preset", "ideal", "--seed", "3"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        yield proc, json.loads(line), link
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stderr.close()


def _port_open(hostport: str) -> bool:
    host, port = hostport.rsplit(":", 1)
    try:
        with socket.create_connection((host.split("//")[-1], int(port)), timeout=0.5):
            return True
    except OSError:
        return False


def test_twin_serves_until_sigterm_and_closes_every_port(twin_process):
    proc, ends, link = twin_process
    assert set(ends) >= {"serial", "accessi", "accessi_ws", "igtl"}
    assert ends["serial"] == str(link) and link.is_symlink()
    assert ends["accessi"].startswith("https://127.0.0.1:")
    assert ends["accessi_ws"].startswith("wss://127.0.0.1:")
    for key in ("accessi", "accessi_ws", "igtl"):
        assert _port_open(ends[key]), key
    out = subprocess.run(
        CLI + ["move", "--port", ends["serial"], "--steps", "0", "0", "1", "1", "-165", "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    moved = json.loads(out.stdout)
    assert moved["acknowledged_steps"] == [0, 0, 1, 1, -165] and moved["seconds"] > 0
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
    for key in ("accessi", "accessi_ws", "igtl"):
        assert not _port_open(ends[key]), key
    assert not link.exists()


def test_sigint_stops_it_too(twin_process):
    proc, ends, link = twin_process
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=20) == 0
    assert not _port_open(ends["igtl"]) and not link.exists()


def test_move_outside_the_limits_sends_nothing(tmp_path, capsys):
    with SimulatedController(tmp_path / "tty") as sim:
        code = main(["move", "--port", str(sim.link_path), "--steps", "0", "0", "0", "0", "30"])
        time.sleep(0.05)
        moves = [f for f in sim.frames_received if getattr(f, "kind", None) == wire.Kind.MOVE]
    assert code == 3
    err = capsys.readouterr().err
    assert "J5 = 30 steps" in err and "J5 limits [-198, 24] steps" in err
    assert "nothing was sent" in err
    assert moves == []


def test_move_without_a_board_fails_cleanly(tmp_path, capsys):
    code = main(["move", "--port", str(tmp_path / "absent"), "--steps", "0", "0", "0", "0", "-166"])
    assert code == 4
    assert "cannot open the controller port" in capsys.readouterr().err
