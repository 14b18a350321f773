"""Both families of devices satisfy ``procedure.ports``: the in-process twin's stand-ins and the
session's wire adapters (what the loop and the session call on them, by name and signature)."""

import inspect

import numpy as np
import pytest

from sunram_lab.feedback.needle import classical_segmenter
from sunram_lab.procedure import ports
from sunram_lab.session.devices import (
    AccessiScanner,
    ControllerRobot,
    LoggedClock,
    LoggedSegmenter,
)
from sunram_lab.twin.devices import SimClock, SimulatedRobot, SimulatedScanner
from sunram_lab.world.robot_error import ErrorDraw, RobotErrorModel
from sunram_lab.world.scene import default_scene


class _Log:
    def append(self, *a, **k):
        pass


@pytest.fixture(scope="module")
def twin():
    clock = SimClock()
    robot = SimulatedRobot(default_scene(), RobotErrorModel(), ErrorDraw.nominal(), clock)
    scanner = SimulatedScanner(default_scene(), np.eye(4), robot, clock, np.random.default_rng(0))
    return robot, scanner, classical_segmenter, clock


@pytest.fixture(scope="module")
def wire():
    log = _Log()
    robot = ControllerRobot(controller=object(), log=log)
    scanner = AccessiScanner(object(), log)
    return robot, scanner, LoggedSegmenter(classical_segmenter, log), LoggedClock(log)


# (protocol, method name, the call the loop or the session makes)
CALLS = {
    "Robot": ("move_to", (np.zeros(5, dtype=np.int64),), {}),
    "Scanner": ("acquire", (object(),), {}),
    "Segmenter": ("__call__", (object(),), {"hint": None}),
    "Clock": ("__call__", (), {}),
}


def _check(devices, protocols):
    for device, name in zip(devices, protocols, strict=True):
        proto = getattr(ports, name)
        assert isinstance(device, proto), f"{type(device).__name__} is not a ports.{name}"
        method, args, kwargs = CALLS[name]
        target = device if method == "__call__" else getattr(device, method)
        inspect.signature(target).bind(*args, **kwargs)  # TypeError when the call cannot bind


def test_the_twins_devices_are_the_loops_ports(twin):
    _check(twin, ("Robot", "Scanner", "Segmenter", "Clock"))


def test_the_sessions_adapters_are_the_loops_and_the_sessions_ports(wire):
    _check(wire, ("Robot", "Scanner", "Segmenter", "Clock"))
    robot, scanner, _, _ = wire
    assert isinstance(robot, ports.LinkedRobot) and isinstance(scanner, ports.LinkedScanner)
    inspect.signature(robot.connect).bind()
    inspect.signature(robot.stop).bind()
    inspect.signature(scanner.start).bind()


def test_the_check_fails_on_a_device_without_the_call():
    class NoMove:
        def move(self, steps):
            return steps

    class BadSegmenter:
        def __call__(self, frame):  # no hint: the loop's call would not bind
            return None

    assert not isinstance(NoMove(), ports.Robot)
    assert isinstance(BadSegmenter(), ports.Segmenter)  # isinstance sees only the name ...
    with pytest.raises(TypeError):  # ... the signature check sees the missing ``hint``
        _check([BadSegmenter()], ["Segmenter"])
