"""Where a session's devices come from: the lab's addresses, or the twin as its own process.

``LabConfig`` holds the addresses (``--config FILE``: a JSON object of its fields), as
``sunram-lab twin`` prints them for the twin or as ``environment.md`` lists them for the lab.
``open_devices(config, log, pace)`` builds the clients: ``hardware.Controller`` on the serial
port (its frames tapped into the log), ``hardware.AccessiClient`` (registered, in control,
the certificate pinned when one is given), and the segmenter (the classical one in this
process, or the segmentation service's client when an address is given).

``TwinProcess`` starts ``sunram-lab twin`` as a process of its own (a new process group, its
output in files of the log folder, not a pipe): like the lab's devices it outlives a crash of
the session (the board holds its position), and ``--resume`` reconnects to the endpoints the
log recorded. ``pace``: "fast" runs the twin's board 200 times the lab's step rate and the
link's cycle as short; "realtime" keeps 10 Hz and 100 ms cycles, and the calibration scan's
acquisition time (III-5: 1:32 min).

On the twin only: ``twin_calibration_scan`` writes the twin's calibration scan (the phantom at
the twin's pose, DICOM through ``sim.scans.write_scan``) and ``twin_truth`` the physical
needle tip, rebuilt from the log's wire frames (every DONE is one set-point the twin's board
reached) through the twin's error model drawn from its seed, as ``sim.twin.DigitalLab`` does.
"""

from __future__ import annotations

import atexit
import dataclasses
import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import ScannerError, SessionError
from ..feedback.loop import classical_segmenter
from ..hardware.accessi import DEFAULT_LICENCE, AccessiClient, AccessiSettings
from ..hardware.controller import (
    Controller,
    ControllerSettings,
    home_residual_q,
    home_steps,
    steps_from_wire,
)
from ..hardware.segmenter_client import SegmenterClient
from ..robot.kinematics import forward
from ..robot.model import SUNRAM7
from ..sim.robot_error import ErrorDraw, RobotErrorModel, draw_errors, reached_q, true_needle
from ..sim.scans import ScanRecipe, write_scan
from ..sim.scene import default_scene, intensity_rbf
from .devices import tapped_serial

__all__ = [
    "PACES",
    "LabConfig",
    "controller_settings",
    "open_devices",
    "Devices",
    "TwinProcess",
    "twin_identity",
    "TWIN_TOKEN_VAR",
    "twin_calibration_scan",
    "twin_truth",
]

PACES = ("realtime", "fast")
#: the twin's board and the link at "fast" pace: this many times the lab's rates
FAST_FACTOR = 200.0


