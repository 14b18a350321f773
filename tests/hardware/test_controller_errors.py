"""hardware.controller's errors are the link's (``LinkError`` = ``ControllerError``, a
``DeviceError`` with a ``reason``), and a set-point reaches the guard as given (issue 20);
through pyserial on the simulated board's pty."""

from __future__ import annotations

import numpy as np
import pytest

from sunram_lab.errors import DeviceError, GuardError, LinkError
from sunram_lab.hardware import wire
from sunram_lab.hardware.controller import Controller, ControllerSettings
from sunram_lab.twin.board import SimControllerSettings, SimulatedController

FAST = ControllerSettings(cycle_s=0.005, stepper_hz=1000.0, max_steps_per_cycle=5)
SIM = SimControllerSettings(stepper_hz=1000.0)

pytestmark = pytest.mark.usefixtures("nothing_left_behind")


def _moves(sim):
    return [
        f for f in sim.frames_received if isinstance(f, wire.Frame) and f.kind == wire.Kind.MOVE
    ]


def test_every_controller_failure_is_a_link_error_with_a_reason(tmp_path):
    with pytest.raises(LinkError, match="cannot open the controller port") as err:
        Controller(str(tmp_path / "no-such-tty"), FAST).open()
    assert err.value.reason == "unplugged" and isinstance(err.value, DeviceError)
    with SimulatedController(tmp_path / "tty", SIM) as sim:
        robot = Controller(sim.link_path, FAST)
        try:
            with pytest.raises(LinkError, match="not synchronised") as err:
                robot.move_to([0, 0, 0, 0, -166])
            assert err.value.reason == "unsynchronised"
            with pytest.raises(LinkError, match="position is unknown") as err:
                robot.check([0, 0, 0, 0, -166])
            assert err.value.reason == "unsynchronised"
        finally:
            robot.close()


@pytest.mark.parametrize(
    "target, match",
    [
        ([0, 0, 0, 0, -165.7], r"J5 = -165.7 is not whole steps"),
        ([0, 0, 0, 0, np.nan], r"J5 = nan is not finite"),
        ([0, 0, 0, 0, 10**400], r"J5 = .* steps is out of range"),
        ([0, 0, 0, 0, 1e300], r"J5 = 1e\+300 steps is out of range"),
    ],
)
def test_a_set_point_reaches_the_guard_as_given_and_nothing_is_sent(tmp_path, target, match):
    with SimulatedController(tmp_path / "tty", SIM) as sim:
        with Controller(sim.link_path, FAST) as robot:
            before = robot.position_steps
            with pytest.raises(GuardError, match=match):
                robot.move_to(target)
            assert _moves(sim) == [] and robot.synchronised
            assert np.array_equal(robot.position_steps, before)
