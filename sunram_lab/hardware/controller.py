"""The pneumatic controller board over a serial line (thesis Fig. 3, II-D.3).

``Controller`` sends integer, *absolute* step set-points (so a repeated frame can never double a
move) in the frames of ``hardware.wire``, one per 100 ms cycle at most (the board's steppers
run at 10 Hz through 7 m tubes). Every set-point is first passed through
``hardware.guard.guard_setpoint``; nothing else writes a MOVE frame.

One set-point, one exchange::

    host  --M(seq, set-point)-->  board     (retried, same seq, on no ACK / a NACK that allows it)
    host  <--A(seq, position)---  board     within ``ack_timeout_s`` (100 ms)
    host  <--D(seq, position)---  board     within ``done_timeout_s(Δ)``: scaled by the move

A move longer than one cycle's steps is split into per-cycle set-points, straight in step
space (``split_move``), each with its own exchange; the first failure ends the move.

Failures end the same way: a ``LinkError`` (``errors.LinkError``, the same class as
``ControllerError``, a ``DeviceError``) whose ``reason`` says what happened ("unplugged",
"no_ack", "nack_storm", "nack", "done_timeout"), with ``last_acknowledged_steps`` (the position the
board last reported in an ACK, DONE or report), after a best-effort STOP frame. From then on
``move_to`` refuses (``synchronised`` is False) until ``resync()`` has reopened the port if
needed, by its stable name, and read the board's position.

Zero convention
---------------
The library counts steps from q = 0 (``RobotModel.q_from_steps``; Table V's step vectors). The
board counts from its homed zero, the home pose Q = (0, 0, 0, 0, −100 mm) of II-D.3. On J5,
−100 mm is −165.51 steps: not on the step lattice. The choice here: **the wire carries the
board's counters, and the homed zero is the lattice point nearest home**,
``HOME_STEPS = (0, 0, 0, 0, −166)``, so ``wire = steps − HOME_STEPS``. The price is a constant
J5 offset: after homing at −100 mm, library step s sits at ``s·Δ5 + 0.293 mm``
(``home_residual_q``), 0.49 of a step, inside the ±0.5-step zero offset homing already leaves
(IV-E). The twin reproduces it (``twin.board``), and a calibration of the needle's zero that
absorbs it is the place to remove it.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import serial

try:
    import termios

    _TERMIOS_ERRORS: tuple = (termios.error,)
except ImportError:  # not POSIX
    _TERMIOS_ERRORS = ()

from ..errors import ControllerError, LinkError
from ..robot.model import SUNRAM7, RobotModel
from . import wire
from .guard import GuardLimits, guard_setpoint, guard_target

__all__ = [
    "ControllerSettings",
    "Controller",
    "LinkError",
    "MoveResult",
    "home_steps",
    "home_residual_q",
    "wire_from_steps",
    "steps_from_wire",
    "split_move",
]


def home_steps(model: RobotModel = SUNRAM7) -> np.ndarray:
    """(5,) int64: the board's homed zero in library steps (the lattice point nearest home)."""
    return model.steps_from_q(model.home_q)


def home_residual_q(model: RobotModel = SUNRAM7) -> np.ndarray:
    """(5,) rad/mm: where the robot really is minus where library steps say, after homing at
    ``model.home_q`` (J5: +0.293 mm for the Sunram 7)."""
    return np.asarray(model.home_q) - home_steps(model) * model.step_size


def wire_from_steps(steps, model: RobotModel = SUNRAM7) -> tuple:
    """The board's counters (5 ints) of library steps (5,)."""
    return tuple(int(v) for v in np.asarray(steps, dtype=np.int64) - home_steps(model))


def steps_from_wire(values, model: RobotModel = SUNRAM7) -> np.ndarray:
    """Library steps (5,) int64 of the board's counters."""
    return np.asarray(values, dtype=np.int64) + home_steps(model)


def split_move(target, start, max_steps_per_cycle) -> list[np.ndarray]:
    """Per-cycle set-points (k, 5) from ``start`` to ``target`` (both int (5,)), straight in step
    space, no joint more than ``max_steps_per_cycle`` per cycle; the last is ``target``."""
    t = np.asarray(target, dtype=np.int64)
    s = np.asarray(start, dtype=np.int64)
    rate = np.broadcast_to(np.asarray(max_steps_per_cycle, dtype=np.int64), (5,))
    n = int(np.max(np.ceil(np.abs(t - s) / rate))) if np.any(t != s) else 0
    out = []
    for k in range(1, n + 1):
        # round each joint towards the start so no cycle exceeds the rate
        frac = (t - s) * k / n
        out.append(s + np.trunc(frac).astype(np.int64))
    if n:
        out[-1] = t.copy()
    return out


