"""The in-process twin and the wire twin are two implementations of ``procedure.ports`` (issue 17),
and for one world and one seed they behave the same (issue 18): one procedure, run both ways.

The procedure: the session's on the twin (the twin's calibration scan, the target picked in it
with the world's scatter, ``procedure.preop.plan``), then ``procedure.intraop.run_loop``

- **on the wire**: ``Session.intraop`` over the session's adapters (``session.devices``) and the
  hardware clients: ``hardware.Controller`` through pyserial on the board's pty, Access-i over
  HTTPS and its image websocket on loopback (``twin.lab.DigitalLab``, wall clock, the world's
  latency and lost frames on the stream);
- **in process**: the lab's own ports (``twin.lab.in_process_devices``: ``SimulatedRobot``,
  ``SimulatedScanner``, ``SimClock``), the same draws from the same seed.

Both draw a frame's noise from what it shows (``frame_noise="state"``: the seed, the robot's
state, the plane), so the wall clock, which decides which frame of the stream the wire loop
gets, does not decide its pixels. What is compared, and how exactly:

- every set-point commanded and every one acknowledged: equal (integers);
- every set-point the board reached (its history) and the in-process robot's ticks: equal;
- every stage's decision: equal; the estimates to 1e-9 mm (measured ≤ 3e-14 mm: the scanner
  twin re-normalises the slice axes it is sent, so the frames' planes differ in the last bits);
- the physical tip at the end: to 1e-9 mm (measured 0.0), and the session's log-based truth
  (``twin.lab.twin_truth``) the same tip.

Not compared: times (wall seconds on the wire, simulated ones in process) and which frames were
lost or arrived late (the wall clock's; only counted).

The world: the ``lab`` preset's ranges (bending in tissue, the lesion pushed and shifted,
tracks, bubbles, the B0-dependent artefact, lost and late frames, a table shift, a scattered
pick), the plane reported exactly (the rounded report is ``tests/feedback/test_outcome.py``'s).
"""

from __future__ import annotations

import numpy as np
import pytest

from sunram_lab.feedback import SliceSettings
from sunram_lab.feedback.policy import LOOP_KALMAN, LoopPolicy
from sunram_lab.procedure import ports
from sunram_lab.procedure.intraop import run_loop
from sunram_lab.session.lab import open_devices
from sunram_lab.session.log import EventLog, read_events
from sunram_lab.session.session import Session, SessionSettings
from sunram_lab.twin.lab import (
    DigitalLab,
    LabSettings,
    in_process_devices,
    twin_calibration_scan,
    twin_lesion_pcs_mm,
    twin_truth,
)
from sunram_lab.twin.process import FAST_FACTOR
from sunram_lab.world.spec import World

pytestmark = pytest.mark.usefixtures("nothing_left_behind")

SEED = 3
MATRIX, FOV_MM = 128, 256.0
WORLD = World.from_json(
    {
        **World.preset("lab").replace(**{"imaging.reported_plane_decimals": None}).to_dict(),
        "name": "lab, plane reported exactly",
    }
)


@pytest.fixture(autouse=True)
def no_proxy(monkeypatch):
    for var in ("HTTPS_PROXY", "https_proxy", "HTTP_PROXY", "http_proxy", "ALL_PROXY", "all_proxy"):
        monkeypatch.delenv(var, raising=False)


class _Recorded:
    """A robot port that keeps what ``move_to`` acknowledged."""

    def __init__(self, robot):
        self.robot, self.acknowledged = robot, []

    def move_to(self, steps):
        ack = self.robot.move_to(steps)
        self.acknowledged.append(np.asarray(ack).tolist())
        return ack


