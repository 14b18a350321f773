"""``sunram-lab move``: one set-point to the controller, through the joint guard."""

from __future__ import annotations

import argparse
import json
import sys

from ..errors import ControllerError, GuardError
from ..hardware.controller import Controller, ControllerSettings, LinkError

__all__ = ["HELP", "EXIT_CODES", "add_arguments", "run"]

HELP = "move the robot to one absolute step set-point (checked by the joint guard first)"
EXIT_CODES = {
    0: "reached and acknowledged",
    3: "refused by the guard (outside a joint limit or not finite): nothing was sent",
    4: "the link failed (no port, no ACK, NACKs, no DONE): the robot was told to stop",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``move`` options on ``parser``."""
    parser.add_argument("--port", required=True, metavar="PATH", help="the controller's tty")
    parser.add_argument(
        "--steps",
        nargs=5,
        type=int,
        required=True,
        metavar=("S1", "S2", "S3", "S4", "S5"),
        help="absolute set-point, library steps from q = 0 (home is 0 0 0 0 -166)",
    )
    parser.add_argument("--baudrate", type=int, default=115200, help="serial speed (115200)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    """Resync, move through the guard, print the acknowledged position."""
    robot = Controller(args.port, ControllerSettings(baudrate=args.baudrate))
    try:
        robot.resync()
        result = robot.move_to(args.steps)
    except GuardError as err:
        print(f"sunram-lab move: refused: {err}", file=sys.stderr)
        return 3
    except (LinkError, ControllerError) as err:
        print(f"sunram-lab move: {err}", file=sys.stderr)
        return 4
    finally:
        robot.close()
    out = {
        "acknowledged_steps": [int(v) for v in result.acknowledged_steps],
        "seconds": round(result.seconds, 3),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"acknowledged steps {out['acknowledged_steps']} after {out['seconds']} s")
    return 0
