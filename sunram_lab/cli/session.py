"""``sunram-lab session``: the whole biopsy procedure headless, on the lab's devices or the twin."""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import signal
import sys
import threading
from pathlib import Path

import numpy as np

from ..errors import SessionError, SunramError
from ..procedure.needle_calibration import NeedleCalibration
from ..session.devices import DeviceFault, Interrupted
from ..session.lab import NEEDLE_SEGMENTERS, LabConfig, open_devices
from ..session.log import LOG_NAME, EventLog, read_events
from ..session.session import Session, SessionSettings, phase_times
from ..twin.lab import (
    twin_calibration_scan,
    twin_lesion_pcs_mm,
    twin_needle_calibration,
    twin_truth,
)
from ..twin.process import PACES, TwinProcess
from ..world.spec import World, preset_and_world

__all__ = ["HELP", "EXIT_CODES", "add_arguments", "run", "THESIS_KEYS"]

HELP = "run a whole biopsy session (calibration scan to home) on the lab's devices or the twin"
EXIT_CODES = {
    0: "the procedure completed (needle at the target, retracted, robot home, scanner released)",
    2: "could not start (no devices, a bad config, a twin that did not start, a log to resume "
    "without a plan)",
    3: "refused before anything moved (calibration residual too large, target unreachable, an "
    "input missing): the message says which",
    4: "stopped safely after a device fault or an internal error (robot holding or retracted, "
    "scanner released, the traceback in the log): the message says what happened and what to "
    "do; continue with --resume LOG",
    130: "stopped by SIGINT after a safe stop (STOP sent, robot holding, scanner released, the "
    "twin stopped)",
    143: "stopped by SIGTERM, as for SIGINT",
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
    from ..world.spec import PRESET_NAMES

    parser.add_argument(
        "--world",
        default=None,
        metavar="NAME|FILE",
        help=f"the twin's world (with --twin): one of {', '.join(PRESET_NAMES)} (default "
        "thesis) or a world JSON file; the log and the result echo it",
    )
    parser.add_argument(
        "--preset",
        choices=PRESET_NAMES,
        default=None,
        help="alias of --world for the presets",
    )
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
    parser.add_argument(
        "--segmenter",
        choices=NEEDLE_SEGMENTERS,
        default=None,
        help="the needle segmenter in this process when the config names no segmentation "
        "service: finder (the twin's default; calibrated to the needle's artefact before the "
        "procedure) or classical (no calibration: --fire is then refused); default: the "
        "config's needle_segmenter (classical when it names none), the finder on the twin",
    )
    parser.add_argument(
        "--needle-calibration",
        type=Path,
        metavar="FILE",
        help="the lab's recording of the needle held still at a known depth in a calibration "
        "phantom (.npz, procedure.needle_calibration.NeedleCalibration.save); on the twin the "
        "twin images its own after the plan",
    )
    parser.add_argument(
        "--no-needle-calibration",
        action="store_true",
        help="on the twin: do not calibrate the finder to the needle (--fire is then refused)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _fmt_min(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    return f"{m}:{s:02d}"


def _result(log: EventLog, session: Session | None, status: str, message: str | None) -> dict:
    events = read_events(log.folder)
    cfg = next((e for e in events if e["kind"] == "config"), {})
    twin = cfg.get("twin")
    final = None if session is None else session.estimated_tip_error_mm
    source = "estimate"
    if twin and session is not None and session.plan is not None and session.loop is not None:
        # the physical tip when the loop ended (before the post-operative retraction)
        ends = [
            i
            for i, e in enumerate(events)
            if e["kind"] == "phase" and e["phase"] == "intraop" and e["state"] == "end"
        ]
        upto = events[: ends[-1] + 1] if ends else events
        tip = twin_truth(upto, twin["seed"], twin["preset"], twin.get("world"))
        final = float(np.linalg.norm(tip - session.plan.target_rbf_mm))
        source = "twin truth"
    cycles = sum(
        1
        for e in events
        if e["kind"] == "wire" and e.get("direction") == "tx" and e.get("frame") == "MOVE"
    )
    loop = None if session is None else session.loop
    world = None
    if twin:
        world = twin.get("world") or World.preset(twin.get("preset", "thesis")).to_dict()
    return {
        "world": world,
        "final_tip_error_mm": final,
        "estimated_tip_error_mm": None if session is None else session.estimated_tip_error_mm,
        "tip_error_source": source,
        "reinsertions": None if loop is None else int(loop.reinsertions),
        "phases": phase_times(events),
        "robot_cycles": cycles,
        "log": str(log.folder),
        "events": len(events),
        "status": status,
        "message": message,
        **({} if session is None else session.outcome_fields()),  # issue 19: outcome, fire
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
    if out.get("world"):
        print(f"world {out['world']['name']}")
    if out.get("outcome") is not None:
        refused = out.get("fire_refused")
        why = out.get("reason") if out["outcome"] != "at_target_verified" else None
        print(f"outcome {out['outcome']}" + (f" ({why})" if why and not refused else "")
              + (f"; {refused}" if refused else ""))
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


#: said on stderr when the session's segmenter will not be calibrated to its needle
UNCALIBRATED_NEEDLE = (
    "sunram-lab session: WARNING, the needle segmenter is not calibrated to this needle's "
    "artefact (the twin's lab world measured 5-6 of 40 procedures falsely verified so); --fire "
    "will be refused"
)


def _recorded_calibration(args, needle_segmenter: str, service: str):
    """``(the lab's recording loaded, None)`` or ``(None, why it cannot be used)``, checked
    before anything is scanned: ``--needle-calibration`` needs the finder in this process."""
    if args.needle_calibration is None:
        return None, None
    if args.no_needle_calibration:
        return None, "give --needle-calibration FILE or --no-needle-calibration, not both"
    if service:
        return None, (
            f"--needle-calibration: the segmentation service ({service}) cannot be calibrated "
            "to the needle; leave the config's segmenter empty to segment in this process"
        )
    if needle_segmenter != "finder":
        return None, (
            f"--needle-calibration: the {needle_segmenter} segmenter cannot be calibrated to "
            "the needle; use --segmenter finder"
        )
    try:
        return NeedleCalibration.load(args.needle_calibration), None
    except SessionError as err:
        return None, str(err)


def _needle_calibration(args, config: LabConfig, recorded=None):
    """What ``Session.run`` calibrates the needle with: the lab's recording (``recorded``,
    loaded from ``--needle-calibration``), on the twin a callable imaging the twin's needle
    along the plan, or None (a warning on stderr: the segmenter will not be calibrated)."""
    finder = not config.segmenter and config.needle_segmenter == "finder"
    if recorded is not None:
        return recorded
    twin = config.twin
    if finder and twin and not args.no_needle_calibration:
        seed, preset, world = int(twin["seed"]), twin.get("preset", "thesis"), twin.get("world")

        def image_the_twin_needle(plan):
            return twin_needle_calibration(seed, plan, preset, world)

        return image_the_twin_needle
    print(UNCALIBRATED_NEEDLE, file=sys.stderr)
    return None


def _scan_phase(log: EventLog, folder: Path, seed: int, pace: str) -> Path:
    log.append("phase", phase="scan", state="start")
    scan = twin_calibration_scan(folder, seed, pace=pace)
    log.append("phase", phase="scan", state="end", folder=str(scan))
    return scan


class _Signals:
    """SIGINT and SIGTERM raise ``Interrupted`` (once: a second signal during the safe stop is
    noted and ignored, so the stop completes); the previous handlers come back on exit."""

    NAMES = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}

    def __init__(self):
        self.received: list[str] = []
        self._previous: dict = {}

    def _handle(self, signum, frame):
        name = self.NAMES.get(signum, str(signum))
        self.received.append(name)
        if len(self.received) == 1:
            raise Interrupted(name, 128 + signum)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in self.NAMES:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _fail(message: str, code: int = 2) -> int:
    print(f"sunram-lab session: {message}", file=sys.stderr)
    return code


def run(args) -> int:
    """Start or resume a session, run its remaining phases, print the result (``EXIT_CODES``);
    SIGINT and SIGTERM end it with a safe stop (exit 130, 143), never a traceback."""
    with _Signals() as signals:
        state = {"twin_proc": None, "twin": None, "log": None}
        try:
            return _run(args, state)
        except Interrupted as sig:
            # outside a phase (connecting, the scan, between phases): nothing moves
            log = state["log"]
            if log is not None and not log.closed:
                if not any(
                    e["kind"] == "abort" and e.get("signal") for e in read_events(log.folder)
                ):
                    log.append(
                        "abort",
                        phase="session",
                        reason="interrupted",
                        signal=sig.signal_name,
                        action="none",
                        message=f"stopped by {sig.signal_name}",
                    )
                log.close()
            twin_note = _stop_twin(state, "the session was stopped")
            print(f"sunram-lab session: stopped by {sig.signal_name}{twin_note}", file=sys.stderr)
            return sig.exit_code
        finally:
            if signals.received[1:]:
                print(
                    f"sunram-lab session: ignored {', '.join(signals.received[1:])} during the "
                    "safe stop",
                    file=sys.stderr,
                )


def _stop_twin(state: dict, why: str) -> str:
    """Stop the session's twin (the one it started, or the one a log names once its identity is
    checked); a note for the message ("" without a twin)."""
    proc, twin = state.get("twin_proc"), state.get("twin")
    if proc is not None:
        alive = proc.alive()
        proc.stop()
        pid = proc.pid
        return f"; {why}: its twin (pid {pid}) " + ("stopped" if alive else "was dead already")
    if twin and twin.get("pid"):
        problem = TwinProcess.check_identity(twin)
        if problem is None:
            TwinProcess.stop_pid(int(twin["pid"]))
            return f"; {why}: its twin (pid {twin['pid']}) stopped"
        return f"; {problem}"
    return ""


def _run(args, state: dict) -> int:  # noqa: C901 - one procedure, its branches are its exits
    twin_proc = None
    if args.resume is not None:
        folder = args.resume
        try:
            events = read_events(folder)
        except (FileNotFoundError, ValueError) as err:
            return _fail(str(err))
        configs = [e for e in events if e["kind"] == "config"]
        if not configs:
            return _fail(f"{folder} records no devices to resume")
        if len(configs) > 1:
            return _fail(
                f"{folder} holds {len(configs)} sessions (a log folder reused): it cannot tell "
                "which to resume; give each session its own --log folder"
            )
        if args.world is not None or args.preset is not None:
            return _fail(
                f"--world/--preset: a resumed session runs in the world its log names "
                f"({folder}); leave them out"
            )
        cfg_event = configs[0]
        try:
            config = LabConfig.from_dict(cfg_event)
        except SessionError as err:
            return _fail(f"{folder}: {err}")
        if args.segmenter is not None and args.segmenter != config.needle_segmenter:
            return _fail(
                f"--segmenter: a resumed session segments as its log says "
                f"({config.needle_segmenter}); leave it out"
            )
        recorded, problem = _recorded_calibration(args, config.needle_segmenter, config.segmenter)
        if problem is not None:
            return _fail(problem)
        state["twin"] = config.twin
        pace = cfg_event.get("pace", "realtime")
        if config.twin:
            problem = TwinProcess.check_identity(config.twin)
            if problem is not None:
                return _fail(f"cannot resume {folder}: {problem}; start a new session")
        if not any(e["kind"] == "plan" for e in events):
            note = _stop_twin(state, "nothing had moved")
            return _fail(
                f"the log in {folder} holds no plan: the session died in its pre-operative "
                f"phase; start it again (nothing had moved){note}"
            )
        log = EventLog(folder)
        state["log"] = log
    else:
        if not args.twin and args.config is None:
            return _fail("give --twin or --config FILE")
        pace = args.pace or ("fast" if args.twin else "realtime")
        if not args.twin and pace != "realtime":
            return _fail("the lab runs at --pace realtime only")
        named = args.world or args.preset
        if named is not None and not args.twin:
            return _fail("--world/--preset set the twin's world: give them with --twin")
        try:
            preset, world = preset_and_world(named or "thesis")
        except SunramError as err:
            return _fail(f"--world: {err}")
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        folder = args.log or Path(f"sunram-session-{stamp}")
        if (Path(folder) / LOG_NAME).exists():
            return _fail(
                f"{folder} already holds a session log ({LOG_NAME}); continue it with --resume "
                f"{folder}, or give a new --log folder"
            )
        try:
            config = None if args.twin else LabConfig.load(args.config)
        except SunramError as err:
            return _fail(str(err))
        # the segmenter in this process: --segmenter, else the config's, else the finder (twin)
        needle_segmenter = args.segmenter or (config.needle_segmenter if config else "finder")
        recorded, problem = _recorded_calibration(
            args, needle_segmenter, config.segmenter if config else ""
        )
        if problem is not None:
            return _fail(problem)
        if config is not None:
            config = dataclasses.replace(config, needle_segmenter=needle_segmenter)
        log = EventLog(folder)
        state["log"] = log
        if args.twin:
            twin_proc = TwinProcess(Path(folder) / "twin", args.seed, preset, pace, world=world)
            state["twin_proc"] = twin_proc
            try:
                twin_proc.start()  # a signal meanwhile: start() stops it
            except SunramError as err:
                return _fail(str(err))
            config = LabConfig.of_twin(twin_proc, needle_segmenter=needle_segmenter)
        log.append("config", pace=pace, **config.to_dict())
        if twin_proc is not None:
            twin_proc.outlive()  # the log names it: from now on it outlives a crash
        state["twin"] = config.twin
    if config.insecure:
        print(f"sunram-lab session: WARNING, Access-i {config.tls}", file=sys.stderr)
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
        log.close()
        note = _stop_twin(state, "the procedure cannot go on")
        return _fail(f"cannot connect: {err}{note}")
    status, message, code = "completed", None, 0
    session = None
    try:
        if args.resume is not None:
            try:
                session = Session.resume(
                    log, devices.controller, devices.scanner, devices.segmenter,
                    SessionSettings(fire=args.fire),
                )
            except SessionError as err:
                devices.close()
                log.close()
                note = _stop_twin(state, "the procedure cannot go on")
                return _fail(f"{err}{note}")
            # a session that died before it calibrated the needle calibrates it now
            done = session.artefact is not None or session.loop_begun
            session.run(
                needle_calibration=None if done else _needle_calibration(args, config, recorded)
            )
        else:
            from ..procedure.preop import workspace_map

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
            needle_calibration = _needle_calibration(args, config, recorded)
            target = {}
            if args.target is not None:
                target["target_rbf_mm"] = np.array(args.target)
            elif twin:
                target["target_pcs_mm"] = twin_lesion_pcs_mm(
                    int(twin["seed"]), twin.get("world"), twin.get("preset", "thesis")
                )
            if args.direction is not None:
                target["direction"] = np.array(args.direction)
            session.run(scan, needle_calibration=needle_calibration, **target)
    except DeviceFault as fault:
        status, message, code = "stopped safely", str(fault), 4
    except SessionError as err:
        status, message, code = "refused", str(err), 3
    except Exception as err:  # noqa: BLE001 - outside a phase (the scan, the workspace map)
        fault = Session.fault_of(err, "session")
        log.append(
            "abort",
            phase="session",
            device="session",
            reason="internal",
            action="none",
            message=str(fault),
            traceback=fault.traceback,
        )
        status, message, code = "stopped safely", str(fault), 4
    except Interrupted:
        devices.close()
        raise
    devices.close()
    out = _result(log, session, status, message)
    log.append("result", **{k: v for k, v in out.items() if k != "phases"}, phases=out["phases"])
    log.close()
    resumable = code == 4 and any(e["kind"] == "plan" for e in read_events(log.folder))
    if twin and not resumable:
        # the session that ends stops the twin it (or the session it resumed) started
        note = _stop_twin(state, "the session ended")
        if code != 0 and note:
            out["message"] = f"{message}{note}"
    elif twin:
        alive = twin_proc.alive() if twin_proc else TwinProcess.check_identity(twin) is None
        if alive:
            out["message"] = (
                f"{message}\nthe twin (pid {twin['pid']}) keeps running, holding the robot, for "
                f"sunram-lab session --resume {folder}"
            )
        else:
            out["message"] = (
                f"{message}\nthe twin (pid {twin['pid']}) is dead (it exited or was killed): "
                "the session cannot be resumed on it; start a new one"
            )
    _print(out, args.json)
    return code