def test_one_procedure_through_the_in_process_and_the_wire_twin_agrees(tmp_path):
    from sunram_lab.procedure import workspace_map

    lab_settings = LabSettings(
        serial_link=tmp_path / "sunram-tty",
        accessi_port=0,
        accessi_ws_port=0,
        igtl_port=0,
        seed=SEED,
        stepper_hz=10.0 * FAST_FACTOR,
        matrix=MATRIX,
        fov_mm=FOV_MM,
        world=WORLD,
        frame_noise="state",
    )
    # the wall clock's own rules (a frame's staleness bound, the adapter's stall bound) are the
    # wire's alone: on a loaded machine they would discard a frame the in-process twin uses;
    # they are drilled elsewhere (tests/session/test_drills.py), here they are set out of reach
    settings = SessionSettings(
        slice=SliceSettings(fov_mm=(FOV_MM, FOV_MM), matrix=(MATRIX, MATRIX)),
        policy=LoopPolicy(max_frame_age_s=60.0),
        frame_timeout_s=10.0,
    )
    scan = twin_calibration_scan(tmp_path / "scan", SEED)
    target = twin_lesion_pcs_mm(SEED, WORLD)

    # -- on the wire
    with DigitalLab(lab_settings) as lab:
        e = lab.endpoints()
        from sunram_lab.session.lab import LabConfig

        config = LabConfig(
            e["serial"],
            e["accessi"],
            e["accessi_ws"],
            e["accessi_certificate"],
            accessi_licence=e["accessi_licence"],
        )
        log = EventLog(tmp_path / "log")
        devices = open_devices(config, log, "fast")
        try:
            session = Session(
                devices.controller,
                devices.scanner,
                devices.segmenter,
                log,
                settings,
                workspace=workspace_map(),
            )
            plan = session.preop(scan, target_pcs_mm=target)
            wire = session.intraop()
            wire_tip = lab.needle().tip_rbf_mm
            board_history = lab.controller.history
            lost_on_the_wire = lab.accessi.frames_lost
        finally:
            devices.close()
            log.close()
    events = read_events(tmp_path / "log")
    sent = [e["steps"] for e in events if e["kind"] == "command" and e["phase"] == "intraop"]
    acked = [e["steps"] for e in events if e["kind"] == "done" and e["phase"] == "intraop"]

    # -- in process: the same lab's ports, the same plan
    twin = in_process_devices(lab_settings)
    for device, name in zip(
        (twin.robot, twin.scanner, twin.segmenter, twin.clock),
        ("Robot", "Scanner", "Segmenter", "Clock"),
        strict=True,
    ):
        assert isinstance(device, getattr(ports, name))
    robot = _Recorded(twin.robot)
    local = run_loop(
        robot,
        twin.scanner,
        twin.segmenter,
        plan.path_steps,
        plan.entry_pose,
        plan.q_target,
        plan.rbf_from_pcs,
        clock=twin.clock,
        policy=settings.policy,
        kalman=LOOP_KALMAN,
        plane_settings=settings.plane_settings(),
    )
    local_tip = twin.robot.needle_at(twin.clock()).tip_rbf_mm

    # the world was at work on both sides: drawn ranges, a shifted table, a scattered pick,
    # frames lost and late
    drawn = twin.physics.drawn
    assert np.linalg.norm(drawn.table_shift_pcs_mm) > 0
    assert np.linalg.norm(drawn.target_pick_offset_pcs_mm) > 0
    assert lost_on_the_wire > 0 and twin.scanner.dropped > 0
    assert local.measured_stages >= 1  # the loop measured (the frames reached it)

    # the same plan, the same set-points commanded and acknowledged, in the same order
    assert sent[: plan.entry_pose + 1] == plan.path_steps[: plan.entry_pose + 1].tolist()
    assert sent == [c.tolist() for c in twin.robot.sent]
    assert acked == robot.acknowledged == sent
    # the same set-points reached, one by one
    np.testing.assert_array_equal(board_history, twin.robot.tick_steps)
    # the same decisions on the same measurements
    assert [s.decision for s in wire.stages] == [s.decision for s in local.stages]
    assert [s.measured for s in wire.stages] == [s.measured for s in local.stages]
    assert wire.reinsertions == local.reinsertions
    np.testing.assert_allclose(
        [s.estimate for s in wire.stages], [s.estimate for s in local.stages], atol=1e-9
    )
    # the same physical tip at the end (and the log's truth, as the CLI reports it)
    assert np.linalg.norm(wire_tip - local_tip) <= 1e-9
    logged = twin_truth(events, SEED, "thesis", WORLD)
    assert np.linalg.norm(logged - wire_tip) <= 1e-9
    err_wire = np.linalg.norm(wire_tip - plan.target_rbf_mm)
    err_local = np.linalg.norm(local_tip - plan.target_rbf_mm)
    assert abs(err_wire - err_local) <= 1e-9


def test_the_session_target_on_the_twin_is_picked_with_the_worlds_scatter():
    picky = World.preset("thesis").replace(**{"calibration.target_pick_sd_mm": 1.0})
    centre = twin_lesion_pcs_mm(SEED)
    picked = twin_lesion_pcs_mm(SEED, picky)
    offset = in_process_devices(LabSettings(seed=SEED, world=picky)).physics.drawn
    np.testing.assert_allclose(picked - centre, offset.target_pick_offset_pcs_mm, atol=1e-12)
    assert np.linalg.norm(picked - centre) > 0
    np.testing.assert_array_equal(twin_lesion_pcs_mm(SEED, World.preset("thesis")), centre)


def test_a_frames_noise_is_keyed_by_what_it_shows_not_by_the_wire():
    """The same plane sent through Access-i (JSON, axes re-normalised by the scanner twin) keys
    the same noise; another robot state or another plane keys other noise."""
    import dataclasses
    import json

    from sunram_lab.feedback.scanplane import plane_through_needle
    from sunram_lab.twin.devices import frame_noise_rng

    d = np.array([0.1, 0.2, 0.97])
    plane = plane_through_needle(np.array([10.0, 120.0, 30.0]), d / np.linalg.norm(d))
    sent = {k: json.loads(json.dumps(getattr(plane, k).tolist())) for k in ("normal", "read")}
    back = dataclasses.replace(
        plane,
        normal=np.array(sent["normal"]) / np.linalg.norm(sent["normal"]),
        read=np.array(sent["read"]) / np.linalg.norm(sent["read"]),
    )

    def draw(state, p):
        return frame_noise_rng(7, state, p).standard_normal(4)

    np.testing.assert_array_equal(draw(5, plane), draw(5, back))
    assert not np.array_equal(draw(5, plane), draw(6, plane))
    moved = dataclasses.replace(plane, centre_pcs_mm=plane.centre_pcs_mm + [0.0, 0.0, 0.01])
    assert not np.array_equal(draw(5, plane), draw(5, moved))
