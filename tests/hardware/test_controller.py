"""hardware.controller through pyserial on the simulated board's pty (twin.board)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sunram_lab.errors import ControllerError, GuardError
from sunram_lab.hardware import wire
from sunram_lab.hardware.controller import (
    Controller,
    ControllerSettings,
    LinkError,
    home_residual_q,
    home_steps,
    split_move,
    steps_from_wire,
    wire_from_steps,
)
from sunram_lab.robot.model import SUNRAM7
from sunram_lab.twin.board import SimControllerSettings, SimulatedController

FAST = ControllerSettings(cycle_s=0.005, stepper_hz=1000.0, max_steps_per_cycle=5)
SIM = SimControllerSettings(stepper_hz=1000.0)
TARGET = np.array([10, -5, 20, 20, -150])


pytestmark = pytest.mark.usefixtures("nothing_left_behind")


@pytest.fixture
def lab(tmp_path):
    with SimulatedController(tmp_path / "sunram-tty", SIM) as sim:
        with Controller(sim.link_path, FAST) as robot:
            yield sim, robot


def _wait_for(condition, timeout_s=2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return False


def _stopped(sim) -> bool:
    return _wait_for(lambda: sim.frames_received[-1].kind == wire.Kind.STOP)


def _moves(sim):
    return [
        f for f in sim.frames_received if isinstance(f, wire.Frame) and f.kind == wire.Kind.MOVE
    ]


def test_zero_convention():
    assert home_steps(SUNRAM7).tolist() == [0, 0, 0, 0, -166]
    assert home_residual_q(SUNRAM7)[4] == pytest.approx(-100 + 166 * 0.604174, abs=1e-9)
    assert wire_from_steps([0, 0, 0, 0, -166]) == (0, 0, 0, 0, 0)
    assert steps_from_wire((1, 2, 3, 4, 5)).tolist() == [1, 2, 3, 4, -161]


@given(
    st.lists(st.integers(-200, 200), min_size=5, max_size=5),
    st.lists(st.integers(-200, 200), min_size=5, max_size=5),
    st.integers(1, 7),
)
def test_split_move_is_rate_limited_and_ends_on_target(target, start, rate):
    path = split_move(target, start, rate)
    prev = np.array(start)
    for p in path:
        assert np.all(np.abs(p - prev) <= rate)
        prev = p
    assert np.array_equal(prev, target)


def test_a_move_is_acknowledged_and_reached(lab):
    sim, robot = lab
    assert robot.position_steps.tolist() == [0, 0, 0, 0, -166]
    result = robot.move_to(TARGET)
    assert result.acknowledged_steps.tolist() == TARGET.tolist()
    assert sim.position_steps.tolist() == TARGET.tolist()
    assert result.frames == 4 and result.retries == 0  # J3/J4: 20 steps at 5 per cycle
    # a perfect twin robot is where the steps say, plus the home residual on J5
    expected = SUNRAM7.q_from_steps(TARGET) + home_residual_q(SUNRAM7)
    np.testing.assert_allclose(sim.true_q(), expected, atol=1e-12)
    # every frame is a set-point the guard allowed, echoed by ACK and DONE
    sent = [f for f in robot.sent if f.kind == wire.Kind.MOVE]
    assert [f.seq for f in sent] == [f.seq for f in _moves(sim)]


def test_a_setpoint_outside_the_limits_never_reaches_the_wire(lab):
    sim, robot = lab
    before = list(sim.log)
    with pytest.raises(GuardError, match=r"J5 = 30 steps .* outside J5 limits \[-198, 24\]"):
        robot.move_to([0, 0, 0, 0, 30])
    with pytest.raises(GuardError, match="finite"):
        robot.move_to([0, 0, np.nan, 0, -166])
    time.sleep(0.05)
    assert sim.log == before  # the simulator saw no frame


def test_unplugged_mid_move(lab):
    sim, robot = lab
    threading.Timer(0.03, sim.unplug).start()
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="last acknowledged position") as err:
        robot.move_to([0, 0, 0, 0, 20])  # 186 steps: ~38 cycles
    assert err.value.reason == "unplugged"
    last = err.value.last_acknowledged_steps
    assert -166 < last[4] < 20  # part of the way
    assert time.monotonic() - t0 < 5.0
    with pytest.raises(ControllerError, match="resync"):
        robot.move_to(TARGET)
    sim.replug()
    position = robot.resync()
    assert position.tolist() == sim.position_steps.tolist()
    assert robot.move_to(TARGET).acknowledged_steps.tolist() == TARGET.tolist()


def test_nack_storm_ends_after_the_bounded_retries(lab):
    sim, robot = lab
    sim.nack_every(1)
    with pytest.raises(LinkError, match="NACKed 4 times") as err:
        robot.move_to(TARGET)
    assert err.value.reason == "nack_storm"
    moves = _moves(sim)
    assert len(moves) == FAST.max_retries + 1 and len({f.seq for f in moves}) == 1
    assert err.value.last_acknowledged_steps.tolist() == [0, 0, 0, 0, -166]
    assert _stopped(sim)
    with pytest.raises(ControllerError, match="not synchronised"):
        robot.move_to(TARGET)
    sim.nack_every(0)
    robot.resync()
    robot.move_to(TARGET)


def test_a_corrupted_frame_is_nacked_and_retried_once(lab):
    sim, robot = lab
    sim.corrupt_next(1)
    result = robot.move_to([1, 0, 0, 0, -166])
    assert result.retries == 1
    rx = sim.frames_received[-2:]
    assert isinstance(rx[0], wire.BadFrame) and rx[0].reason == wire.NackReason.CHECKSUM
    assert rx[1].kind == wire.Kind.MOVE and rx[1].seq == rx[0].seq  # same frame again
    nacks = [e.frame for e in sim.log if e.direction == "tx" and e.frame.kind == wire.Kind.NACK]
    assert len(nacks) == 1 and nacks[0].code == wire.NackReason.CHECKSUM


def test_a_stalled_done_times_out(lab):
    sim, robot = lab
    sim.stall_done()
    with pytest.raises(LinkError, match="not reached within") as err:
        robot.move_to([0, 0, 0, 0, -165])
    assert err.value.reason == "done_timeout"
    assert _stopped(sim)
    sim.stall_done(False)
    robot.resync()
    robot.move_to([0, 0, 0, 0, -165])


def test_a_silent_board_is_no_ack(lab):
    sim, robot = lab
    sim.go_silent()
    with pytest.raises(LinkError, match="no ACK") as err:
        robot.move_to([0, 0, 0, 0, -165])
    assert err.value.reason == "no_ack"


def test_a_write_timeout_on_a_frame_that_went_out_is_decided_by_the_ack(tmp_path):
    # pyserial's POSIX write checks its deadline after os.write returns (pyserial #281): a
    # process descheduled past write_timeout is told "Write timeout" about a frame the board
    # received. A 1 µs write timeout makes every write such a one, on the real pty.
    hasty = ControllerSettings(
        cycle_s=0.005, stepper_hz=1000.0, max_steps_per_cycle=5, write_timeout_s=1e-6
    )
    with SimulatedController(tmp_path / "tty", SIM) as sim:
        with Controller(sim.link_path, hasty) as robot:
            np.testing.assert_array_equal(robot.move_to(TARGET).acknowledged_steps, TARGET)
            assert robot.write_timeouts > 0
            np.testing.assert_array_equal(sim.position_steps, TARGET)
            sim.go_silent()  # with no reply, the timed-out writes are a lost link, named
            with pytest.raises(LinkError, match=r"no ACK .*writes timed out") as err:
                robot.move_to([0, 0, 0, 0, -165])
            assert err.value.reason == "no_ack"


def test_the_board_refuses_out_of_range_as_a_second_line(lab):
    sim, robot = lab
    # bypass the guard on purpose: a raw frame past J5's limit
    robot._ser.write(wire.encode(wire.Frame(wire.Kind.MOVE, 200, (0, 0, 0, 0, 500))))
    _wait_for(lambda: any(e.frame.kind == wire.Kind.NACK for e in sim.log if e.direction == "tx"))
    nack = [e.frame for e in sim.log if e.direction == "tx"][-1]
    assert nack.kind == wire.Kind.NACK and nack.code == wire.NackReason.OUT_OF_RANGE


def test_the_port_is_exclusive(lab):
    sim, robot = lab
    with pytest.raises(ControllerError, match="other program holds the port"):
        Controller(sim.link_path, FAST).open()


def test_moves_before_resync_are_refused(tmp_path):
    with SimulatedController(tmp_path / "tty", SIM) as sim:
        robot = Controller(sim.link_path, FAST)
        with pytest.raises(ControllerError, match="resync"):
            robot.move_to(TARGET)
        robot.close()


class FakeBoard:
    """A serial stand-in that answers every frame at once (ACK + DONE), recording them."""

    def __init__(self, *args, **kwargs):
        assert kwargs["exclusive"] is True
        assert kwargs["timeout"] > 0 and kwargs["write_timeout"] > 0
        self.counters = (0, 0, 0, 0, 0)
        self.out = bytearray()
        self.written = []

    def write(self, data):
        frame = wire.decode(bytes(data))
        self.written.append(frame)
        if frame.kind == wire.Kind.MOVE:
            self.out += wire.encode(wire.Frame(wire.Kind.ACK, frame.seq, self.counters))
            self.counters = frame.values
            self.out += wire.encode(wire.Frame(wire.Kind.DONE, frame.seq, self.counters))
        elif frame.kind == wire.Kind.QUERY:
            self.out += wire.encode(wire.Frame(wire.Kind.REPORT, frame.seq, self.counters))
        return len(data)

    def read(self, n):
        data, self.out = bytes(self.out[:n]), self.out[n:]
        return data

    @property
    def in_waiting(self):
        return len(self.out)

    def flush(self):
        pass

    def reset_input_buffer(self):
        self.out.clear()

    def close(self):
        pass


@settings(max_examples=60)
@given(
    st.lists(
        st.lists(
            st.one_of(st.integers(-250, 120), st.floats(allow_nan=True, allow_infinity=True)),
            min_size=5,
            max_size=5,
        ),
        min_size=1,
        max_size=4,
    )
)
def test_nothing_outside_the_limits_is_ever_written(targets):
    boards = []

    def factory(*a, **k):
        boards.append(FakeBoard(*a, **k))
        return boards[-1]

    robot = Controller(
        "fake", ControllerSettings(cycle_s=1e-4, max_steps_per_cycle=40), serial_factory=factory
    )
    robot.resync()
    for t in targets:
        try:
            robot.move_to(t)
        except GuardError:
            pass
    lo, hi = SUNRAM7.step_lower, SUNRAM7.step_upper
    prev = home_steps(SUNRAM7)
    for frame in boards[0].written:
        if frame.kind != wire.Kind.MOVE:
            continue
        steps = steps_from_wire(frame.values)
        assert np.all((steps >= lo) & (steps <= hi))
        assert np.all(np.abs(steps - prev) <= 40)
        prev = steps