@dataclasses.dataclass(frozen=True)
class ControllerSettings:
    """The link's numbers.

    Attributes
    ----------
    baudrate : serial speed (8N1).
    cycle_s : at most one new set-point per cycle (10 Hz, II-D.3).
    stepper_hz : steps per second each stepper makes (10 Hz through 7 m tubes, II-D.3).
    ack_timeout_s : an ACK must arrive this soon after the frame is written.
    done_margin_s, done_factor : DONE must arrive within
        ``done_margin_s + done_factor · max|Δ| / stepper_hz`` after the ACK.
    max_retries : re-sends of one frame (no ACK, or a NACK for a damaged or busy frame).
    read_timeout_s, write_timeout_s : pyserial ``timeout`` / ``write_timeout`` of every call.
    max_steps_per_cycle : the guard's step rate; default ``stepper_hz · cycle_s`` (1 step).
    """

    baudrate: int = 115200
    cycle_s: float = 0.1
    stepper_hz: float = 10.0
    ack_timeout_s: float = 0.1
    done_margin_s: float = 0.3
    done_factor: float = 2.0
    max_retries: int = 3
    read_timeout_s: float = 0.01
    write_timeout_s: float = 0.1
    max_steps_per_cycle: int | None = None

    def __post_init__(self):
        for name in ("cycle_s", "stepper_hz", "ack_timeout_s", "read_timeout_s", "write_timeout_s"):
            if not getattr(self, name) > 0:
                raise ControllerError(f"{name}: expected > 0, got {getattr(self, name)}")
        if self.max_retries < 0:
            raise ControllerError(f"max_retries: expected ≥ 0, got {self.max_retries}")

    @property
    def steps_per_cycle(self) -> int:
        if self.max_steps_per_cycle is not None:
            return int(self.max_steps_per_cycle)
        return max(1, int(np.floor(self.stepper_hz * self.cycle_s + 1e-9)))

    def done_timeout_s(self, max_delta_steps: int) -> float:
        """How long DONE may take for a set-point ``max_delta_steps`` from the position."""
        return self.done_margin_s + self.done_factor * max_delta_steps / self.stepper_hz


_RETRYABLE = ("CHECKSUM", "MALFORMED", "BUSY")
#: What a port can raise when its device goes away: pyserial's own error, the OS's, and
#: termios.error (not an OSError) from ``flush`` / ``reset_input_buffer`` / ``open`` on a
#: vanished tty.
_PORT_ERRORS = (serial.SerialException, OSError, *_TERMIOS_ERRORS)


def _reason_name(code: int) -> str:
    try:
        return wire.NackReason(code).name
    except ValueError:
        return f"code {code}"


@dataclasses.dataclass(frozen=True)
class MoveResult:
    """A finished move: ``acknowledged_steps`` (5,) library steps the board reported at DONE,
    ``seconds`` wall time, ``frames`` set-points sent, ``retries`` re-sends."""

    acknowledged_steps: np.ndarray
    seconds: float
    frames: int
    retries: int


