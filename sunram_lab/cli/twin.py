"""``sunram-lab twin``: the whole digital lab on real links until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from pathlib import Path

from ..errors import SunramError
from ..twin.lab import PRESETS, DigitalLab, LabSettings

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
    parser.add_argument(
        "--world",
        default=None,
        metavar="NAME|FILE",
        help="the twin's world: thesis (default), ideal, lab, harsh or a world JSON file",
    )
    parser.add_argument(
        "--preset",
        choices=(*PRESETS, "lab", "harsh", "perfect"),
        default=None,
        help='alias of --world for the presets ("perfect": the old name of "ideal", deprecated)',
    )
    parser.add_argument("--seed", type=int, default=0, help="the lab's one seed (default 0)")
    parser.add_argument(
        "--stepper-hz",
        type=float,
        default=10.0,
        help="the board's steps per second (10, the lab's; more runs the twin's robot faster)",
    )


#: s from SIGINT/SIGTERM to the lab closed; past it the process ends anyway (ports close with it)
CLOSE_TIMEOUT_S = 1.5
_WATCHDOG_S = 2.2


def _watchdog(lab_box: list) -> None:
    """Last resort after a signal: remove the lab's files and end the process."""
    for lab in lab_box:
        lab.remove_files()
    print(
        f"sunram-lab twin: not closed {_WATCHDOG_S} s after the signal; ended (ports close "
        "with the process)",
        file=sys.stderr,
        flush=True,
    )
    os._exit(0)


def run(args) -> int:
    """Start the lab, print its endpoints as one JSON line, serve until a signal; then close
    within ``CLOSE_TIMEOUT_S`` whatever the clients do (the pty symlink and the certificate are
    removed on every path)."""
    stop = threading.Event()
    lab_box: list[DigitalLab] = []
    watchdog = threading.Timer(_WATCHDOG_S, _watchdog, args=(lab_box,))
    watchdog.daemon = True

    def on_signal(*_):
        if not stop.is_set():
            stop.set()
            watchdog.start()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    if args.preset == "perfect":
        print('sunram-lab twin: --preset perfect is deprecated; use "ideal"', file=sys.stderr)
        args.preset = "ideal"
    from ..world.spec import preset_and_world

    try:
        preset, world = preset_and_world(args.world or args.preset or "thesis")
    except SunramError as err:
        print(f"sunram-lab twin: --world: {err}", file=sys.stderr)
        return 2
    settings = LabSettings(
        world=world,
        serial_link=args.serial_link,
        accessi_port=args.accessi_port,
        accessi_ws_port=args.accessi_ws_port,
        igtl_port=args.igtl_port,
        preset=preset,
        seed=args.seed,
        stepper_hz=args.stepper_hz,
        accessi_licence=args.accessi_licence,
    )
    if args.accessi_licence is not None and not args.accessi_licence.strip():
        print("sunram-lab twin: --accessi-licence: expected a non-empty hash", file=sys.stderr)
        return 2
    try:
        try:
            lab = DigitalLab(settings)
            lab_box.append(lab)
            lab.start()
        except (SunramError, OSError) as err:
            print(f"sunram-lab twin: could not start: {err}", file=sys.stderr)
            return 2
        stuck = []
        try:
            print(json.dumps(lab.endpoints()), flush=True)
            while not stop.wait(0.5):
                pass
        finally:
            stuck = lab.close(CLOSE_TIMEOUT_S)
        if stuck:
            # their threads may never end: leave now, the ports close with the process
            print(
                f"sunram-lab twin: {', '.join(stuck)} did not close within {CLOSE_TIMEOUT_S} s; "
                "ended anyway (ports close with the process)",
                file=sys.stderr,
                flush=True,
            )
            sys.stdout.flush()
            os._exit(0)
        return 0
    finally:
        watchdog.cancel()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