@dataclasses.dataclass(frozen=True)
class LabConfig:
    """The devices' addresses.

    Attributes
    ----------
    serial : the controller's tty (the lab: /dev/serial/by-id/...; the twin: its symlink).
    accessi : the scanner's Access-i base URL (``https://host:7787``).
    accessi_ws : the image websocket URL (``wss://host:7788``).
    accessi_certificate : the scanner's certificate (PEM) to pin, or "" for none (then
        ``insecure`` must say so).
    accessi_licence : the licence ``Hash`` to register with ("": ``DEFAULT_LICENCE``'s).
    segmenter : ``host:port`` of the segmentation service, or "" for the classical one.
    twin : the twin's settings when the devices are the twin (``seed``, ``preset``, ``pid``,
        and ``token``, ``start_time`` by which ``--resume`` knows the process is that twin).
    insecure : True to connect to Access-i without verifying its certificate (no
        ``accessi_certificate``): only when given explicitly, and every scanner event of the
        log says so.
    """

    serial: str
    accessi: str
    accessi_ws: str
    accessi_certificate: str = ""
    segmenter: str = ""
    igtl: str = ""
    twin: dict | None = None
    insecure: bool = False
    accessi_licence: str = ""

    def __post_init__(self):
        if not isinstance(self.insecure, bool):
            raise SessionError(
                f"lab config: insecure: expected true or false, got {self.insecure!r}"
            )
        if self.insecure and self.accessi_certificate:
            raise SessionError(
                f"lab config: both accessi_certificate ({self.accessi_certificate}) and "
                '"insecure": true; give the certificate to pin, or insecure without one'
            )
        if not self.insecure and not self.accessi_certificate:
            raise SessionError(
                "lab config: no accessi_certificate, and no explicit \"insecure\": true; "
                "expected the scanner's certificate (PEM) to verify the connection against; "
                'give its path as accessi_certificate, or "insecure": true to connect without '
                "verifying who answers (every log line of the scanner then says so)"
            )

    @property
    def tls(self) -> str:
        """How the Access-i connection is secured, for every scanner log line."""
        if self.insecure:
            return "insecure: the scanner's certificate is not verified (insecure: true)"
        return f"verified against {self.accessi_certificate}"

    @classmethod
    def from_dict(cls, d: dict) -> LabConfig:
        if not isinstance(d, dict):
            raise SessionError(f"lab config: expected a JSON object, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        missing = [n for n in ("serial", "accessi", "accessi_ws") if n not in d]
        if missing:
            raise SessionError(
                f"lab config: missing {missing}; expected a JSON object with serial, accessi, "
                "accessi_ws, and accessi_certificate or \"insecure\": true (optionally "
                "segmenter)"
            )
        return cls(**{k: v for k, v in d.items() if k in names})

    @classmethod
    def load(cls, path) -> LabConfig:
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError) as err:
            raise SessionError(f"lab config {path}: {err}; expected a JSON object") from err

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _host_port(url: str) -> tuple[str, int]:
    rest = url.split("//", 1)[-1].split("/", 1)[0]
    host, port = rest.rsplit(":", 1)
    return host, int(port)


def _verify_fields(config: LabConfig) -> dict:
    """``AccessiSettings``' certificate fields: the pinned certificate, or no verification
    only when the config says ``insecure`` (the client's explicit ``insecure`` setting)."""
    if not config.insecure:
        return {"verify": config.accessi_certificate}
    return {"verify": False, "insecure": True}


def controller_settings(pace: str) -> ControllerSettings:
    """The link's timing at ``pace`` (``PACES``)."""
    if pace not in PACES:
        raise SessionError(f"pace: expected one of {PACES}, got {pace!r}")
    if pace == "realtime":
        return ControllerSettings()
    return ControllerSettings(
        cycle_s=0.1 / FAST_FACTOR, stepper_hz=10.0 * FAST_FACTOR, ack_timeout_s=0.1
    )


@dataclasses.dataclass
class Devices:
    """The clients ``open_devices`` built; ``close()`` closes what is open."""

    controller: Controller
    scanner: AccessiClient
    segmenter: object
    segmenter_client: SegmenterClient | None = None

    def close(self) -> None:
        try:
            self.scanner.close()
        except Exception:  # noqa: BLE001 - best effort at the end
            pass
        self.controller.close()
        if self.segmenter_client is not None:
            self.segmenter_client.close()


def open_devices(
    config: LabConfig, log, pace: str = "realtime", previous_scanner_session: str | None = None
) -> Devices:
    """The controller (not yet opened: the intra-operative phase resyncs it), the Access-i
    client (registered, in control; a ``scanner`` event with its session id) and the segmenter
    for ``config``. ``previous_scanner_session``: the Access-i session of a session process
    that died (its log has it): it still holds host control, so it is stopped, released and
    deregistered first."""
    controller = Controller(
        config.serial, controller_settings(pace), serial_factory=tapped_serial(log)
    )
    host, port = _host_port(config.accessi)
    _, ws_port = _host_port(config.accessi_ws)
    licence = dict(DEFAULT_LICENCE, Hash=config.accessi_licence or DEFAULT_LICENCE["Hash"])
    scanner = AccessiClient(
        AccessiSettings(
            host=host,
            port=port,
            ws_port=ws_port,
            timeout_s=5.0,
            licence=licence,
            **_verify_fields(config),
        )
    )
    if previous_scanner_session:
        scanner.session_id = previous_scanner_session
        for call in ("templateExecution/stop", "hostControl/releaseControl"):
            try:
                scanner.call(call)
            except ScannerError:
                pass
        try:
            scanner.deregister()
        except ScannerError:
            scanner.session_id = None
        log.append(
            "scanner", action="released the dead session's", session_id=None, tls=config.tls
        )
    scanner.__enter__()
    log.append("scanner", action="registered", session_id=scanner.session_id, tls=config.tls)
    client = None
    segmenter = classical_segmenter
    if config.segmenter:
        shost, sport = _host_port(config.segmenter)
        client = SegmenterClient(shost, sport).connect()

        def segmenter(frame, hint=None):
            return client.segment(frame.pixels, frame.plane.pixel_spacing_mm, hint=hint)

    return Devices(controller, scanner, segmenter, client)


