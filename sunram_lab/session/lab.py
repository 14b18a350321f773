"""Where a session's devices come from: the lab's addresses and the clients they open.

``LabConfig`` holds the addresses (``--config FILE``: a JSON object of its fields), as
``sunram-lab twin`` prints them for the twin (``LabConfig.of_twin`` of a
``twin.process.TwinProcess``) or as ``environment.md`` lists them for the lab.
``open_devices(config, log, pace)`` builds the clients: ``hardware.Controller`` on the serial
port (its frames tapped into the log), ``hardware.AccessiClient`` (registered, in control, the
certificate pinned when one is given), and the segmenter (in this process the classical one or
the needle finder, ``LabConfig.needle_segmenter``; or the segmentation service's client when an
address is given). ``pace``
(``twin.process.PACES``): "fast" shortens the link's cycle as the twin's board runs
``FAST_FACTOR`` times faster; "realtime" keeps 100 ms cycles (the lab's).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from ..errors import ScannerError, SessionError
from ..feedback.needle import classical_segmenter
from ..feedback.needle_finder import NeedleFinder
from ..hardware.accessi import DEFAULT_LICENCE, AccessiClient, AccessiSettings
from ..hardware.controller import Controller, ControllerSettings
from ..hardware.segmenter_client import SegmenterClient
from ..twin.process import FAST_FACTOR, PACES
from .devices import tapped_serial

__all__ = ["LabConfig", "NEEDLE_SEGMENTERS", "controller_settings", "open_devices", "Devices"]


#: the segmenters that run in the session's process (``LabConfig.needle_segmenter``)
NEEDLE_SEGMENTERS = ("classical", "finder")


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
    segmenter : ``host:port`` of the segmentation service, or "" for one in this process.
    needle_segmenter : the segmenter in this process (no service): "classical"
        (``feedback.classical_segmenter``) or "finder" (``feedback.needle_finder.NeedleFinder``,
        which ``Session.calibrate_needle`` calibrates to the needle's artefact).
    twin : the twin's settings when the devices are the twin (``seed``, ``preset``, ``world``
        (the world's dict, ``world.spec.World.to_dict``, or None for ``preset``'s own), ``pid``,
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
    needle_segmenter: str = "classical"

    def __post_init__(self):
        if self.needle_segmenter not in NEEDLE_SEGMENTERS:
            raise SessionError(
                f"lab config: needle_segmenter: expected one of {NEEDLE_SEGMENTERS}, got "
                f"{self.needle_segmenter!r}"
            )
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

    @classmethod
    def of_twin(cls, process, needle_segmenter: str = "classical") -> LabConfig:
        """The addresses of a started ``twin.process.TwinProcess``, with the ``twin`` settings
        by which ``--resume`` finds that process again (and ``needle_segmenter``)."""
        e = process.endpoints
        twin = {
            "seed": process.seed,
            "preset": process.preset,
            "world": None if process.world is None else process.world.to_dict(),
            "pid": process.pid,
            "pace": process.pace,
            "token": process.token,
            "start_time": process.start_time,
        }
        return cls(
            e["serial"],
            e["accessi"],
            e["accessi_ws"],
            e["accessi_certificate"],
            "",
            e.get("igtl", ""),
            twin,
            accessi_licence=e.get("accessi_licence", ""),
            needle_segmenter=needle_segmenter,
        )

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


#: the DONE bound's margin at the twin's fast pace, s: the board twin is a thread of a process
#: on a machine that may be busy (a CI runner, a notebook beside it), and at ten times the lab's
#: rate the lab's 0.3 s margin is a fraction of a scheduling hiccup; the lab's own timing
#: contract ("realtime": ACK <= 100 ms, DONE within 0.3 s + 2 x the move's duration) is unchanged
FAST_DONE_MARGIN_S = 2.0


def controller_settings(pace: str) -> ControllerSettings:
    """The link's timing at ``pace`` (``PACES``): the lab's at "realtime"; at "fast" the cycles
    and steps ``FAST_FACTOR`` times faster, the DONE margin ``FAST_DONE_MARGIN_S``."""
    if pace not in PACES:
        raise SessionError(f"pace: expected one of {PACES}, got {pace!r}")
    if pace == "realtime":
        return ControllerSettings()
    return ControllerSettings(
        cycle_s=0.1 / FAST_FACTOR,
        stepper_hz=10.0 * FAST_FACTOR,
        ack_timeout_s=0.1,
        done_margin_s=FAST_DONE_MARGIN_S,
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
    segmenter = NeedleFinder() if config.needle_segmenter == "finder" else classical_segmenter
    if config.segmenter:
        shost, sport = _host_port(config.segmenter)
        client = SegmenterClient(shost, sport).connect()

        def segmenter(frame, hint=None):
            return client.segment(frame.pixels, frame.plane.pixel_spacing_mm, hint=hint)

    return Devices(controller, scanner, segmenter, client)
