"""``sunram-lab simulate``: whole simulated biopsy procedures on the twin, open or closed loop.

Each procedure (``studies.closed_loop.run_procedure``): calibration scan -> automatic
calibration -> a lesion as target -> plan -> discretise -> execute. With ``--json`` it prints::

    {"world": {...},
     "loop": {"loop", "segmenter", "artefact_calibration", "track_lesion"},
     "procedures": [{"seed", "final_tip_error_mm", "path_error_mm", "reinsertions",
                     "seconds", "outcome", "verified", "measured_stages",
                     "estimated_error_mm", "estimate_bound_mm", "reason", "lesion_moved_mm",
                     "lesion_sightings", "lesion_displacement_mm", "drawn": {...}}, ...],
     "summary": {"median_mm", "p95_mm", "max_mm", "verified_share", "success_share",
                 "false_verified"}}

``world`` is the world it ran (``world.spec.World.to_dict``, ``--world NAME|FILE``;
``--preset`` is its alias for the presets), ``drawn`` the values each procedure drew from it.
``outcome`` is how the procedure ended (``"at_target_verified"``: the tip measured in both
slices at the target, its 95 % bound ``estimate_bound_mm`` under the loop's tolerance;
``"unverified"`` otherwise, always for the open loop, which measures nothing; its estimate's
error and bound are then null; ``reason`` says in words why a procedure ended unverified, ""
when verified). ``success_share`` counts only verified procedures under 1.5 mm.
``lesion_moved_mm`` is how far the needle truly moved the lesion (the world's tissue keys);
with ``--track-lesion`` the loop follows it in its frames: ``lesion_sightings`` frames showed
it, ``lesion_displacement_mm`` is what it measured (null without a sighting).

The loop is, by default, the one ``studies.across_worlds`` evaluates: the needle finder with
its artefact calibration (frames of the needle at a known depth in air-free tissue measure its
offset before the procedure), the lesion followed (``"loop"`` in the JSON says what ran).
``--segmenter classical`` (the thesis's method) or ``--no-calibrate-artefact`` print a warning:
on lab seeds 4000-4039 they falsely verified 5 and 6 of 40 procedures, the default none.

``seconds`` is the simulated procedure time (the robot's 10 Hz moves and the frames' latency),
so the same seeds give the same numbers whatever ``--workers`` or ``--scheduler``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from ..errors import SunramError

__all__ = ["HELP", "EXIT_CODES", "UNCALIBRATED_WARNING", "add_arguments", "run"]

HELP = "simulated biopsy procedures on the digital twin, open loop or with the loop closed"

#: printed (stderr) when the segmenter is not the calibrated finder: measured on lab seeds
#: 4000-4039 (40 procedures), the classical segmenter falsely verified 5 and the uncalibrated
#: finder 6 (true tip over 2 mm off), the calibrated finder none
UNCALIBRATED_WARNING = (
    "sunram-lab simulate: warning: the needle segmenter is not the finder with its artefact "
    "calibration; outside the thesis world it can take a track or a bubble for the needle and "
    "verify a tip it never saw (README: the world)"
)
EXIT_CODES = {0: "done", 2: "an argument is rejected or a procedure failed"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``simulate`` options on ``parser``."""
    from ..studies.closed_loop import LOOPS, SEGMENTERS
    from ..world.spec import PRESET_NAMES

    parser.add_argument("--procedures", type=int, default=10, help="how many (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="first seed; procedure i has seed+i")
    parser.add_argument("--loop", choices=LOOPS, default="closed", help="default closed")
    parser.add_argument(
        "--world",
        default=None,
        metavar="NAME|FILE",
        help=f"the twin's world: one of {', '.join(PRESET_NAMES)} (default thesis) or a "
        "world JSON file",
    )
    parser.add_argument(
        "--preset",
        choices=PRESET_NAMES,
        default=None,
        help="alias of --world for the presets",
    )
    parser.add_argument(
        "--segmenter",
        choices=SEGMENTERS,
        default="finder",
        help="the needle segmenter: finder (bubbles and tracks told apart, ambiguous frames not "
        "guessed; the default) or classical (one frame, the tip at the bloom: the thesis's "
        "method, which takes a track or a bubble for the needle and can verify a tip it never "
        "saw outside the thesis world)",
    )
    parser.add_argument(
        "--calibrate-artefact",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with the finder (on by default): measure this needle's artefact offset before "
        "the procedure (frames of it at a known depth in air-free tissue) and undo it in every "
        "frame; --no-calibrate-artefact leaves the finder uncalibrated",
    )
    parser.add_argument(
        "--track-lesion",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the loop follows the lesion in its frames and aims at where it is now (default; "
        "--no-track-lesion aims at the planned target)",
    )
    parser.add_argument("--workers", type=int, default=1, help="local processes (default 1)")
    parser.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="a Dask scheduler, e.g. tcp://host:8786 (needs .[cluster])",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    """Run the procedures and print them; 0 on success, 2 on a rejected argument or failure."""
    from ..studies.closed_loop import ProcedureSettings, run_procedures, summary
    from ..studies.sweep import executor_for
    from ..world.spec import preset_and_world

    if args.procedures < 1 or args.workers < 1:
        print("sunram-lab simulate: --procedures and --workers must be >= 1", file=sys.stderr)
        return 2
    try:
        preset, world = preset_and_world(args.world or args.preset or "thesis")
        if args.calibrate_artefact and args.segmenter != "finder":
            raise ValueError("--calibrate-artefact: needs --segmenter finder")
        calibrate = args.segmenter == "finder" and args.calibrate_artefact is not False
        settings = ProcedureSettings(
            preset=preset, world=world, segmenter=args.segmenter, track_lesion=args.track_lesion,
            artefact_calibration=calibrate,
        )  # fmt: skip
        if not calibrate and args.loop == "closed":
            print(UNCALIBRATED_WARNING, file=sys.stderr)
        executor = executor_for(args.workers, args.scheduler)
        seeds = range(args.seed, args.seed + args.procedures)
        table = run_procedures(seeds, args.loop, settings, executor=executor)
    except (SunramError, ValueError, ImportError, OSError) as exc:
        print(f"sunram-lab simulate: {exc}", file=sys.stderr)
        return 2
    finally:
        if "executor" in locals() and hasattr(executor, "close"):
            executor.close()
    keys = ["seed", "final_tip_error_mm", "path_error_mm", "reinsertions", "seconds"]
    keys += ["outcome", "verified", "measured_stages", "estimated_error_mm", "estimate_bound_mm"]
    keys += ["reason"]
    keys += ["lesion_moved_mm", "lesion_sightings", "lesion_displacement_mm"]
    procedures = [{k: row[k] for k in keys} for row in table[keys].to_dict("records")]
    for p, drawn in zip(procedures, table["drawn"], strict=True):
        p["seed"], p["reinsertions"] = int(p["seed"]), int(p["reinsertions"])
        p["verified"], p["measured_stages"] = bool(p["verified"]), int(p["measured_stages"])
        p["lesion_sightings"] = int(p["lesion_sightings"])
        for k in ("estimated_error_mm", "estimate_bound_mm", "lesion_displacement_mm"):
            p[k] = None if not math.isfinite(p[k]) else float(p[k])
        p["drawn"] = drawn
    out = {
        "world": settings.the_world.to_dict(),
        "loop": {
            "loop": args.loop,
            "segmenter": settings.segmenter,
            "artefact_calibration": settings.artefact_calibration,
            "track_lesion": settings.track_lesion,
        },
        "procedures": procedures,
        "summary": summary(table),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"{'seed':>6} {'tip error mm':>13} {'path error mm':>14} {'reinsert':>9} {'s':>7}  outcome"
    )
    for p in procedures:
        print(
            f"{p['seed']:>6} {p['final_tip_error_mm']:>13.2f} {p['path_error_mm']:>14.2f} "
            f"{p['reinsertions']:>9d} {p['seconds']:>7.1f}  {p['outcome']}"
        )
    s = out["summary"]
    print(
        f"final tip error ({args.loop} loop): median {s['median_mm']:.2f} mm, "
        f"95th percentile {s['p95_mm']:.2f} mm, max {s['max_mm']:.2f} mm; verified "
        f"{100 * s['verified_share']:.0f} %, verified and under 1.5 mm "
        f"{100 * s['success_share']:.0f} %, falsely verified (over 2 mm) {s['false_verified']}"
    )
    return 0
