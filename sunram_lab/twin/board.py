"""The simulated pneumatic controller board on a pseudo-terminal (the twin's robot).

``SimulatedController`` speaks ``hardware.wire`` on the master side of a ``pty``; the slave is a
real tty, reached through a symlink (``link_path``) as a USB adapter is reached through
/dev/serial/by-id/..., so ``hardware.controller.Controller`` talks to it through pyserial
exactly as to the board. Like the firmware it

- answers a MOVE with an ACK (the position now) after ``ack_delay_s``, steps every joint one
  step towards the set-point every ``1 / stepper_hz`` s (10 Hz, II-D.3), and sends DONE when
  there; a QUERY with a REPORT; a STOP by holding where it is (ACK);
- NACKs a damaged frame (CHECKSUM / MALFORMED), a frame of a kind the host may not send
  (MALFORMED) and a set-point outside its own limits (OUT_OF_RANGE), as a second line of defence
  behind the host's guard; bytes outside a frame are skipped. It never blocks on a host that does
  not read (a reply that does not fit the pty's buffer is dropped) and keeps serving after any
  frame; ``log`` keeps the newest ``max_log_entries`` frames.

Where the robot *really* is follows the twin's error model: the set-points reached so far go
through ``world.robot_error.reached_q`` (zero offsets, J4 sag, J3 shortfall, missed steps) and the
home residual of the zero convention (``hardware.controller.home_residual_q``) is added.

Faults on command, for tests and drills: ``unplug()`` (the master closes: reads on the tty
fail as on a pulled cable; ``replug()`` makes a new pty behind the same symlink), ``go_silent()``
(frames are swallowed), ``nack_every(n)``, ``corrupt_next(k)`` (the next k command frames arrive
with a flipped byte), ``stall_done()`` (ACK, then no DONE). ``log`` keeps every frame received
and sent.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import select
import threading
import time
import tty
from pathlib import Path

import numpy as np

from ..errors import ControllerError
from ..hardware import wire
from ..hardware.controller import home_residual_q, home_steps, steps_from_wire
from ..robot.model import SUNRAM7, RobotModel
from ..world.execution import in_tissue_history, reached_history
from ..world.robot_error import ErrorDraw, RobotErrorModel, insertion_index, reached_q, true_needle
from ..world.scene import Scene

__all__ = ["SimControllerSettings", "LogEntry", "SimulatedController", "board_reached_q"]


def board_reached_q(history, scene, errors, draw, model: RobotModel = SUNRAM7) -> np.ndarray:
    """(5,) rad/mm where the board's robot really is after a history of set-points reached
    (P, 5): the error model over them, each in tissue by the in-process twin's rule
    (``world.execution.in_tissue_history``: the nominal tip's signal in ``scene`` above
    ``TISSUE_SIGNAL``; None: none in tissue), plus the home residual of the zero convention."""
    if scene is None:
        q = reached_q(np.asarray(history, dtype=np.int64), errors, draw, None, model)[-1]
    else:
        q = reached_history(history, scene, errors, draw, model)[-1]
    return q + home_residual_q(model)

_log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class SimControllerSettings:
    """The simulated board's timing.

    Attributes
    ----------
    stepper_hz : steps per second per joint (10 Hz through 7 m tubes, II-D.3).
    ack_delay_s : from a frame's last byte to its ACK.
    max_log_entries : frames kept in ``log`` (the newest; a flooding host cannot grow it).
    """

    stepper_hz: float = 10.0
    ack_delay_s: float = 0.001
    max_log_entries: int = 100_000


@dataclasses.dataclass(frozen=True)
class LogEntry:
    """One frame on the line: ``t_s`` (monotonic), ``direction`` ("rx" from the host, "tx" to
    it), and the ``Frame`` or ``BadFrame``."""

    t_s: float
    direction: str
    frame: object


class SimulatedController:
    """The board on a pty, behind ``link_path`` (a symlink, replaced atomically on replug).

    Parameters
    ----------
    link_path : where the tty appears (a path the caller may write).
    settings : ``SimControllerSettings``.
    model : the robot.
    errors, draw : the twin's ``RobotErrorModel`` and its random parts (default: a perfect
        robot, nominal draw).
    scene : the phantom, to know when the tip is in tissue (missed steps, deflection).
    start_steps : where the robot starts, library steps (default: the homed zero).

    Use as a context manager, or ``start()`` / ``close()``; ``close`` stops the thread, closes
    both ends of the pty and removes the symlink.
    """

    def __init__(
        self,
        link_path,
        settings: SimControllerSettings = SimControllerSettings(),
        model: RobotModel = SUNRAM7,
        errors: RobotErrorModel | None = None,
        draw: ErrorDraw | None = None,
        scene: Scene | None = None,
        start_steps=None,
    ):
        self.link_path = Path(link_path)
        self.settings = settings
        self.model = model
        self.errors = RobotErrorModel() if errors is None else errors
        self.draw = ErrorDraw.nominal() if draw is None else draw
        self.scene = scene
        start = home_steps(model) if start_steps is None else np.asarray(start_steps, np.int64)
        self._counters = np.asarray(start, np.int64) - home_steps(model)  # wire counters
        self._target: np.ndarray | None = None
        self._target_seq = 0
        self._next_step_t = 0.0
        self._history = [steps_from_wire(self._counters, model)]
        self.log: list[LogEntry] = []
        self._lock = threading.RLock()
        self._master = self._slave = None
        self._thread = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        # faults
        self._silent = False
        self._nack_every = 0
        self._nack_reason = wire.NackReason.BUSY
        self._moves_seen = 0
        self._corrupt = 0
        self._stall = False
        self._closed = False
        self._unplug_done: threading.Event | None = None
        self._true_q_cache = None
        self._reader = wire.FrameReader()

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> SimulatedController:
        self._open_pty()
        self._thread = threading.Thread(target=self._run, name="twin-board", daemon=True)
        self._thread.start()
        return self

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        with self._lock:
            self._master, self._slave = master, slave
        tmp = self.link_path.with_name(self.link_path.name + ".new")
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.link_path)

    def _close_pty(self) -> None:
        with self._lock:
            for fd in (self._master, self._slave):
                if fd is not None:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
            self._master = self._slave = None

    def close(self) -> None:
        """Stop the board's thread, close the pty, remove the symlink (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            os.close(fd)
        if self.link_path.is_symlink():
            self.link_path.unlink()

    def __enter__(self) -> SimulatedController:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ faults

    def unplug(self) -> None:
        """Pull the cable: the pty's master closes; reads on the tty fail. Returns when done
        (the board's thread closes it, so no select waits on a closed descriptor)."""
        done = threading.Event()
        self._unplug_done = done
        os.write(self._wake_w, b"x")
        if not done.wait(timeout=5):
            raise ControllerError("simulated controller: unplug did not complete in 5 s")

    def replug(self) -> None:
        """Plug back in: a new pty behind the same symlink (the board kept its counters)."""
        self._reader = wire.FrameReader()
        self._open_pty()
        os.write(self._wake_w, b"x")

    def go_silent(self, silent: bool = True) -> None:
        """Swallow every frame (a dead board behind a live adapter)."""
        self._silent = silent

    def nack_every(self, n: int, reason: wire.NackReason = wire.NackReason.BUSY) -> None:
        """NACK every ``n``-th MOVE frame (1: every one; 0: none)."""
        self._nack_every = int(n)
        self._nack_reason = wire.NackReason(reason)
        self._moves_seen = 0

    def corrupt_next(self, count: int = 1) -> None:
        """The next ``count`` frames from the host arrive with one byte flipped."""
        self._corrupt = int(count)

    def stall_done(self, stall: bool = True) -> None:
        """ACK set-points but never reach them (a stalled stepper, air lost)."""
        self._stall = stall

    # ------------------------------------------------------------------ state

    @property
    def position_steps(self) -> np.ndarray:
        """(5,) library steps the board's counters say."""
        with self._lock:
            return steps_from_wire(self._counters, self.model)

    @property
    def frames_received(self) -> list:
        return [e.frame for e in self.log if e.direction == "rx"]

    def true_q(self) -> np.ndarray:
        """(5,) rad/mm where the robot really is (error model over the set-points reached,
        plus the home residual)."""
        with self._lock:
            history = np.array(self._history, dtype=np.int64)
        cached = self._true_q_cache
        if cached is not None and cached[0] == len(history):
            return cached[1].copy()
        q = board_reached_q(history, self.scene, self.errors, self.draw, self.model)
        self._insertion = 0
        if self.scene is not None:
            in_tissue = in_tissue_history(history, self.scene, self.model)
            self._insertion = int(insertion_index(in_tissue)[-1])
        self._true_q_cache = (len(history), q)
        return q.copy()

    @property
    def history(self) -> np.ndarray:
        """(P, 5) int: every set-point reached, library steps, the start first."""
        with self._lock:
            return np.array(self._history, dtype=np.int64)

    @property
    def state(self) -> int:
        """How many set-points the board has reached (0: none since it started)."""
        with self._lock:
            return len(self._history) - 1

    def true_needle(self, scene: Scene | None = None):
        """The physical needle at ``true_q`` (``world.realtime.Needle``, RBF)."""
        return self.true_state(scene)[1]

    def true_state(self, scene: Scene | None = None):
        """``(state, needle)``: the set-points reached (``state``) and the physical needle
        there, of one snapshot of the history (one caller at a time: the lab's render lock)."""
        scene = self.scene if scene is None else scene
        if scene is None:
            raise ControllerError("true_needle: pass the scene (the controller was built without)")
        q = self.true_q()  # one snapshot of the history: the cache holds its length
        state = self._true_q_cache[0] - 1
        k = getattr(self, "_insertion", 0)  # the insertion the tip is in (per-insertion draws)
        return state, true_needle(q, scene, self.errors, self.model, draw=self.draw, insertion=k)

    # ------------------------------------------------------------------ the board

    def _record(self, direction: str, frame) -> None:
        self.log.append(LogEntry(time.monotonic(), direction, frame))
        cap = self.settings.max_log_entries
        if len(self.log) > cap + cap // 10 + 1:  # trim in batches: amortised O(1)
            del self.log[: len(self.log) - cap]

    def _send(self, frame: wire.Frame) -> None:
        with self._lock:
            fd = self._master
        if fd is None:
            return
        self._record("tx", frame)
        try:
            os.write(fd, wire.encode(frame))
        except OSError:
            pass

    def _reply(self, kind, seq, code=0) -> None:
        with self._lock:
            values = tuple(int(v) for v in self._counters)
        self._send(wire.Frame(kind, seq, values, int(code)))

    def _run(self) -> None:
        interval = 1.0 / self.settings.stepper_hz
        while not self._stop.is_set():
            with self._lock:
                master = self._master
            fds = [self._wake_r] + ([master] if master is not None else [])
            timeout = 0.05
            if self._target is not None and not self._stall:
                timeout = max(0.0, min(timeout, self._next_step_t - time.monotonic()))
            readable, _, _ = select.select(fds, [], [], timeout)
            if self._wake_r in readable:
                os.read(self._wake_r, 64)
            if self._unplug_done is not None:
                self._close_pty()
                with self._lock:
                    self._target = None
                done, self._unplug_done = self._unplug_done, None
                done.set()
                continue
            if master is not None and master in readable:
                try:
                    data = os.read(master, 4096)
                except OSError:
                    data = b""
                if data:
                    self._on_bytes(data)
            self._step(interval)

    def _on_bytes(self, data: bytes) -> None:
        if self._silent:
            return
        if self._corrupt > 0:
            buf = bytearray(data)
            i = buf.find(wire.STX)
            if i >= 0 and len(buf) > i + 10:
                buf[i + 10] ^= 0x5A  # a byte inside J2's set-point: CRC catches it
                self._corrupt -= 1
            data = bytes(buf)
        for item in self._reader.feed(data):
            self._record("rx", item)
            if isinstance(item, wire.BadFrame):
                self._reply(wire.Kind.NACK, item.seq or 0, item.reason)
                continue
            try:
                self._on_frame(item)
            except Exception:  # a bug of the twin: logged with its traceback; the board goes on
                _log.exception("simulated controller: frame %r", item)
                self._reply(wire.Kind.NACK, item.seq, wire.NackReason.MALFORMED)

    def _on_frame(self, frame: wire.Frame) -> None:
        if self.settings.ack_delay_s > 0:
            time.sleep(self.settings.ack_delay_s)
        if frame.kind == wire.Kind.QUERY:
            self._reply(wire.Kind.REPORT, frame.seq)
        elif frame.kind == wire.Kind.STOP:
            with self._lock:
                self._target = None
            self._reply(wire.Kind.ACK, frame.seq)
        elif frame.kind == wire.Kind.MOVE:
            self._moves_seen += 1
            if self._nack_every and self._moves_seen % self._nack_every == 0:
                self._reply(wire.Kind.NACK, frame.seq, self._nack_reason)
                return
            target = np.asarray(frame.values, np.int64)
            lib = steps_from_wire(target, self.model)
            if np.any(lib < self.model.step_lower) or np.any(lib > self.model.step_upper):
                self._reply(wire.Kind.NACK, frame.seq, wire.NackReason.OUT_OF_RANGE)
                return
            self._reply(wire.Kind.ACK, frame.seq)
            with self._lock:
                self._target = target
                self._target_seq = frame.seq
                self._next_step_t = time.monotonic() + 1.0 / self.settings.stepper_hz
            if np.array_equal(target, self._counters):
                self._arrive()
        else:
            self._reply(wire.Kind.NACK, frame.seq, wire.NackReason.MALFORMED)

    def _step(self, interval: float) -> None:
        if self._target is None or self._stall:
            return
        now = time.monotonic()
        if now < self._next_step_t:
            return
        with self._lock:
            self._counters = self._counters + np.sign(self._target - self._counters)
            self._next_step_t = now + interval
            reached = np.array_equal(self._counters, self._target)
        if reached:
            self._arrive()

    def _arrive(self) -> None:
        with self._lock:
            seq = self._target_seq
            self._target = None
            self._history.append(steps_from_wire(self._counters, self.model))
        self._reply(wire.Kind.DONE, seq)
