"""``sunram-lab discretise``: integer steps for a target tip and needle direction (II-E)."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from ..errors import UnreachableError
from ..robot import discretise as dz

__all__ = ["HELP", "EXIT_CODES", "add_arguments", "run", "METHODS"]

HELP = "integer joint steps for a target needle tip and direction (thesis II-E)"
EXIT_CODES = {0: "steps found", 2: "the target is unreachable or an argument is rejected"}

#: --method choices -> what they run
METHODS = ("optimal", "rounding", "grid", "joint_effect")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``discretise`` options on ``parser``."""
    parser.add_argument(
        "--tip",
        nargs=3,
        type=float,
        required=True,
        metavar=("X", "Y", "Z"),
        help="target needle tip in RBF, mm",
    )
    parser.add_argument(
        "--direction",
        nargs=3,
        type=float,
        required=True,
        metavar=("DX", "DY", "DZ"),
        help="needle direction in RBF (any length)",
    )
    parser.add_argument(
        "--max-angle-deg",
        type=float,
        default=2.0,
        help="orientation tolerance of --method optimal, degrees (default 2)",
    )
    parser.add_argument(
        "--method",
        choices=METHODS,
        default="optimal",
        help="optimal (ours, exact), rounding, grid (thesis, 10^5) or "
        "joint_effect (thesis Algorithm 2)",
    )
    parser.add_argument(
        "--iterations",
        type=int,
        default=1000,
        help="joint_effect iterations (default 1000, as Table V)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    """Compute and print; 0 on success, 2 if unreachable or the input is rejected."""
    tip, direction = np.array(args.tip), np.array(args.direction)
    try:
        if args.method == "optimal":
            res = dz.optimal_steps(tip, direction, args.max_angle_deg)
        elif args.method == "rounding":
            res = dz.round_steps(tip, direction)
        elif args.method == "grid":
            res = dz.grid_search(tip, direction)
        else:
            res = dz.joint_effect_search(tip, direction, iterations=args.iterations)
    except (UnreachableError, ValueError) as exc:
        print(f"sunram-lab discretise: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(res.as_dict()))
        return 0
    print(f"method      {res.method}")
    print(f"steps       {res.steps.tolist()}")
    print(f"q           {np.round(res.q, 6).tolist()} (rad, mm)")
    print(f"tip         {np.round(res.tip_rbf_mm, 3).tolist()} mm")
    print(f"tip error   {res.tip_error_mm:.4f} mm")
    print(f"angle       {res.angle_deg:.3f} deg")
    print(f"time        {res.seconds:.3f} s")
    if res.certificate is not None:
        c = res.certificate
        print(
            f"optimality  exhaustive over {c.n_candidates} (s1..s4) within {c.max_angle_deg} deg; "
            f"{c.n_evaluated} evaluated, the rest bounded below by "
            f"{c.pruned_lower_bound_mm:.3f} mm"
        )
    return 0
