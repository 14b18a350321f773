"""The devices behind the closed loop's calls, every exchange written to the session's log.

``procedure.intraop.run_loop`` asks for ``robot.move_to(steps)``, ``scanner.acquire(plane)``,
``segmenter(frame, hint=...)`` and ``clock()``. Here those calls go to the lab's clients (or
the twin's, which speak the same protocols) and into the ``EventLog``:

``WireTap``
    wraps the controller's serial port (``Controller(serial_factory=...)``): every frame
    written (MOVE, QUERY, STOP) and read (ACK, NACK, DONE, REPORT) is one ``wire`` event,
    flushed, not fsynced; the command events around them are.
``ControllerRobot``
    ``move_to(steps)``: a ``command`` event (fsynced) before anything is sent, the move through
    ``hardware.Controller`` (guard, per-cycle set-points, ACK/DONE), then a ``done`` event
    (fsynced) with the acknowledged steps; a failed link is a ``link_error`` event and a
    ``DeviceFault`` that says what happened and what to do. The set-point goes to the guard
    as given, before any cast: one it refuses (a fraction, NaN, a limit) is a
    ``guard_refused`` event and a ``DeviceFault`` (reason "guard"), nothing sent.
``AccessiScanner``
    ``acquire(plane)``: sets the slice when the plane changes (a ``slice`` event), waits for the
    newest frame, logs its geometry and timestamps (``frame``, pixels in the side file) and
    returns it with ``acquired_s`` on the session's clock (the scanner's acquisition time).
    A frame acquired before the slice was set, and not older than ``max_frame_age_s``, is in
    flight (the old plane arriving late, or
    one the scanner had set only in part: Access-i sets orientation, position, field of view,
    resolution one call at a time): a ``frame_in_flight`` event, and the next frame is
    awaited (within ``frame_timeout_s``). A frame from another plane than commanded
    (``hardware.accessi.check_plane``), one older than
    ``max_frame_age_s``, an unreadable one and a stalled stream are ``frame_rejected`` events;
    the loop discards such frames itself (it checks plane and age), and after
    ``max_bad_frames`` of them in a row the scanner is faulty: ``DeviceFault``. An unreadable
    one (a corrupted image message: ``ImageMessageError``, or any decoder error of
    ``DECODE_ERRORS`` the parser let through) never reaches the loop: the request
    returns no frame (``frame_missing``), and the fault's message names the frames of the run.
``LoggedSegmenter``
    the segmenter (``feedback.classical_segmenter`` or the segmentation service's client);
    each result is a ``segment`` event.
``LoggedClock``
    ``time.monotonic`` (one clock for every process on the machine, so a resumed process
    continues the time base of the one that died), every reading a ``clock`` event.

``Replayer`` plays a log back through the same calls (``session.replay``): ``move_to`` returns
the logged acknowledgements, ``acquire`` the logged frames, the segmenter the logged results
and ``clock`` the logged readings, in the order they happened, so the loop takes the same
decisions again; when the log runs out it hands over to live devices (a resumed session) or
stops (``ReplayExhausted``).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import serial

from ..errors import (
    ControllerError,
    GuardError,
    ImageMessageError,
    ScannerError,
    SegmenterError,
    SessionError,
)
from ..feedback.needle import NeedleSegment
from ..feedback.scanplane import ScanPlane
from ..hardware import wire
from ..hardware.accessi import check_plane, plane_mismatch
from ..hardware.controller import LinkError, steps_from_wire

__all__ = [
    "DeviceFault",
    "Interrupted",
    "DECODE_ERRORS",
    "ReplayExhausted",
    "WireTap",
    "tapped_serial",
    "ControllerRobot",
    "LiveFrame",
    "AccessiScanner",
    "LoggedSegmenter",
    "LoggedClock",
    "Replayer",
    "plane_fields",
    "plane_from_fields",
]

#: what to do after each kind of device fault (the session's stop message ends with it)
ADVICE = {
    "unplugged": "check the controller's USB-serial cable and adapter, then resume the session "
    "(sunram-lab session --resume LOG): it reads the position and does not repeat a move",
    "no_ack": "the board does not answer: check its power and the cable, then resume",
    "nack_storm": "the board refused every retry: if the NACKs say CHECKSUM the line damages "
    "frames (cable, connector, ground); if BUSY the board is overloaded; fix it, then resume",
    "nack": "the board refused the set-point: check its limits and state, then resume",
    "done_timeout": "a joint did not reach its set-point (air pressure, a blocked stepper): check "
    "the pneumatics, then resume",
    "wrong_plane": "the scanner images elsewhere than commanded: check the slice at the "
    "console (a slice update it did not take), then resume",
    "stale": "the frames are older than the bound when they arrive: check the scanner's "
    "reconstruction load and that its clock is synchronised with the host's, then resume",
    "unreadable": "the image stream delivers corrupted image messages (cut short, or pixel "
    "data that is not base64 or does not fill rows × columns), each discarded; TLS would have "
    "refused damage on the wire, so the scanner's image sender made them: check the image "
    "format is raw 16-bit and restart the real-time template at the console, then resume",
    "stalled": "the image stream stopped: check the real-time template still runs at the "
    "console, then resume",
    "guard": "the joint guard refused the loop's set-point (nothing was sent; the board holds "
    "its position): a fault of the planning or the loop, not of the robot; keep the log and "
    "report it, then retract by hand or resume",
    "internal": "an error inside sunram_lab (its traceback is in the log's abort event): keep "
    "the log and report it; the robot was stopped, then resume or start again",
    "interrupted": "the session was stopped by a signal; resume it (sunram-lab session --resume "
    "LOG) or start again",
}

#: what a parser or decoder raises on a malformed message (besides the named errors): a
#: message that raises one of them is unreadable, as an ``ImageMessageError`` is
DECODE_ERRORS = (
    ValueError,
    TypeError,
    KeyError,
    IndexError,
    OverflowError,
    RecursionError,
    UnicodeDecodeError,
)


class DeviceFault(SessionError):
    """A device failed during the procedure; the session stops safely.

    Attributes
    ----------
    device : "controller" or "scanner".
    reason : a key of ``ADVICE`` ("unplugged", "nack_storm", "stale", ...).
    last_acknowledged_steps : (5,) the controller's last acknowledged position, or None.
    """

    def __init__(self, device: str, reason: str, message: str, last_acknowledged_steps=None):
        super().__init__(message)
        self.device, self.reason = device, reason
        self.last_acknowledged_steps = (
            None if last_acknowledged_steps is None else np.asarray(last_acknowledged_steps)
        )


class Interrupted(BaseException):
    """A signal ends the session (``sunram-lab session`` raises it from its SIGINT and SIGTERM
    handlers): like ``KeyboardInterrupt`` it is not an ``Exception``, so nothing on the way
    swallows it; the phases catch it for their safe stop and raise it on.

    Attributes
    ----------
    signal_name : "SIGINT", "SIGTERM", ...
    exit_code : 128 + the signal's number (130, 143).
    """

    def __init__(self, signal_name: str, exit_code: int):
        super().__init__(f"stopped by {signal_name}")
        self.signal_name, self.exit_code = signal_name, int(exit_code)


class ReplayExhausted(SessionError):
    """A replay asked for more than the log holds (the log ends mid-procedure)."""


# ---------------------------------------------------------------------------- controller


class WireTap:
    """A serial port that logs every frame it carries (``Controller(serial_factory=...)``).

    Parameters
    ----------
    port : the open port (``serial.Serial`` or one with its calls).
    log : the ``EventLog``.
    """

    def __init__(self, port, log):
        self._port, self._log = port, log
        self._rx, self._tx = wire.FrameReader(), wire.FrameReader()

    def _record(self, direction: str, items) -> None:
        for item in items:
            if isinstance(item, wire.Frame):
                self._log.append(
                    "wire",
                    sync=False,
                    direction=direction,
                    frame=item.kind.name,
                    frame_seq=item.seq,
                    values=list(item.values),
                    code=item.code,
                )
            else:
                self._log.append(
                    "wire", sync=False, direction=direction, frame="BAD", reason=str(item.reason)
                )

    def write(self, data: bytes):
        n = self._port.write(data)
        self._record("tx", self._tx.feed(data))
        return n

    def read(self, size: int = 1) -> bytes:
        data = self._port.read(size)
        if data:
            self._record("rx", self._rx.feed(data))
        return data

    def __getattr__(self, name):
        return getattr(self._port, name)


def _shown(values) -> str:
    """``values`` as text for a message (NaN and infinities are not JSON)."""
    try:
        return str(np.asarray(values, dtype=float).reshape(-1).tolist())
    except (TypeError, ValueError, OverflowError):
        return repr(values)[:200]


def tapped_serial(log, factory=serial.Serial):
    """A ``serial_factory`` for ``Controller`` whose ports log their frames (``WireTap``)."""

    def make(*args, **kwargs):
        return WireTap(factory(*args, **kwargs), log)

    return make


class ControllerRobot:
    """``run_loop``'s robot over ``hardware.Controller`` (module docstring).

    Parameters
    ----------
    controller : a ``hardware.Controller`` (opened and resynchronised by ``connect``).
    log : the ``EventLog``.
    phase : written into every command event ("intraop", "postop").
    """

    def __init__(self, controller, log, phase: str = "intraop"):
        self.controller, self.log, self.phase = controller, log, phase
        self.commands = 0

    def connect(self) -> np.ndarray:
        """Open the link and read the position (a ``resync`` event); (5,) steps."""
        try:
            position = self.controller.resync()
        except LinkError as err:
            raise self._fault(err) from err
        except ControllerError as err:  # the port cannot be opened
            self.log.append("link_error", reason="unplugged", message=str(err))
            raise DeviceFault("controller", "unplugged", f"{err}; {ADVICE['unplugged']}") from err
        self.log.append("resync", steps=position)
        return position

    def _fault(self, err: LinkError) -> DeviceFault:
        last = err.last_acknowledged_steps
        self.log.append(
            "link_error", reason=err.reason, message=str(err), last_acknowledged_steps=last
        )
        advice = ADVICE.get(err.reason, "check the controller, then resume")
        return DeviceFault("controller", err.reason, f"{err}. {advice}", last)

    def _refused(self, err: Exception, raw) -> DeviceFault:
        who = "the joint guard" if isinstance(err, GuardError) else "the controller"
        text = f"{who} refused the set-point {raw} (nothing was sent): {err}"
        self.log.append("guard_refused", phase=self.phase, command=self.commands, message=text)
        position = self.controller.position_steps
        return DeviceFault("controller", "guard", f"{text}. {ADVICE['guard']}", position)

    def move_to(self, steps) -> np.ndarray:
        """Move to ``steps`` (5,) whole library steps; the acknowledged steps.

        The set-point is checked by the guard as given, before any cast (a fraction, NaN or
        an overflowing value is refused, never rounded or wrapped): a refusal, like a failed
        link, is a ``DeviceFault`` (nothing sent)."""
        try:
            s = self.controller.check(steps)
        except (GuardError, ControllerError) as err:
            raise self._refused(err, _shown(steps)) from err
        self.log.append(
            "command",
            phase=self.phase,
            steps=s,
            from_steps=self.controller.position_steps,
            command=self.commands,
        )
        try:
            result = self.controller.move_to(s)
        except LinkError as err:
            raise self._fault(err) from err
        except (GuardError, ControllerError) as err:
            raise self._refused(err, _shown(s)) from err
        ack = np.asarray(result.acknowledged_steps, dtype=np.int64)
        self.log.append(
            "done",
            phase=self.phase,
            steps=ack,
            command=self.commands,
            cycles=result.frames,
            retries=result.retries,
            seconds=result.seconds,
        )
        self.commands += 1
        return ack

    def stop(self) -> None:
        """STOP (the board holds its position), best effort; a ``stop`` event."""
        try:
            self.controller.stop()
            self.log.append("stop", device="controller", sent=True)
        except (LinkError, OSError, serial.SerialException) as err:
            self.log.append("stop", device="controller", sent=False, message=str(err))


# ---------------------------------------------------------------------------- scanner


@dataclasses.dataclass(frozen=True, eq=False)
class LiveFrame:
    """A frame as the loop sees it: ``pixels`` (rows, cols) float32, ``plane`` (the geometry
    the frame reports), ``acquired_s`` (session clock), ``number`` (the stream's)."""

    pixels: np.ndarray
    plane: ScanPlane
    acquired_s: float
    number: int


def plane_fields(plane: ScanPlane) -> dict:
    """A ``ScanPlane`` as JSON fields (exact: floats round-trip through JSON)."""
    return {
        "centre_pcs_mm": plane.centre_pcs_mm,
        "read": plane.read,
        "phase": plane.phase,
        "normal": plane.normal,
        "pixel_spacing_mm": plane.pixel_spacing_mm,
        "shape": list(plane.shape),
        "thickness_mm": plane.thickness_mm,
    }


def plane_from_fields(d: dict) -> ScanPlane:
    """The ``ScanPlane`` of ``plane_fields``."""
    return ScanPlane(
        np.array(d["centre_pcs_mm"], float),
        np.array(d["read"], float),
        np.array(d["phase"], float),
        np.array(d["normal"], float),
        np.array(d["pixel_spacing_mm"], float),
        tuple(int(v) for v in d["shape"]),
        float(d["thickness_mm"]),
    )


class AccessiScanner:
    """``run_loop``'s scanner over ``hardware.AccessiClient`` (module docstring).

    Parameters
    ----------
    client : an ``AccessiClient``, registered and in control (``start`` opens the template).
    log : the ``EventLog``.
    clock : the session's clock (``time.monotonic``).
    frame_timeout_s : how long one request waits for a frame before it counts as stalled.
    max_frame_age_s : a frame older than this when it arrives is stale (the loop's bound).
    max_bad_frames : rejected frames in a row (stale, wrong plane, unreadable, stalled) after
        which the scanner is faulty.
    plane_tolerance_mm, plane_tolerance_rad : ``check_plane``'s tolerances.
    save_pixels : keep every frame's pixels in the log's side files (for replay).
    """

    def __init__(
        self,
        client,
        log,
        clock=time.monotonic,
        *,
        frame_timeout_s: float = 0.5,
        max_frame_age_s: float = 1.0,
        max_bad_frames: int = 6,
        plane_tolerance_mm: float = 0.5,
        plane_tolerance_rad: float = 0.01,
        save_pixels: bool = True,
    ):
        self.client, self.log, self.clock = client, log, clock
        self.frame_timeout_s = float(frame_timeout_s)
        self.max_frame_age_s = float(max_frame_age_s)
        self.max_bad_frames = int(max_bad_frames)
        self.tol_mm, self.tol_rad = float(plane_tolerance_mm), float(plane_tolerance_rad)
        self.save_pixels = save_pixels
        self._plane: ScanPlane | None = None
        self._plane_set_s = -float("inf")  # when the slice was last set (session clock)
        self._bad_run = 0
        self._bad_numbers: list = []  # the frame numbers of the run (None: not readable)
        self.frames = 0
        self.rejected = 0

    def start(self) -> None:
        """Open the interactive template, connect the image stream, start it (``scanner``)."""
        template = self.client.open_interactive()
        self.client.connect_images()
        self.log.append("scanner", action="connected", template=template)

    def _ensure_running(self) -> None:
        if not self.client.running:
            self.client.start()
            self.log.append("scanner", action="started")

    def _reject(self, reason: str, message: str, number=None) -> None:
        self._bad_run += 1
        self._bad_numbers.append(number)
        self.rejected += 1
        self.log.append("frame_rejected", sync=False, reason=reason, message=message, number=number)
        if self._bad_run >= self.max_bad_frames:
            known = [str(n) for n in self._bad_numbers if n is not None]
            lost = len(self._bad_numbers) - len(known)
            parts = [f"frames {', '.join(known)}"] if known else []
            parts += [f"{lost} without a readable number"] if lost else []
            which = f"; {' and '.join(parts)}" if parts else ""
            text = (
                f"scanner: {self._bad_run} frames in a row unusable ({reason}{which}): "
                f"{message}. {ADVICE[reason]}"
            )
            raise DeviceFault("scanner", reason, text)

    def acquire(self, plane: ScanPlane):
        if self._plane is None or plane_mismatch(self._plane, plane) != (0.0, 0.0):
            try:
                self.client.set_slice(plane)
            except ScannerError as err:
                raise DeviceFault("scanner", "stalled", f"{err}. {ADVICE['stalled']}") from err
            self._plane = plane
            self._plane_set_s = self.clock()
            self.log.append("slice", **plane_fields(plane))
        deadline = time.monotonic() + self.frame_timeout_s
        while True:
            try:
                self._ensure_running()
                f = self.client.next_frame(max(deadline - time.monotonic(), 1e-3))
            except ImageMessageError as err:  # a corrupted message: discarded, never a frame
                self._reject("unreadable", str(err), err.number)
                self.log.append("frame_missing", sync=False)
                return None
            except ScannerError as err:
                self._reject("stalled", str(err))
                self.log.append("frame_missing", sync=False)
                return None
            except DECODE_ERRORS as err:  # a malformed message the parser did not name
                text = (
                    f"image stream: an unreadable image message ({err.__class__.__name__}: "
                    f"{str(err)[:200]}): discarded"
                )
                self._reject("unreadable", text)
                self.log.append("frame_missing", sync=False)
                return None
            now_mono, now_wall = self.clock(), time.time()
            wall = f.acquired_wall_s if f.acquired_wall_s is not None else now_wall
            acquired = now_mono - (now_wall - wall)  # the scanner's time on the session's clock
            in_flight = acquired < self._plane_set_s and now_mono - acquired <= self.max_frame_age_s
            if not in_flight or time.monotonic() >= deadline:
                break
            # acquired before the slice was set, and not stale (in flight: the old plane, or one
            # the scanner had set only in part): never the loop's, not the scanner's fault
            self.log.append("frame_in_flight", sync=False, number=f.number, acquired_s=acquired)
        if f.plane is None:
            self._reject("wrong_plane", f"frame {f.number} reports no slice geometry", f.number)
            self.log.append("frame_missing", sync=False)
            return None
        fields = dict(
            number=f.number,
            acquired_s=acquired,
            received_s=f.received_s,
            dropped=f.dropped,
            **plane_fields(f.plane),
        )
        if self.save_pixels:
            self.log.save_frame(f.pixels, **fields)
        else:
            self.log.append("frame", **fields)
        self.frames += 1
        try:
            check_plane(f, plane, self.tol_mm, self.tol_rad)
        except ScannerError as err:
            if acquired >= self._plane_set_s:  # one in flight (the timeout came) is no fault
                self._reject("wrong_plane", str(err), f.number)
        else:
            age = now_mono - acquired
            if age > self.max_frame_age_s:
                self._reject(
                    "stale",
                    f"frame {f.number} was acquired {age:.2f} s before it arrived (bound "
                    f"{self.max_frame_age_s} s)",
                    f.number,
                )
            else:
                self._bad_run, self._bad_numbers = 0, []
        return LiveFrame(f.pixels, f.plane, acquired, f.number)


# ---------------------------------------------------------------------------- segmenter, clock


def segment_fields(seg: NeedleSegment | None) -> dict:
    if seg is None:
        return {"found": False}
    return {
        "found": True,
        "tip_px": seg.tip_px,
        "base_px": seg.base_px,
        "confidence": float(seg.confidence),
    }


def segment_from_fields(d: dict) -> NeedleSegment | None:
    if not d.get("found"):
        return None
    return NeedleSegment(
        np.array(d["tip_px"], float), np.array(d["base_px"], float), float(d["confidence"])
    )


class LoggedSegmenter:
    """The segmenter ``segment(frame, hint=...)``; each result a ``segment`` event. A service
    that fails counts as no needle found (the loop goes on with its prediction), logged."""

    def __init__(self, segment, log):
        self.segment, self.log = segment, log

    def __call__(self, frame, hint=None):
        try:
            seg = self.segment(frame, hint=hint)
        except SegmenterError as err:
            self.log.append("segment", sync=False, found=False, error=str(err))
            return None
        self.log.append("segment", sync=False, number=frame.number, **segment_fields(seg))
        return seg


class LoggedClock:
    """``time.monotonic`` with every reading logged (``clock`` events)."""

    def __init__(self, log, clock=time.monotonic):
        self.log, self._clock = log, clock

    def __call__(self) -> float:
        t = float(self._clock())
        self.log.append("clock", sync=False, t_s=t)
        return t


# ---------------------------------------------------------------------------- replay


class Replayer:
    """The loop's four collaborators fed from a log (module docstring).

    Parameters
    ----------
    events : the logged events of the phase to play back, in order.
    folder : the log's folder (frame pixels).
    live : ``(robot, scanner, segmenter, clock)`` to hand over to when the log runs out, or
        None to raise ``ReplayExhausted`` then.
    phase : only commands of this phase are played back.
    """

    def __init__(self, events, folder, live=None, phase: str = "intraop"):
        from pathlib import Path

        self.folder = Path(folder)
        self.live = live
        self.dones = [e for e in events if e["kind"] == "done" and e.get("phase") == phase]
        self.commands = [e for e in events if e["kind"] == "command" and e.get("phase") == phase]
        self.frames = [e for e in events if e["kind"] in ("frame", "frame_missing")]
        self.segments = [e for e in events if e["kind"] == "segment"]
        self.clocks = [e for e in events if e["kind"] == "clock"]
        self.replayed = {"moves": 0, "frames": 0, "segments": 0, "clock": 0}
        self.went_live = False

    def _live(self, index: int, what: str):
        if self.live is None:
            raise ReplayExhausted(f"the log ends before this {what}: nothing more to replay")
        if not self.went_live:
            self.went_live = True
        return self.live[index]

    def move_to(self, steps) -> np.ndarray:
        s = np.asarray(steps, dtype=np.int64).reshape(5)
        i = self.replayed["moves"]
        if i < len(self.dones):
            logged = np.asarray(self.dones[i]["steps"], dtype=np.int64)
            asked = np.asarray(self.commands[i]["steps"], dtype=np.int64)
            if not np.array_equal(asked, s):
                raise SessionError(
                    f"replay diverged at command {i}: the loop asks for {s.tolist()}, the log "
                    f"sent {asked.tolist()}; the log was written by another version of the loop"
                )
            self.replayed["moves"] += 1
            return logged
        return self._live(0, "move").move_to(s)

    def acquire(self, plane):
        i = self.replayed["frames"]
        if i < len(self.frames):
            self.replayed["frames"] += 1
            e = self.frames[i]
            if e["kind"] == "frame_missing":
                return None
            pixels = None
            if "pixels_file" in e:
                with np.load(self.folder / e["pixels_file"]) as z:
                    pixels = z["pixels"]
            return LiveFrame(pixels, plane_from_fields(e), float(e["acquired_s"]), e["number"])
        return self._live(1, "frame").acquire(plane)

    def segment(self, frame, hint=None):
        i = self.replayed["segments"]
        if i < len(self.segments):
            self.replayed["segments"] += 1
            self._remember(frame, hint)
            return segment_from_fields(self.segments[i])
        return self._live(2, "segmentation")(frame, hint=hint)

    def _remember(self, frame, hint) -> None:
        """A live segmenter with memory (``remembers_frames``: the needle finder's per-plane
        history) is shown each replayed frame with its hint, its own answer set aside (the
        logged one is the loop's), so that it goes live in the state it had when the session
        died (a frame logged without its pixels cannot be shown)."""
        if self.live is None or frame is None or getattr(frame, "pixels", None) is None:
            return
        live = self.live[2]
        raw = getattr(live, "segment", live)  # the segmenter inside ``LoggedSegmenter``
        if getattr(raw, "remembers_frames", False):
            raw(frame, hint=hint)

    def clock(self) -> float:
        i = self.replayed["clock"]
        if i < len(self.clocks):
            self.replayed["clock"] += 1
            return float(self.clocks[i]["t_s"])
        return self._live(3, "clock reading")()


def wire_position(event) -> np.ndarray:
    """Library steps (5,) a ``wire`` event's counters say."""
    return steps_from_wire(event["values"])