# ---------------------------------------------------------------------------- the twin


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
    """``sunram-lab twin`` in its own process (module docstring).

    Parameters
    ----------
    folder : where its tty symlink and output files go (the session's log folder).
    seed, preset : the twin's.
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
    ):
        self.folder = Path(folder)
        self.seed, self.preset, self.pace = int(seed), preset, pace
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
        cmd += ["--preset", self.preset, "--seed", str(self.seed), "--stepper-hz", str(hz)]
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

    def config(self) -> LabConfig:
        e = self.endpoints
        twin = {
            "seed": self.seed,
            "preset": self.preset,
            "pid": self.pid,
            "pace": self.pace,
            "token": self.token,
            "start_time": self.start_time,
        }
        return LabConfig(
            e["serial"],
            e["accessi"],
            e["accessi_ws"],
            e["accessi_certificate"],
            "",
            e.get("igtl", ""),
            twin,
            accessi_licence=e.get("accessi_licence", ""),
        )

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


def twin_calibration_scan(folder, seed: int = 0, *, pace: str = "fast") -> Path:
    """The twin's calibration scan as a DICOM series in ``folder`` (the phantom at the twin's
    nominal pose); at "realtime" pace it takes the thesis's 1:32 min (III-5). The series
    folder."""
    from ..thesis import value

    t0 = time.monotonic()
    recipe = ScanRecipe(name=f"session-{seed}", seed=int(seed), tilt_max_deg=0.0, shift_max_mm=0.0)
    out, _ = write_scan(recipe, Path(folder))
    if pace == "realtime":
        left = value("path_calibration_scan_time") - (time.monotonic() - t0)
        if left > 0:
            time.sleep(left)
    return out / "dicom"


def twin_lesion_pcs_mm(seed: int = 0) -> np.ndarray:
    """(3,) a lesion of the twin's phantom (drawn by ``seed``) at the twin's pose, PCS mm: the
    target a radiologist would pick in the twin's scan."""
    from .. import frames
    from ..sim.scans import nominal_pcs_from_rbf

    scene = default_scene()
    lesions = np.asarray(scene.lesions.centres_rbf_mm, float)
    k = int(np.random.default_rng([int(seed), 7]).integers(len(lesions)))
    return frames.apply(nominal_pcs_from_rbf(), lesions[k])


def twin_truth(events, seed: int, preset: str = "thesis") -> np.ndarray:
    """(3,) the twin's physical needle tip (RBF mm, true frame) after the logged session.

    Every DONE on the wire is one set-point the twin's board reached (its history); the
    twin's error model is drawn from its seed as the digital lab draws it."""
    model = SUNRAM7
    rows = [home_steps(model)]
    for e in events:
        if e["kind"] == "wire" and e.get("direction") == "rx" and e.get("frame") == "DONE":
            rows.append(steps_from_wire(e["values"], model))
    history = np.array(rows, dtype=np.int64)
    if preset == "thesis":
        rng = np.random.default_rng(seed)  # the lab's first draw from its seed
        errors, draw = RobotErrorModel.thesis(), draw_errors(rng)
    else:
        errors, draw = RobotErrorModel(), ErrorDraw.nominal()
    scene = default_scene()
    tips = forward(model.q_from_steps(history), model, check=False)[0]
    in_tissue = intensity_rbf(scene, tips) > 0
    q = reached_q(history, errors, draw, in_tissue, model)[-1] + home_residual_q(model)
    return true_needle(q, scene, errors, model).tip_rbf_mm