class Controller:
    """The board on ``port`` (a device path, best a stable one such as /dev/serial/by-id/...).

    Parameters
    ----------
    port : serial device path.
    settings : ``ControllerSettings``.
    model : the robot (limits and step sizes for the guard, the zero convention).
    serial_factory : ``serial.Serial`` or a stand-in with the same constructor (tests).

    Use as a context manager; the port opens on ``resync()`` (also called by ``__enter__``),
    which reads the position: no move is sent before the position is known.

    Examples
    --------
    ::

        with Controller("/dev/serial/by-id/usb-sunram") as robot:
            robot.move_to([0, 0, 0, 0, -150])
    """

    def __init__(
        self,
        port: str,
        settings: ControllerSettings = ControllerSettings(),
        model: RobotModel = SUNRAM7,
        serial_factory=serial.Serial,
    ):
        self.port = str(port)
        self.settings = settings
        self.model = model
        self.limits = GuardLimits.from_model(model, settings.steps_per_cycle)
        self._factory = serial_factory
        self._ser = None
        self._reader = wire.FrameReader()
        self._pending: list = []
        self._seq = 0
        self._last_write = -np.inf
        self.synchronised = False
        self.last_acknowledged_steps: np.ndarray | None = None
        self.sent: list[wire.Frame] = []  # every frame written, in order (a record for tests)
        self.write_timeouts = 0  # writes pyserial timed out; the board's reply decided them

    # ------------------------------------------------------------------ port

    def open(self) -> None:
        """Open the port (``timeout``, ``write_timeout``, ``exclusive=True``)."""
        if self._ser is not None:
            return
        try:
            self._ser = self._factory(
                self.port,
                baudrate=self.settings.baudrate,
                timeout=self.settings.read_timeout_s,
                write_timeout=self.settings.write_timeout_s,
                exclusive=True,
            )
        except (*_PORT_ERRORS, ValueError) as err:
            raise LinkError(
                f"cannot open the controller port {self.port}: {err}; check the cable, that no "
                "other program holds the port, and the device name",
                "unplugged",
                self.position_steps,
            ) from err
        self._reader.clear()

    def close(self) -> None:
        """Close the port (the board holds its position)."""
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except _PORT_ERRORS:
                pass

    def __enter__(self) -> Controller:
        self.resync()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ frames

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) % 256
        return self._seq

    def _write(self, frame: wire.Frame, *, answered: bool = False) -> None:
        """Write ``frame``. A write timeout of a frame the board ``answered`` (ACK) is not a
        lost link: pyserial's POSIX ``write`` checks its deadline after ``os.write`` returns,
        so a process descheduled for ``write_timeout_s`` is told "Write timeout" about a frame
        that went out (pyserial issue #281). The board's reply decides such a frame, and
        ``_exchange`` re-sends it when none comes; any other port error is a lost link."""
        if self._ser is None:
            raise self._lost("unplugged", f"the port {self.port} is closed")
        try:
            self._ser.write(wire.encode(frame))
            self._ser.flush()
        except serial.SerialTimeoutException as err:
            if not answered:
                raise self._lost("unplugged", f"write failed: {err}") from err
            self.write_timeouts += 1
        except _PORT_ERRORS as err:
            raise self._lost("unplugged", f"write failed: {err}") from err
        self.sent.append(frame)
        self._last_write = time.monotonic()

    def _read_reply(self, seq: int, kinds, deadline: float) -> wire.Frame | None:
        """The next reply of ``kinds`` echoing ``seq`` before ``deadline``, or None. A NACK
        echoing ``seq`` is returned whatever ``kinds`` says."""
        while True:
            for item in self._pending:
                if isinstance(item, wire.Frame) and item.seq == seq:
                    if item.kind in kinds or item.kind == wire.Kind.NACK:
                        self._pending.remove(item)
                        self._note_position(item)
                        return item
            self._pending.clear()
            if time.monotonic() >= deadline:
                return None
            try:
                data = self._ser.read(max(1, self._ser.in_waiting))
            except _PORT_ERRORS as err:
                raise self._lost("unplugged", f"read failed: {err}") from err
            if data:
                self._pending.extend(self._reader.feed(data))

    def _note_position(self, frame: wire.Frame) -> None:
        if frame.kind in (wire.Kind.ACK, wire.Kind.DONE, wire.Kind.REPORT, wire.Kind.NACK):
            self.last_acknowledged_steps = steps_from_wire(frame.values, self.model)

    def _lost(self, reason: str, detail: str) -> LinkError:
        """Stop (best effort), mark unsynchronised, and the error to raise."""
        self.synchronised = False
        if reason != "unplugged" and self._ser is not None:
            try:
                self._ser.write(wire.encode(wire.Frame(wire.Kind.STOP, self._next_seq())))
                self._ser.flush()
            except _PORT_ERRORS:
                pass
        if reason == "unplugged":
            self.close()
        stopped = "" if reason == "unplugged" else "stop sent, "
        last = self.position_steps
        where = "unknown" if last is None else str(last.tolist())
        return LinkError(
            f"controller link on {self.port}: {detail}; {stopped}last acknowledged position "
            f"{where} (library steps); moves are refused until resync()",
            reason,
            last,
        )

    def _exchange(self, frame: wire.Frame, reply_kinds) -> tuple[wire.Frame, int]:
        """Send ``frame`` until a reply of ``reply_kinds`` arrives: (reply, retries)."""
        s = self.settings
        nacks = []
        timeouts_before = self.write_timeouts
        for attempt in range(s.max_retries + 1):
            self._write(frame, answered=True)
            reply = self._read_reply(frame.seq, reply_kinds, time.monotonic() + s.ack_timeout_s)
            if reply is None:
                continue
            if reply.kind != wire.Kind.NACK:
                return reply, attempt
            reason = _reason_name(reply.code)
            nacks.append(reason)
            if reason not in _RETRYABLE:
                raise self._lost("nack", f"frame {frame.seq} refused: {reason}")
        if nacks and len(nacks) == s.max_retries + 1:
            raise self._lost("nack_storm", f"frame {frame.seq} NACKed {len(nacks)} times ({nacks})")
        raise self._lost(
            "no_ack",
            f"no ACK for frame {frame.seq} within {s.ack_timeout_s * 1000:.0f} ms, "
            f"{s.max_retries + 1} tries"
            + (f" ({n} writes timed out)" if (n := self.write_timeouts - timeouts_before) else ""),
        )

    # ------------------------------------------------------------------ public

    def resync(self) -> np.ndarray:
        """(Re)open the port if needed, read the board's position, allow moves again.

        Returns the position (5,) int64 library steps.
        """
        self.open()
        try:
            self._ser.reset_input_buffer()
        except _PORT_ERRORS as err:
            raise self._lost("unplugged", f"reset failed: {err}") from err
        self._reader.clear()
        self._pending = []
        reply, _ = self._exchange(
            wire.Frame(wire.Kind.QUERY, self._next_seq()), (wire.Kind.REPORT,)
        )
        self.synchronised = True
        return self.last_acknowledged_steps.copy()

    @property
    def position_steps(self) -> np.ndarray | None:
        """The last acknowledged position (5,) library steps (None before ``resync``)."""
        return None if self.last_acknowledged_steps is None else self.last_acknowledged_steps.copy()

    def check(self, target_steps) -> np.ndarray:
        """The guard's verdict on a final set-point from the current position (raises
        ``GuardError``); nothing is sent."""
        if self.last_acknowledged_steps is None:
            raise LinkError("the position is unknown: call resync() first", "unsynchronised")
        return guard_target(target_steps, self.last_acknowledged_steps, self.limits)

    def move_to(self, target_steps) -> MoveResult:
        """Move to the absolute set-point ``target_steps`` (5,) int library steps.

        ``target_steps`` is checked by the guard as given (a float that is not whole steps,
        NaN or inf is refused, never rounded or cast first). Raises ``GuardError`` (nothing
        sent) for a set-point the guard refuses, ``LinkError`` when the link fails (stop sent;
        refuses further moves until ``resync``), and ``LinkError`` (``reason``
        "unsynchronised") when not synchronised.
        """
        if not self.synchronised or self.last_acknowledged_steps is None:
            raise LinkError(
                "the controller is not synchronised (a lost link or a fresh start): call resync() "
                "to read the position before moving",
                "unsynchronised",
                self.position_steps,
            )
        t0 = time.monotonic()
        target = self.check(target_steps)
        previous = self.last_acknowledged_steps.copy()
        frames = retries = 0
        for setpoint in split_move(target, previous, self.limits.max_steps_per_cycle):
            safe = guard_setpoint(setpoint, previous, self.limits)  # the only path to the wire
            retries += self._send_setpoint(safe, previous)
            frames += 1
            previous = self.last_acknowledged_steps.copy()
            if not np.array_equal(previous, safe):
                raise self._lost(
                    "done_timeout",
                    f"DONE reported {previous.tolist()} for set-point {safe.tolist()}",
                )
        return MoveResult(self.position_steps, time.monotonic() - t0, frames, retries)

    def _send_setpoint(self, safe: np.ndarray, previous: np.ndarray) -> int:
        wait = self._last_write + self.settings.cycle_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)  # 10 Hz pacing
        frame = wire.Frame(wire.Kind.MOVE, self._next_seq(), wire_from_steps(safe, self.model))
        reply, retries = self._exchange(frame, (wire.Kind.ACK, wire.Kind.DONE))
        if reply.kind == wire.Kind.DONE:  # the ACK was lost on the line, the DONE was not
            return retries
        delta = int(np.max(np.abs(safe - previous)))
        timeout = self.settings.done_timeout_s(delta)
        done = self._read_reply(frame.seq, (wire.Kind.DONE,), time.monotonic() + timeout)
        if done is None:
            raise self._lost(
                "done_timeout",
                f"set-point {safe.tolist()} acknowledged but not reached within {timeout:.2f} s",
            )
        if done.kind == wire.Kind.NACK:
            raise self._lost("nack", f"set-point {safe.tolist()} refused after its ACK")
        return retries

    def stop(self) -> None:
        """Send STOP (the board holds position); the hardware stop vents the air and does not
        depend on this."""
        if self._ser is not None:
            self._write(wire.Frame(wire.Kind.STOP, self._next_seq()))
