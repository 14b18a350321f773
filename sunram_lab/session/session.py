"""One biopsy session over the devices: pre-operative, intra-operative, post-operative (Fig. 3,
II-A's envisioned procedure, II-D, II-F).

``Session(controller, scanner, segmenter, log)`` is given its devices (the lab's clients from
``hardware``, or the same clients pointed at the twin); it never builds them itself.

Pre-operative (``preop``)
    the calibration scan (a ``Volume`` or its DICOM folder) → automatic calibration
    (``calibration.calibrate``; a residual above ``max_residual_mm`` refuses the scan) → the
    target (RBF, or PCS as the MPR picker gives it) checked for reach (``planning.check_target``
    with the breast surface) → the entry (``planning.line_entry`` along a given direction, else
    Algorithm 1, ``planning.automatic_entry``) → the Table II path (``plan_from_entry``) →
    its integer steps (``discretise_path``).
Intra-operative (``intraop``)
    the path over the controller and the closed loop over the scanner link and the segmenter
    (``procedure.intraop.run_loop`` with ``session.devices``' adapters).
The needle's artefact calibration (``calibrate_needle``, between the two; issue 19.4)
    frames of the needle held still at a known depth in a calibration phantom
    (``procedure.needle_calibration.NeedleCalibration``: the lab's recording, or the twin's,
    ``twin.lab.twin_needle_calibration``), the segmenter (``NeedleFinder``) calibrated on them
    and the calibration logged (``artefact_frame`` events with their pixels, an
    ``artefact_calibration`` event), so a resumed session's segmenter gets it back. A frame the
    finder cannot read is left out; none read refuses (``SessionError``), nothing has moved.
Post-operative (``postop``)
    fire the biopsy gun or hold (a logged decision: the gun is the clinician's), retract J5 to
    the home stroke (straight back along the needle), bring J1-J4 home, release the scanner.
    The gun is fired only on a loop whose outcome is ``"at_target_verified"`` and, with
    ``SessionSettings.fire_needs_calibrated_needle`` (the default), a segmenter calibrated to
    this needle's artefact: asked to fire otherwise, the session holds and logs the
    ``decision`` with the reason. (Measured on the twin's ``lab`` world, tuning seeds 4000-4039:
    a loop with an uncalibrated segmenter verified 5-6 of 40 procedures whose tip was 2-3 mm
    off; with the calibration none.)

Never a claim without a measurement (issue 19): the loop's outcome (``feedback.policy.OUTCOMES``)
is on the ``loop`` event with ``verified``, ``measured_stages``, ``estimated_error_mm`` and
``estimate_bound_mm``, and in ``summary()``; a safe stop makes it ``"aborted"`` (on the
``abort`` event too).

A phase whose inputs are missing is refused with a ``SessionError`` naming them (no calibration,
target unreachable, a link not connected). A device that fails mid-procedure ends in a **safe
stop**: the robot holds (a lost link: the board holds its position) or, when the link still
works and the scanner failed, retracts J5 out of the breast; the scanner is released; the log
gets an ``abort`` event with the message, which says what happened and what to do. Anything
else that goes wrong inside a phase is a fault too: any other exception is an "internal error"
(device "session", its traceback in the abort event; retract when the link works, as for the
scanner), and a signal (``devices.Interrupted``, ``KeyboardInterrupt``, ``SystemExit``) sends
STOP and holds, the abort event naming the signal, before it is raised on.

Every step is in the ``EventLog``: ``phase`` start/end with both clocks, the calibration and
the plan (so a resumed session does not scan again), every command and its ``done``, the wire
frames, every frame's geometry and timestamps, every segmentation, clock reading, estimate and
decision. ``Session.replay(log)`` plays the intra-operative phase back through the loop and
rebuilds its estimates offline; ``Session.resume(log, ...)`` continues a session whose process
died: it re-synchronises the controller, plays the logged part of the phase back (no
acknowledged move is sent again; an interrupted one is completed from the position read) and
goes live where the log ends.
"""

from __future__ import annotations

import dataclasses
import signal
import threading
import time
import traceback
from pathlib import Path

import numpy as np

from .. import frames
from ..calibration.pipeline import calibrate
from ..errors import (
    CalibrationError,
    FeedbackError,
    PlanningError,
    ScannerError,
    SessionError,
    UnreachableError,
)
from ..feedback.policy import LOOP_KALMAN, LoopPolicy
from ..feedback.scanplane import SliceSettings
from ..hardware.controller import home_steps
from ..imaging.dicom import read_series
from ..imaging.volume import Volume
from ..planning.mesh import breast_mesh_from_scan
from ..procedure.intraop import run_loop
from ..procedure.needle_calibration import (
    NeedleCalibration,
    artefact_fields,
    artefact_from_fields,
    calibrate_segmenter,
    takes_calibration,
)
from ..procedure.preop import Plan, PreopSettings, plan, residual_refusal
from ..robot.kinematics import forward
from ..robot.model import SUNRAM7
from .devices import (
    ADVICE,
    AccessiScanner,
    ControllerRobot,
    DeviceFault,
    Interrupted,
    LoggedClock,
    LoggedSegmenter,
    Replayer,
    plane_fields,
)
from .log import EventLog, read_events

