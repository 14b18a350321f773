"""``sunram-lab twin``: the whole digital lab on real links until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from ..errors import SunramError
from ..sim.twin import PRESETS, DigitalLab, LabSettings

__all__ = ["HELP", "EXIT_CODES", "add_arguments", "run"]

HELP = "serve the digital lab: the controller on a pty, Access-i (HTTPS + WSS), OpenIGTLink"
EXIT_CODES = {0: "stopped by SIGINT or SIGTERM, every port closed", 2: "could not start"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``twin`` options on ``parser``."""
    parser.add_argument(
        "--serial-link",
        type=Path,
        default=Path("sunram-tty"),
        metavar="PATH",
        help="symlink to the simulated controller's tty (default ./sunram-tty)",
    )
    parser.add_argument("--accessi-port", type=int, default=7787, help="Access-i REST (7787)")
    parser.add_argument("--accessi-ws-port", type=int, default=7788, help="image websocket (7788)")
    parser.add_argument(
        "--accessi-licence",
        default=None,
        metavar="HASH",
        help="the licence hash Access-i registration needs (default: a fresh random one, "
        "printed in the ready line as accessi_licence)",
    )
    parser.add_argument("--igtl-port", type=int, default=18944, help="OpenIGTLink (18944)")
    parser.add_argument("--preset", choices=PRESETS, default="thesis", help="robot error preset")
    parser.add_argument("--seed", type=int, default=0, help="the lab's one seed (default 0)")
    parser.add_argument(
        "--stepper-hz",
        type=float,
        default=10.0,
        help="the board's steps per second (10, the lab's; more runs the twin's robot faster)",
    )


def run(args) -> int:
    """Start the lab, print its endpoints as one JSON line, serve until a signal."""
    stop = threading.Event()
    previous = {
        sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    settings = LabSettings(
        serial_link=args.serial_link,
        accessi_port=args.accessi_port,
        accessi_ws_port=args.accessi_ws_port,
        igtl_port=args.igtl_port,
        preset=args.preset,
        seed=args.seed,
        stepper_hz=args.stepper_hz,
        accessi_licence=args.accessi_licence,
    )
    if args.accessi_licence is not None and not args.accessi_licence.strip():
        print("sunram-lab twin: --accessi-licence: expected a non-empty hash", file=sys.stderr)
        return 2
    try:
        lab = DigitalLab(settings).start()
    except (SunramError, OSError) as err:
        print(f"sunram-lab twin: could not start: {err}", file=sys.stderr)
        return 2
    try:
        print(json.dumps(lab.endpoints()), flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        lab.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
