"""``sunram-lab session``: the whole biopsy procedure headless, on the lab's devices or the twin."""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

import numpy as np

from ..errors import SessionError, SunramError
from ..session.devices import DeviceFault
from ..session.lab import (
    PACES,
    LabConfig,
    TwinProcess,
    open_devices,
    twin_calibration_scan,
    twin_lesion_pcs_mm,
    twin_truth,
)
from ..session.log import EventLog, read_events
from ..session.procedure import Session, SessionSettings, phase_times

__all__ = ["HELP", "EXIT_CODES", "add_arguments", "run", "THESIS_KEYS"]

HELP = "run a whole biopsy session (calibration scan to home) on the lab's devices or the twin"
EXIT_CODES = {
    0: "the procedure completed (needle at the target, retracted, robot home, scanner released)",
    2: "could not start (no devices, a bad config, a twin that did not start, a log to resume "
    "without a plan)",
    3: "refused before anything moved (calibration residual too large, target unreachable, an "
    "input missing): the message says which",
    4: "stopped safely after a device fault (robot holding or retracted, scanner released): the "
    "message says what happened and what to do; continue with --resume LOG",
}

#: the thesis's numbers the phase times are shown beside (III-5)
THESIS_KEYS = {"total": "path_operation_time", "scan": "path_calibration_scan_time"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``session`` options on ``parser``."""
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--twin", action="store_true", help="start the digital lab as a process and use it"
    )
    where.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="the lab's addresses, JSON: serial, accessi, accessi_ws, accessi_certificate, "
        "segmenter (see environment.md)",
    )
    parser.add_argument(
        "--scan", type=Path, metavar="DIR", help="the calibration scan's DICOM folder (the lab)"
    )
    parser.add_argument(
        "--target",
        nargs=3,
        type=float,
        metavar=("X", "Y", "Z"),
        help="the target, RBF mm (default on the twin: a lesion of its phantom, drawn by --seed)",
    )
    parser.add_argument(
        "--direction",
        nargs=3,
        type=float,
        metavar=("DX", "DY", "DZ"),
        help="the needle direction, RBF (default: the planner's, Algorithm 1)",
    )
    parser.add_argument("--seed", type=int, default=0, help="the twin's seed (default 0)")
    parser.add_argument(
        "--pace",
        choices=PACES,
        default=None,
        help="realtime: the lab's timing; fast: the twin's clocks as fast as the computation "
        "allows (the default on the twin; the lab is always realtime)",
    )
    parser.add_argument("--log", type=Path, metavar="DIR", help="log folder (default: new one)")
    parser.add_argument(
        "--resume", type=Path, metavar="DIR", help="continue the session logged in DIR"
    )
    parser.add_argument(
        "--fire", action="store_true", help="post-op: fire the biopsy gun (default: hold)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _fmt_min(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    return f"{m}:{s:02d}"


def _result(session: Session, status: str, message: str | None) -> dict:
    events = read_events(session.log.folder)
    cfg = next((e for e in events if e["kind"] == "config"), {})
    twin = cfg.get("twin")
    final = session.estimated_tip_error_mm
    source = "estimate"
    if twin and session.plan is not None and session.loop is not None:
        # the physical tip when the loop ended (before the post-operative retraction)
        ends = [
            i
            for i, e in enumerate(events)
            if e["kind"] == "phase" and e["phase"] == "intraop" and e["state"] == "end"
        ]
        upto = events[: ends[-1] + 1] if ends else events
        tip = twin_truth(upto, twin["seed"], twin["preset"])
        final = float(np.linalg.norm(tip - session.plan.target_rbf_mm))
        source = "twin truth"
    cycles = sum(
        1
        for e in events
        if e["kind"] == "wire" and e.get("direction") == "tx" and e.get("frame") == "MOVE"
    )
    return {
        "final_tip_error_mm": final,
        "estimated_tip_error_mm": session.estimated_tip_error_mm,
        "tip_error_source": source,
        "reinsertions": None if session.loop is None else int(session.loop.reinsertions),
        "phases": phase_times(events),
        "robot_cycles": cycles,
        "log": str(session.log.folder),
        "events": len(events),
        "status": status,
        "message": message,
    }


def _print(out: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(out))
        return
    from ..thesis import value

    if out["final_tip_error_mm"] is not None:
        print(
            f"final tip error {out['final_tip_error_mm']:.2f} mm ({out['tip_error_source']}), "
            f"{out['reinsertions']} re-insertion(s)"
        )
    phases = out["phases"]
    total = sum(phases.values())
    for name, seconds in phases.items():
        print(f"  {name:8s} {seconds:8.1f} s")
    print(
        f"  total    {total:8.1f} s ({_fmt_min(total)} min; thesis III-5: "
        f"{_fmt_min(value(THESIS_KEYS['total']))} min, of it the calibration scan "
        f"{_fmt_min(value(THESIS_KEYS['scan']))} min)"
    )
    print(f"log {out['log']} ({out['events']} events); {out['status']}")
    if out["message"]:
        print(out["message"], file=sys.stderr)


def _scan_phase(log: EventLog, folder: Path, seed: int, pace: str) -> Path:
    log.append("phase", phase="scan", state="start")
    scan = twin_calibration_scan(folder, seed, pace=pace)
    log.append("phase", phase="scan", state="end", folder=str(scan))
    return scan


def run(args) -> int:  # noqa: C901 - one procedure, its branches are its exits
    """Start or resume a session, run its remaining phases, print the result."""
    twin_proc = None
    if args.resume is not None:
        folder = args.resume
        try:
            events = read_events(folder)
        except (FileNotFoundError, ValueError) as err:
            print(f"sunram-lab session: {err}", file=sys.stderr)
            return 2
        cfg_event = next((e for e in events if e["kind"] == "config"), None)
        if cfg_event is None:
            print(f"sunram-lab session: {folder} records no devices to resume", file=sys.stderr)
            return 2
        config = LabConfig.from_dict(cfg_event)
        pace = cfg_event.get("pace", "realtime")
        log = EventLog(folder)
    else:
        if not args.twin and args.config is None:
            print("sunram-lab session: give --twin or --config FILE", file=sys.stderr)
            return 2
        pace = args.pace or ("fast" if args.twin else "realtime")
        if not args.twin and pace != "realtime":
            print("sunram-lab session: the lab runs at --pace realtime only", file=sys.stderr)
            return 2
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        folder = args.log or Path(f"sunram-session-{stamp}")
        try:
            config = None if args.twin else LabConfig.load(args.config)
        except SunramError as err:
            print(f"sunram-lab session: {err}", file=sys.stderr)
            return 2
        log = EventLog(folder)
        try:
            if args.twin:
                twin_proc = TwinProcess(Path(folder) / "twin", args.seed, "thesis", pace)
                twin_proc.start()
                config = twin_proc.config()
        except SunramError as err:
            print(f"sunram-lab session: {err}", file=sys.stderr)
            return 2
        log.append("config", pace=pace, **config.to_dict())
    twin = config.twin
    try:
        previous = None
        if args.resume is not None:
            previous = next(
                (
                    e["session_id"]
                    for e in reversed(events)
                    if e["kind"] == "scanner" and e.get("action") == "registered"
                ),
                None,
            )
        devices = open_devices(config, log, pace, previous)
    except SunramError as err:
        log.append("abort", phase="connect", message=str(err))
        print(f"sunram-lab session: cannot connect: {err}", file=sys.stderr)
        if twin_proc is not None:
            twin_proc.stop()
        return 2
    status, message, code = "completed", None, 0
    session = None
    try:
        if args.resume is not None:
            try:
                session = Session.resume(
                    log, devices.controller, devices.scanner, devices.segmenter
                )
            except SessionError as err:
                print(f"sunram-lab session: {err}", file=sys.stderr)
                return 2
            session.run()
        else:
            from ..studies.closed_loop import workspace_map

            session = Session(
                devices.controller,
                devices.scanner,
                devices.segmenter,
                log,
                SessionSettings(fire=args.fire),
                workspace=None if args.direction else workspace_map(),
            )
            if twin:
                scan = _scan_phase(log, Path(folder) / "scan", int(twin["seed"]), pace)
            elif args.scan is not None:
                scan = args.scan
            else:
                scan = None
            target = {}
            if args.target is not None:
                target["target_rbf_mm"] = np.array(args.target)
            elif twin:
                target["target_pcs_mm"] = twin_lesion_pcs_mm(int(twin["seed"]))
            if args.direction is not None:
                target["direction"] = np.array(args.direction)
            session.run(scan, **target)
    except DeviceFault as fault:
        status, message, code = "stopped safely", str(fault), 4
    except SessionError as err:
        status, message, code = "refused", str(err), 3
    finally:
        devices.close()
    out = _result(session, status, message)
    log.append("result", **{k: v for k, v in out.items() if k != "phases"}, phases=out["phases"])
    log.close()
    if code != 4 and twin and twin.get("pid"):
        # the session that finishes stops the twin it (or the session it resumed) started
        TwinProcess.stop_pid(int(twin["pid"]), proc=twin_proc.proc if twin_proc else None)
    elif code == 4 and twin:
        out["message"] = (
            f"{message}\nthe twin (pid {twin['pid']}) keeps running, holding the robot, for "
            f"sunram-lab session --resume {folder}"
        )
    _print(out, args.json)
    return code