__all__ = ["PHASES", "SessionSettings", "Plan", "Session", "Replay", "phase_times", "needle_track"]

PHASES = ("preop", "intraop", "postop")


@dataclasses.dataclass(frozen=True)
class SessionSettings:
    """What a session does (defaults: the thesis's set-up, the loop's defaults).

    Attributes
    ----------
    policy : the closed loop's ``LoopPolicy``.
    max_residual_mm : a calibration with a larger marker residual is refused, mm.
    workspace_threshold : Algorithm 1's IK quality mask (IV-A: 0.4).
    max_angle_deg : orientation tolerance of the discretised path (II-E), deg.
    slice : the real-time slice (``feedback.SliceSettings``; square for Access-i).
    frame_timeout_s, max_bad_frames : the scanner adapter's stall bound and fault count.
    fire : post-operative decision: fire the biopsy gun (True) or hold (False).
    save_pixels : keep frame pixels in the log (replay needs them only to re-segment).
    fire_needs_calibrated_needle : fire only when the segmenter was calibrated to this needle
        (``Session.calibrate_needle``) as well as the loop verified (module docstring).
    """

    policy: LoopPolicy = LoopPolicy()
    max_residual_mm: float = 1.5
    workspace_threshold: float = 0.4
    max_angle_deg: float = 2.0
    slice: SliceSettings = SliceSettings()
    frame_timeout_s: float = 0.5
    max_bad_frames: int = 6
    fire: bool = False
    save_pixels: bool = True
    fire_needs_calibrated_needle: bool = True

    def preop(self) -> PreopSettings:
        """The pre-operative part as ``procedure.PreopSettings``."""
        return PreopSettings(
            max_residual_mm=self.max_residual_mm,
            workspace_threshold=self.workspace_threshold,
            max_angle_deg=self.max_angle_deg,
        )

    def plane_settings(self) -> dict:
        return self.slice.keywords()


def phase_times(events) -> dict:
    """``{phase: wall seconds}`` from a log's ``phase`` events (a phase run twice, before and
    after a crash, counts both runs; a phase still open counts up to the last event)."""
    out: dict[str, float] = {}
    open_at: dict[str, float] = {}
    for e in events:
        if e["kind"] == "resume":  # the process died: its open phases end at its last event
            died = e.get("previous_last_mono_s", e["t_mono_s"])
            for name, t0 in open_at.items():
                out[name] = out.get(name, 0.0) + max(0.0, died - t0)
            open_at = {}
        if e["kind"] == "phase":
            if e["state"] == "start":
                open_at[e["phase"]] = e["t_mono_s"]
            elif e["phase"] in open_at:
                t0 = open_at.pop(e["phase"])
                out[e["phase"]] = out.get(e["phase"], 0.0) + e["t_mono_s"] - t0
    if events:
        last = events[-1]["t_mono_s"]
        for name, t0 in open_at.items():
            out[name] = out.get(name, 0.0) + max(0.0, last - t0)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Replay:
    """An intra-operative phase played back from its log (``Session.replay``).

    Attributes
    ----------
    plan : the logged ``Plan``.
    loop : the rebuilt ``LoopResult`` (stages with estimates and decisions, commands).
    logged_estimates : (S, 6) the estimates the live session logged (empty when it died
        before the loop ended).
    events : the log's events.
    """

    plan: Plan
    loop: object
    logged_estimates: np.ndarray
    events: list

    @property
    def estimates(self) -> np.ndarray:
        """(S, 6) the rebuilt estimates, one per stage (tip RBF mm, unit direction)."""
        return np.array([s.estimate for s in self.loop.stages])


class Session:
    """One biopsy over the given devices (module docstring).

    Parameters
    ----------
    controller : ``hardware.Controller`` (its port is opened by the intra-operative phase),
        or None (pre-operative work only).
    scanner : ``hardware.AccessiClient``, registered and in control, or None.
    segmenter : ``segment(frame, hint=...) -> NeedleSegment | None``
        (``feedback.classical_segmenter``, or the segmentation service's client wrapped).
    log : an ``EventLog`` or the folder to log to.
    settings : ``SessionSettings``.
    workspace : the IK workspace map of Algorithm 1 (``procedure.workspace_map()``), needed only
        when no needle direction is given.
    """

    def __init__(
        self,
        controller,
        scanner,
        segmenter,
        log,
        settings: SessionSettings = SessionSettings(),  # noqa: B008 (frozen)
        *,
        workspace=None,
    ):
        self.controller, self.scanner, self.segmenter = controller, scanner, segmenter
        self.log = log if isinstance(log, EventLog) else EventLog(log)
        self.settings = settings
        self.workspace = workspace
        self.plan: Plan | None = None
        self.calibration = None
        self.volume = None
        self.mesh = None
        self.loop = None
        self.completed: list[str] = []
        self.stopped: str | None = None
        self._replayer: Replayer | None = None
        self._postop_done = 0
        self.aborted = False
        self.fired: bool | None = None
        self.fire_refused: str | None = None
        self.artefact = None  # the needle's ArtefactCalibration (calibrate_needle)
        self._loop_began = False  # an intra-operative phase start is logged

    # ------------------------------------------------------------------ helpers

    def _phase(self, name: str, state: str, **fields) -> None:
        self.log.append("phase", phase=name, state=state, **fields)
        if state == "end":
            self.completed.append(name)

    def _refuse(self, phase: str, message: str):
        self.log.append("refused", phase=phase, message=message)
        raise SessionError(f"{phase}: {message}")

    # ------------------------------------------------------------------ pre-operative

    def preop(self, scan=None, *, target_rbf_mm=None, target_pcs_mm=None, direction=None) -> Plan:
        """Calibrate from ``scan``, check the target, plan the entry and path, discretise
        (``calibrate`` then ``plan_target``; the picker goes between them).

        Parameters
        ----------
        scan : the calibration scan, a ``Volume`` or its DICOM folder.
        target_rbf_mm, target_pcs_mm : (3,) the target, in RBF or in PCS (the picker's).
        direction : (3,) needle direction in RBF, or None for the planner's (Algorithm 1).

        Raises
        ------
        SessionError
            no scan, no target, a calibration that fails or whose residual is too large, a
            target outside the breast or unreachable, no entry: nothing has moved.
        """
        missing = []
        if scan is None and self.calibration is None:
            missing.append("the calibration scan")
        if target_rbf_mm is None and target_pcs_mm is None:
            missing.append("a target")
        if missing:
            self._refuse("preop", f"missing {' and '.join(missing)}; give them to preop()")
        if scan is not None:
            self.calibrate(scan)
        return self.plan_target(
            target_rbf_mm=target_rbf_mm, target_pcs_mm=target_pcs_mm, direction=direction
        )

    def calibrate(self, scan):
        """The pre-operative phase's first half: read the scan, calibrate, and refuse a
        calibration whose largest marker residual exceeds ``max_residual_mm``; the
        ``Calibration`` (``self.volume``, ``self.mesh`` the breast surface in RBF)."""
        s = self.settings
        if scan is None:
            self._refuse("preop", "missing the calibration scan (a Volume or its DICOM folder)")
        self._phase("preop", "start")
        volume = scan if isinstance(scan, Volume) else read_series(Path(scan))
        source = "volume" if isinstance(scan, Volume) else str(scan)
        self.log.append(
            "scan", shape=list(volume.voxels.shape), spacing_mm=volume.spacing_mm, source=source
        )
        try:
            cal = calibrate(volume, max_residual_mm=s.max_residual_mm, workers=1)
        except CalibrationError as err:
            self._refuse("preop", f"the calibration failed: {err}")
        residual = cal.max_residual_found_mm
        self.log.append(
            "calibration",
            rbf_from_pcs=cal.rbf_from_pcs,
            fre_mm=float(cal.registration.fre_mm),
            max_residual_mm=residual,
            ok=bool(cal.ok),
            warnings=list(cal.warnings),
        )
        if not cal.ok:
            self._refuse("preop", residual_refusal(cal, s.max_residual_mm))
        self.volume, self.calibration = volume, cal
        self.mesh = breast_mesh_from_scan(volume, cal.rbf_from_pcs @ volume.pcs_from_dcs)
        return cal

    def plan_target(self, *, target_rbf_mm=None, target_pcs_mm=None, direction=None) -> Plan:
        """The pre-operative phase's second half: the target checked for reach (inside the
        breast, reachable), the entry, the path and its steps; the ``Plan``."""
        s = self.settings
        if self.calibration is None:
            self._refuse("preop", "no calibration: calibrate from the calibration scan first")
        if target_rbf_mm is None and target_pcs_mm is None:
            self._refuse("preop", "missing a target (RBF, or PCS as the picker gives it)")
        t = self.calibration.rbf_from_pcs
        target = (
            np.asarray(target_rbf_mm, float)
            if target_rbf_mm is not None
            else frames.apply(t, np.asarray(target_pcs_mm, float))
        )
        if direction is None and self.workspace is None:
            self._refuse(
                "preop",
                "no needle direction and no workspace map for Algorithm 1: give a direction or "
                "the workspace (procedure.workspace_map())",
            )
        try:
            self.plan = plan(
                target,
                scan=self.volume,
                calibration=self.calibration,
                mesh=self.mesh,
                direction=direction,
                workspace=self.workspace,
                settings=s.preop(),
            )
        except (PlanningError, UnreachableError) as err:
            self._refuse("preop", f"target {np.round(target, 2).tolist()} RBF mm refused: {err}")
        self.log.append("plan", **self.plan.fields())
        self._phase("preop", "end")
        return self.plan

    # ------------------------------------------------------------------ the needle

    @property
    def loop_begun(self) -> bool:
        """Whether the intra-operative phase has begun (in this process, or in the one a resumed
        session's log was written by)."""
        return "intraop" in self.completed or self._loop_began

    def calibrate_needle(self, acquisition):
        """Calibrate the segmenter to this needle's artefact (module docstring): the frames of
        ``acquisition`` (a ``NeedleCalibration`` or its ``.npz`` file) logged with their pixels,
        ``segmenter.calibrate`` on them with the known tip, the calibration logged; the
        ``ArtefactCalibration``.

        Raises
        ------
        SessionError
            after the intra-operative phase began, an unreadable acquisition, a segmenter that
            takes no calibration, or no frame in which the needle was found: nothing moved.
        """
        phase = "needle calibration"
        if self.loop_begun:
            self._refuse(
                phase, "the intra-operative phase has begun: calibrate the needle before it"
            )
        if self.segmenter is None:
            self._refuse(phase, "no segmenter given to calibrate")
        if not takes_calibration(self.segmenter):
            self._refuse(
                phase,
                f"the segmenter ({type(self.segmenter).__name__}) cannot be calibrated to its "
                "needle; use feedback.needle_finder.NeedleFinder",
            )
        if not isinstance(acquisition, NeedleCalibration):
            try:
                acquisition = NeedleCalibration.load(acquisition)
            except SessionError as err:
                self._refuse(phase, str(err).removeprefix("needle calibration "))
        for f in acquisition.frames:
            fields = plane_fields(f.plane)
            if self.settings.save_pixels:
                self.log.save_frame(f.pixels, kind="artefact_frame", **fields)
            else:
                self.log.append("artefact_frame", **fields)
        try:
            cal = calibrate_segmenter(self.segmenter, acquisition)
        except SessionError as err:
            self._refuse(phase, str(err).removeprefix("needle calibration: "))
        except FeedbackError as err:
            self._refuse(
                phase,
                f"no frame of the {len(acquisition.frames)} could be read ({err}); image the "
                "still needle in air-free tissue, in the slice, and calibrate again",
            )
        self.log.append(
            "artefact_calibration",
            frames=len(acquisition.frames),
            tip_pcs_mm=acquisition.tip_pcs_mm,
            **artefact_fields(cal),
        )
        self.artefact = cal
        return cal

    # ------------------------------------------------------------------ intra-operative

    def _require_links(self, phase: str) -> None:
        missing = []
        if self.controller is None:
            missing.append("the controller (no link given)")
        if self.scanner is None and phase == "intraop":
            missing.append("the scanner (no Access-i client given)")
        if self.segmenter is None and phase == "intraop":
            missing.append("the needle segmenter")
        if missing:
            self._refuse(phase, f"missing {', '.join(missing)}")

    @staticmethod
    def fault_of(exc: BaseException, phase: str) -> DeviceFault:
        """The ``DeviceFault`` that stands for ``exc`` in ``phase``: itself, a signal's
        (reason "interrupted", ``signal_name``) or an internal error's (reason "internal", the
        traceback in ``traceback``)."""
        if isinstance(exc, DeviceFault):
            return exc
        if isinstance(exc, Interrupted | KeyboardInterrupt | SystemExit):
            name = (
                exc.signal_name
                if isinstance(exc, Interrupted)
                else "SIGINT"
                if isinstance(exc, KeyboardInterrupt)
                else "SystemExit"
            )
            fault = DeviceFault(
                "session", "interrupted", f"{phase}: stopped by {name}. {ADVICE['interrupted']}"
            )
            fault.signal_name = name
            return fault
        fault = DeviceFault(
            "session",
            "internal",
            f"{phase}: internal error, {exc.__class__.__name__}: {str(exc)[:300]}. "
            f"{ADVICE['internal']}",
        )
        fault.traceback = "".join(traceback.format_exception(exc))
        return fault

    def _safe_stop(self, robot: ControllerRobot | None, fault: DeviceFault, phase: str) -> None:
        """The robot holds (a lost link, a refused set-point, a signal: STOP) or retracts J5 out
        of the breast (a scanner fault or an internal error, when the link works); the scanner
        is released; an ``abort`` event with the message. Never raises an ``Exception``;
        SIGINT and SIGTERM wait until it is done (blocked, then delivered)."""
        mask = _block_signals()
        try:
            self._safe_stop_unshielded(robot, fault, phase)
        finally:
            _unblock_signals(mask)

    def _safe_stop_unshielded(self, robot, fault: DeviceFault, phase: str) -> None:
        action = "hold" if robot is not None else "none"
        if robot is not None:
            retract = fault.device == "scanner" or fault.reason == "internal"
            if retract and self.controller.synchronised:
                try:
                    here = self.controller.position_steps
                    back = here.copy()
                    back[4] = min(int(here[4]), int(home_steps()[4]))
                    if back[4] != here[4]:
                        robot.phase = "abort"
                        robot.move_to(back)
                        action = "retract"
                except Exception:  # noqa: BLE001 - the retraction failed: hold
                    action = "hold"
            if action == "hold":
                robot.stop()
        released = self.release_scanner()
        position = None
        if self.controller is not None:
            position = self.controller.position_steps
        self.stopped, self.aborted = str(fault), True
        extra = {}
        if getattr(fault, "signal_name", None):
            extra["signal"] = fault.signal_name
        if getattr(fault, "traceback", None):
            extra["traceback"] = fault.traceback
        self.log.append(
            "abort",
            phase=phase,
            device=fault.device,
            reason=fault.reason,
            action=action,
            scanner_released=released,
            position_steps=position,
            message=str(fault),
            outcome="aborted",
            **extra,
        )

    def _stop_on(self, exc: BaseException, robot, phase: str) -> DeviceFault:
        """The safe stop for ``exc`` raised inside ``phase``; the fault to raise (a signal's
        own exception is raised on by the caller)."""
        fault = self.fault_of(exc, phase)
        self._safe_stop(robot, fault, phase)
        return fault

    def release_scanner(self) -> bool:
        """Stop the template, close the stream, release control, deregister (best effort)."""
        if self.scanner is None:
            return True
        try:
            self.scanner.close()
            ok = True
        except Exception as err:  # noqa: BLE001 - best effort, logged
            self.log.append("scanner", action="release failed", message=str(err))
            ok = False
        self.log.append("scanner", action="released")
        return ok

    def intraop(self):
        """Run the path and the closed loop; the ``LoopResult``.

        Raises
        ------
        SessionError
            no plan, a link missing (refused before anything moves), or a device fault (after
            the safe stop; ``DeviceFault``, a ``SessionError``).
        """
        if self.plan is None:
            self._refuse("intraop", "no plan: run the pre-operative phase (preop) first")
        self._require_links("intraop")
        s = self.settings
        p = self.plan
        self._phase("intraop", "start", resumed=self._replayer is not None)
        self._loop_began = True
        robot = ControllerRobot(self.controller, self.log, "intraop")
        try:
            robot.connect()
            scanner = AccessiScanner(
                self.scanner,
                self.log,
                frame_timeout_s=s.frame_timeout_s,
                max_frame_age_s=s.policy.max_frame_age_s,
                max_bad_frames=s.max_bad_frames,
                save_pixels=s.save_pixels,
            )
            try:
                scanner.start()
            except ScannerError as err:
                raise DeviceFault("scanner", "stalled", f"{err}; check the scanner link") from err
            segmenter = LoggedSegmenter(self.segmenter, self.log)
            clock = LoggedClock(self.log)
            if self._replayer is not None:
                self._replayer.live = (robot, scanner, segmenter, clock)
                feed = self._replayer
                calls = (feed, feed, feed.segment, feed.clock)
            else:
                calls = (robot, scanner, segmenter, clock)
            result = run_loop(
                calls[0],
                calls[1],
                calls[2],
                p.path_steps,
                p.entry_pose,
                p.q_target,
                p.rbf_from_pcs,
                clock=calls[3],
                policy=s.policy,
                kalman=LOOP_KALMAN,
                plane_settings=s.plane_settings(),
            )
        except DeviceFault as fault:
            self._safe_stop(robot, fault, "intraop")
            raise
        except Exception as err:  # an internal error or a device's unnamed one: a fault too
            raise self._stop_on(err, robot, "intraop") from err
        except BaseException as exc:  # a signal: the safe stop, then on
            self._stop_on(exc, robot, "intraop")
            raise
        self.loop = result
        for k, st in enumerate(result.stages):
            self.log.append(
                "estimate",
                sync=k == len(result.stages) - 1,
                stage=k,
                insertion=st.insertion,
                depth_mm=st.depth_mm,
                measured=st.measured,
                action=st.action,
                estimate=st.estimate,
                lateral_error_mm=st.lateral_error_mm,
                tip_error_mm=st.tip_error_mm,
                decision=st.decision,
                frames_discarded=st.frames_discarded,
                frames_missing=st.frames_missing,
                plane_mismatch=st.plane_mismatch,
                estimate_bound_mm=_finite(st.estimate_bound_mm),
            )
        fields = result.outcome_fields()
        self.log.append(
            "loop",
            reinsertions=result.reinsertions,
            estimate=result.estimate,
            joint_offset=result.joint_offset,
            commands=len(result.commands),
            estimated_tip_error_mm=self.estimated_tip_error_mm,
            **{**fields, "estimate_bound_mm": _finite(fields["estimate_bound_mm"])},
        )
        self._phase("intraop", "end")
        return result

    @property
    def outcome(self) -> str | None:
        """How the procedure ended (``feedback.policy.OUTCOMES``): ``"aborted"`` after a safe
        stop, else the loop's outcome; None before the loop ended."""
        if self.aborted:
            return "aborted"
        return None if self.loop is None else self.loop.outcome

    def outcome_fields(self) -> dict:
        """``{"outcome", "verified", "measured_stages", "estimated_error_mm",
        "estimate_bound_mm", "reason", "fired", "fire_refused", "artefact_calibrated"}`` (None
        where there is no loop; ``reason``: why the loop held unverified, or the abort's)."""
        loop = {} if self.loop is None else self.loop.outcome_fields()
        return {
            "outcome": self.outcome,
            "verified": self.outcome == "at_target_verified",
            "measured_stages": loop.get("measured_stages"),
            "estimated_error_mm": _finite(loop.get("estimated_error_mm")),
            "estimate_bound_mm": _finite(loop.get("estimate_bound_mm")),
            "reason": self._outcome_reason(loop),
            "fired": self.fired,
            "fire_refused": self.fire_refused,
            "artefact_calibrated": self.artefact is not None,
        }

    def _outcome_reason(self, loop: dict) -> str | None:
        """Why the procedure did not end verified: the safe stop's fault, the loop's
        ``reason``; "" when verified, None before the loop ended."""
        if self.aborted:
            return self.stopped
        return loop.get("reason")

    def fire_refusal(self, fire: bool) -> str | None:
        """Why the gun may not be fired now (None: it may, or it was not asked to): only a
        loop that ended ``"at_target_verified"`` fires (issue 19)."""
        if not fire:
            return None
        if self.outcome == "at_target_verified":
            if self.settings.fire_needs_calibrated_needle and self.artefact is None:
                return (
                    "fire refused: the loop verified the tip, but this session logged no "
                    "calibration of the needle's artefact (Session.calibrate_needle: the needle "
                    "at a known depth in a calibration phantom), so its measurement may be "
                    "offset by the artefact; the gun holds. Image the needle and decide by hand"
                )
            return None
        tol = self.settings.policy.verify_tolerance_mm
        return (
            f"fire refused: the loop's outcome is {self.outcome or 'none (no loop ran)'!r}, not "
            "'at_target_verified' (the tip measured at the target in the first and the cross "
            f"slice, its 95 % bound under {tol} mm); the gun holds. Image the needle and decide "
            "by hand, or run the procedure again"
            + (f". Why: {why}" if (why := self._outcome_reason(
                {} if self.loop is None else self.loop.outcome_fields())) else "")
        )

    @property
    def estimated_tip_error_mm(self) -> float | None:
        """The last estimated tip's distance from the target, mm (None before the loop)."""
        if self.loop is None or self.plan is None:
            return None
        return float(np.linalg.norm(self.loop.estimate[:3] - self.plan.target_rbf_mm))

    # ------------------------------------------------------------------ post-operative

    def postop(self, fire: bool | None = None) -> None:
        """Fire or hold (logged), retract J5 to the home stroke, J1-J4 home, release. Asked to
        fire on a loop that did not end ``"at_target_verified"``, it holds (``fire_refusal``:
        the ``decision`` event and ``fire_refused`` say why)."""
        self._require_links("postop")
        requested = self.settings.fire if fire is None else bool(fire)
        self.fire_refused = self.fire_refusal(requested)
        fire = requested and self.fire_refused is None
        self._phase("postop", "start")
        robot = ControllerRobot(self.controller, self.log, "postop")
        try:
            position = robot.connect()
            self.fired = fire
            self.log.append(
                "decision",
                decision="fire" if fire else "hold",
                requested="fire" if requested else "hold",
                outcome=self.outcome,
                reason=self.fire_refused,
            )
            home = home_steps()
            back = position.copy()
            back[4] = min(int(position[4]), int(home[4]))
            for target in (back, home):
                if not np.array_equal(self.controller.position_steps, target):
                    robot.move_to(target)
        except DeviceFault as fault:
            self._safe_stop(robot, fault, "postop")
            raise
        except Exception as err:
            raise self._stop_on(err, robot, "postop") from err
        except BaseException as exc:
            self._stop_on(exc, robot, "postop")
            raise
        self.release_scanner()
        self._phase("postop", "end")

    # ------------------------------------------------------------------ whole

    def run(self, scan=None, *, needle_calibration=None, **target) -> dict:
        """All three phases (``preop`` keywords: ``target_rbf_mm`` / ``target_pcs_mm``,
        ``direction``), the needle calibrated between the first two when
        ``needle_calibration`` is given (a ``NeedleCalibration``, its file, or a callable
        ``plan -> NeedleCalibration``) and the needle is not calibrated yet; the ``summary``."""
        if "preop" not in self.completed:
            self._before_motion("preop", lambda: self.preop(scan, **target))
        if needle_calibration is not None and self.artefact is None and not self.loop_begun:
            self._before_motion(
                "needle calibration", lambda: self._calibrate_with(needle_calibration)
            )
        if "intraop" not in self.completed:
            self.intraop()
        if "postop" not in self.completed:
            self.postop()
        return self.summary()

    def _before_motion(self, phase: str, step):
        """``step()`` of a phase before anything moves: a ``SessionError`` is its refusal; any
        other exception a fault of ``phase`` (logged, no robot to stop); a signal logged and
        raised on."""
        try:
            return step()
        except SessionError:
            raise
        except Exception as err:  # nothing has moved: no robot to stop
            raise self._stop_on(err, None, phase) from err
        except BaseException as exc:
            self._stop_on(exc, None, phase)
            raise

    def _calibrate_with(self, needle_calibration):
        """``calibrate_needle`` on ``run``'s ``needle_calibration`` (a callable is given the
        plan; its refusal is logged as ``calibrate_needle``'s are)."""
        acquisition = needle_calibration
        if callable(needle_calibration):
            try:
                acquisition = needle_calibration(self.plan)
            except SessionError as err:
                self._refuse("needle calibration", str(err).removeprefix("needle calibration: "))
        return self.calibrate_needle(acquisition)

    def summary(self) -> dict:
        """``{"estimated_tip_error_mm", "reinsertions", "phases", "log", "events",
        "completed", "stopped"}`` and ``outcome_fields()``."""
        events = read_events(self.log.folder)
        return {
            **self.outcome_fields(),
            "estimated_tip_error_mm": self.estimated_tip_error_mm,
            "reinsertions": None if self.loop is None else int(self.loop.reinsertions),
            "phases": phase_times(events),
            "log": str(self.log.folder),
            "events": len(events),
            "completed": list(self.completed),
            "stopped": self.stopped,
        }

    def close(self) -> None:
        self.log.close()

    # ------------------------------------------------------------------ replay, resume

    @staticmethod
    def _logged(folder):
        events = read_events(folder)
        plans = [e for e in events if e["kind"] == "plan"]
        if not plans:
            raise SessionError(
                f"the log in {folder} holds no plan: the session died in its pre-operative "
                "phase; start it again (nothing had moved)"
            )
        return events, Plan.from_event(plans[-1])

    @classmethod
    def replay(
        cls,
        log,
        settings: SessionSettings = SessionSettings(),  # noqa: B008 (frozen)
    ) -> Replay:
        """The intra-operative phase of the log in ``log`` (a folder) played back through the
        loop, offline: the estimates and decisions rebuilt (``Replay``).

        Raises ``SessionError`` when the log holds no plan, ends mid-phase (resume it), or
        the loop takes another decision than the logged one (a log of another loop version).
        """
        folder = log.folder if isinstance(log, EventLog) else Path(log)
        events, plan = cls._logged(folder)
        feed = Replayer(events, folder, live=None)
        try:
            result = run_loop(
                feed,
                feed,
                feed.segment,
                plan.path_steps,
                plan.entry_pose,
                plan.q_target,
                plan.rbf_from_pcs,
                clock=feed.clock,
                policy=settings.policy,
                kalman=LOOP_KALMAN,
                plane_settings=settings.plane_settings(),
            )
        except SessionError as err:
            raise SessionError(
                f"replay of {folder}: {err}; if the session died, resume it first"
            ) from err
        logged = np.array([e["estimate"] for e in events if e["kind"] == "estimate"])
        return Replay(plan, result, logged.reshape(-1, 6), events)

    @classmethod
    def resume(
        cls,
        log,
        controller,
        scanner,
        segmenter,
        settings: SessionSettings = SessionSettings(),  # noqa: B008 (frozen)
    ) -> Session:
        """The session logged in ``log`` (a folder), ready to continue where it died.

        The plan comes from the log (no new scan). ``run()`` then skips the completed phases;
        the intra-operative phase re-synchronises the controller and plays the logged part
        back (no acknowledged move sent again) before it goes live.
        """
        folder = log.folder if isinstance(log, EventLog) else Path(log)
        events, plan = cls._logged(folder)
        done = [e["phase"] for e in events if e["kind"] == "phase" and e["state"] == "end"]
        session = cls(
            controller, scanner, segmenter, log if isinstance(log, EventLog) else folder, settings
        )
        session.plan = plan
        session.completed = [p for p in PHASES if p in done]
        calibrations = [e for e in events if e["kind"] == "artefact_calibration"]
        session._loop_began = any(
            e["kind"] == "phase" and e["phase"] == "intraop" and e["state"] == "start"
            for e in events
        )
        if calibrations:  # the needle was calibrated: the segmenter gets it back
            if not takes_calibration(segmenter):
                raise SessionError(
                    f"the log in {folder} calibrated the needle's artefact, but the segmenter "
                    f"given ({type(segmenter).__name__}) takes no calibration; resume with the "
                    "needle finder (feedback.needle_finder.NeedleFinder)"
                )
            session.artefact = artefact_from_fields(calibrations[-1])
            segmenter.artefact = session.artefact
        before = [e for e in events if e["kind"] != "scanner"]  # this process's registration
        session.log.append(
            "resume",
            completed=session.completed,
            events=len(events),
            previous_last_mono_s=before[-1]["t_mono_s"] if before else None,
            artefact_calibrated=session.artefact is not None,
        )
        if "intraop" not in session.completed:
            # the intra-operative events of every earlier attempt, in order
            session._replayer = Replayer(events, folder, live=None)
        else:
            session.loop = cls.replay(folder, settings).loop
        return session


_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _block_signals():
    """Block SIGINT and SIGTERM (main thread only: elsewhere they are not delivered); the mask
    to restore, or None."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)


def _unblock_signals(mask) -> None:
    if mask is not None:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def _finite(value):
    """``value`` as a float, None when it is None or not finite (JSON has no NaN)."""
    if value is None or not np.isfinite(value):
        return None
    return float(value)


def tip_error_to_target(tip_rbf_mm, plan: Plan) -> float:
    """Distance of a tip (RBF mm) from the plan's target, mm."""
    return float(np.linalg.norm(np.asarray(tip_rbf_mm, float) - plan.target_rbf_mm))


def planned_tip(plan: Plan) -> np.ndarray:
    """(3,) the planned target configuration's tip (RBF mm)."""
    return forward(plan.q_target, SUNRAM7)[0]


def wall_time() -> float:
    return time.time()


def needle_track(events) -> dict:
    """The needle of a logged session against its plan, for
    ``figures.session_needle_vs_plan``: ``entry_rbf_mm``, ``direction``, ``target_rbf_mm`` (3,) and
    (N, 3) RBF mm ``commanded_tips`` (FK of every acknowledged intra-operative set-point),
    ``measured_tips`` (every segmented tip, through its frame's plane and the calibration) and
    ``estimated_tips`` (the filter's, one per stage, once the loop has ended)."""
    from .devices import plane_from_fields, segment_from_fields

    plan = next((e for e in reversed(events) if e["kind"] == "plan"), None)
    if plan is None:
        raise SessionError("the log holds no plan yet: nothing to draw")
    p = Plan.from_event(plan)
    done = [e["steps"] for e in events if e["kind"] == "done" and e.get("phase") == "intraop"]
    commanded = (
        forward(SUNRAM7.q_from_steps(np.array(done, dtype=np.int64)), SUNRAM7)[0]
        if done
        else np.zeros((0, 3))
    )
    measured, frame = [], None
    for e in events:
        if e["kind"] == "frame":
            frame = e
        elif e["kind"] == "segment" and e.get("found") and frame is not None:
            seg = segment_from_fields(e)
            measured.append(seg.to_rbf(plane_from_fields(frame), p.rbf_from_pcs)[0])
    estimates = [e["estimate"][:3] for e in events if e["kind"] == "estimate"]
    return {
        "entry_rbf_mm": p.entry_rbf_mm,
        "direction": p.direction,
        "target_rbf_mm": p.target_rbf_mm,
        "commanded_tips": commanded,
        "measured_tips": np.array(measured).reshape(-1, 3),
        "estimated_tips": np.array(estimates).reshape(-1, 3),
    }
