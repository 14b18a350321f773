"""Each wired World field changes what the twin produces (issue 18: a test per field)."""

import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.feedback import plane_through_needle
from sunram_lab.feedback.needle import segment_needle
from sunram_lab.robot.kinematics import forward
from sunram_lab.robot.model import SUNRAM7 as M
from sunram_lab.twin.devices import SimClock, SimulatedRobot, SimulatedScanner
from sunram_lab.world.realtime import Needle, RealtimeSettings, render_frame
from sunram_lab.world.robot_error import ErrorDraw, draw_errors, reached_q, true_needle
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import default_scene
from sunram_lab.world.spec import World

SCENE = default_scene()
PCS_FROM_RBF = nominal_pcs_from_rbf()
RBF_FROM_PCS = frames.invert(PCS_FROM_RBF)
HOME = M.steps_from_q(M.home_q)


def _errors(**keys):
    return World.preset("ideal").replace(**keys).draw(np.random.default_rng(0)).robot_errors()


def _path(*j3):
    rows = []
    for v in j3:
        s = HOME.copy()
        s[2] = v
        rows.append(s)
    return np.array(rows, dtype=np.int64)


def test_j3_shortfall_moves_the_open_loop_tip():
    steps = _path(0, 20)
    q = {v: reached_q(steps, _errors(**{"robot.j3_shortfall_steps": v}), ErrorDraw.nominal())
         for v in (4.927, 8.0)}
    assert (q[4.927][-1, 2] - q[8.0][-1, 2]) == pytest.approx((8.0 - 4.927) * M.step_size[2])
    tips = [forward(q[v][-1], M)[0] for v in (4.927, 8.0)]
    assert np.linalg.norm(tips[0] - tips[1]) > 1.0


def test_j3_shortfall_per_move_differs_between_moves():
    steps = _path(0, 20, 0, 20)
    draw = draw_errors(np.random.default_rng(3))
    fixed = reached_q(steps, _errors(**{"robot.j3_shortfall_steps": [2, 6]}), draw)
    per = reached_q(steps, _errors(**{"robot.j3_shortfall_steps": [2, 6],
                                       "robot.j3_shortfall_per_move": True}), draw)
    assert fixed[1, 2] == fixed[3, 2]  # repeatable
    assert per[1, 2] != per[3, 2]  # drawn anew per move
    short = 20 - per[[1, 3], 2] / M.step_size[2]
    assert np.all((short >= 2) & (short <= 6))


def test_j4_sag_and_its_per_move_draw():
    steps = np.array([HOME, HOME + [0, 0, 0, 10, 0], HOME, HOME + [0, 0, 0, 10, 0]], np.int64)
    draw = ErrorDraw.nominal()
    none = reached_q(steps, _errors(), draw)
    sag = reached_q(steps, _errors(**{"robot.j4_sag_steps": 3.0}), draw)
    assert np.allclose(np.abs(sag[:, 3] - none[:, 3]), 3.0 * M.step_size[3])
    per = reached_q(steps, _errors(**{"robot.j4_sag_steps": [1, 5], "robot.j4_sag_per_move": True}), draw)
    d = np.abs(per[:, 3] - none[:, 3]) / M.step_size[3]
    assert len(np.unique(np.round(d[1:], 9))) == 3 and np.all((d >= 1) & (d <= 5))


def test_zero_offset_sd_scales_the_homing_offsets():
    draw = draw_errors(np.random.default_rng(2))
    steps = HOME[None].astype(np.int64)
    a = reached_q(steps, _errors(**{"robot.zero_offset_steps_sd": 0.5}), draw) / M.step_size
    b = reached_q(steps, _errors(**{"robot.zero_offset_steps_sd": 1.0}), draw) / M.step_size
    np.testing.assert_allclose(b - HOME, 2 * (a - HOME))
    np.testing.assert_allclose((a - HOME)[0], 0.5 * np.sqrt(3) * draw.zero_offset_unit)


def test_missed_step_rate_shortens_the_insertion():
    steps = np.array([HOME + [0, 0, 0, 0, k] for k in range(0, 60, 5)], np.int64)
    draw = draw_errors(np.random.default_rng(4))
    tissue = np.ones(len(steps), bool)
    j5 = {r: reached_q(steps, _errors(**{"robot.missed_step_rate": r}), draw, tissue)[-1, 4]
          for r in (0.0, 0.2, 1.0)}
    assert j5[0.0] > j5[0.2] > j5[1.0] == pytest.approx(HOME[4] * M.step_size[4])


Q_IN = M.q_from_steps(HOME + [0, 0, 0, 0, 106])  # tip ~40 mm into the phantom


def test_deflection_size_and_per_insertion_draws():
    straight = forward(Q_IN, M)[0]
    for mm in (2.0, 6.0):
        n = true_needle(Q_IN, SCENE, _errors(**{"robot.deflection_mm_at_50mm": mm}))
        off = np.linalg.norm(n.tip_rbf_mm - straight)
        assert 0.2 * mm < off < mm  # ∝ depth², 50 mm gives mm
    e = _errors(**{"robot.deflection_mm_at_50mm": [1, 6]})
    draw = draw_errors(np.random.default_rng(1))
    t0, t1 = (true_needle(Q_IN, SCENE, e, draw=draw, insertion=k).tip_rbf_mm for k in (0, 1))
    assert np.linalg.norm(t0 - t1) > 0.05
    again = true_needle(Q_IN, SCENE, e, draw=draw, insertion=0).tip_rbf_mm
    np.testing.assert_array_equal(t0, again)


def test_deflection_azimuth_turns_the_bend_about_the_needle():
    tip, d = forward(Q_IN, M)
    e0 = _errors(**{"robot.deflection_mm_at_50mm": 4.0})
    e = _errors(**{"robot.deflection_mm_at_50mm": 4.0, "robot.deflection_azimuth_sd_deg": 60.0})
    draw = draw_errors(np.random.default_rng(1))
    a = true_needle(Q_IN, SCENE, e0).tip_rbf_mm - tip
    offs = [true_needle(Q_IN, SCENE, e, draw=draw, insertion=k).tip_rbf_mm - tip for k in range(4)]
    for b in offs:
        assert np.linalg.norm(b) == pytest.approx(np.linalg.norm(a), rel=1e-6)
    assert max(np.degrees(np.arccos(np.clip(a @ b / (a @ a), -1, 1))) for b in offs) > 10


def test_the_robot_twin_counts_insertions():
    e = _errors(**{"robot.deflection_mm_at_50mm": [1, 6]})
    robot = SimulatedRobot(SCENE, e, draw_errors(np.random.default_rng(1)), SimClock())
    deep, out = HOME + [0, 0, 0, 0, 106], HOME
    robot.move_to(deep)
    first = robot.needle_at(robot.clock()).tip_rbf_mm
    robot.move_to(out)
    robot.move_to(deep)
    second = robot.needle_at(robot.clock()).tip_rbf_mm
    assert np.linalg.norm(first - second) > 0.05  # same pose, another insertion


TIP = np.array([10.0, 100.0, 40.0])
D = np.array([0.0, 1.0, 0.0])
PLANE = plane_through_needle(
    frames.apply(PCS_FROM_RBF, TIP), frames.apply_direction(PCS_FROM_RBF, D)
)


def _frame(world_keys, needle=True, seed=0, plane=PLANE):
    drawn = World.preset("thesis").replace(**world_keys).draw(np.random.default_rng(0))
    s = drawn.realtime_settings(RealtimeSettings())
    return render_frame(SCENE, plane, RBF_FROM_PCS, Needle.straight(TIP, D) if needle else None,
                        np.random.default_rng(seed), s)


def test_snr_sets_the_noise():
    sd = {snr: float(_frame({"imaging.snr": snr}, needle=False).pixels[100:140, 20:60].std())
          for snr in (5.0, 20.0)}
    assert sd[5.0] == pytest.approx(4 * sd[20.0], rel=0.25)


def test_needle_contrast_scales_the_void_and_zero_hides_it():
    r, c = np.round(_frame({}).truth.tip_px).astype(int)
    c -= 10
    empty = _frame({"imaging.snr": 1e9}, needle=False).pixels[r, c]
    full = _frame({"imaging.snr": 1e9}).pixels[r, c]
    half = _frame({"imaging.snr": 1e9, "imaging.needle_contrast": 0.5}).pixels[r, c]
    none = _frame({"imaging.snr": 1e9, "imaging.needle_contrast": 0.0}).pixels[r, c]
    assert half == pytest.approx(0.5 * (empty + full), abs=1e-3)
    assert none == pytest.approx(empty, abs=1e-3) and full < 0.5 * empty


def test_bloom_radius_sets_the_dark_ball():
    f0 = _frame({"imaging.snr": 1e9, "imaging.bloom_radius_mm": 0.0})
    f4 = _frame({"imaging.snr": 1e9, "imaging.bloom_radius_mm": 4.0})
    r, c = np.round(f0.truth.tip_px).astype(int)
    # 2.3 mm across the tip: inside a 4 mm ball, outside the 1.5 mm void
    assert f4.pixels[r + 2, c - 1] < 0.5 * f0.pixels[r + 2, c - 1]


@pytest.mark.parametrize("along", [2.0, -2.0])
def test_a_shifted_bloom_moves_the_segmented_tip_by_that_offset(along):
    keys = {"imaging.snr": 40.0}
    base = segment_needle(_frame(keys).pixels, PLANE.pixel_spacing_mm)
    moved = segment_needle(
        _frame({**keys, "imaging.bloom_offset_along_mm": along}).pixels, PLANE.pixel_spacing_mm
    )
    shift_mm = (moved.tip_px - base.tip_px) * PLANE.pixel_spacing_mm
    # the needle runs along the columns (read): the tip moves along it by the bloom's offset
    assert shift_mm[1] == pytest.approx(along, abs=0.8)
    assert abs(shift_mm[0]) < 0.8


def test_bloom_offset_across_moves_the_ball_off_the_needle():
    f = _frame({"imaging.snr": 1e9, "imaging.bloom_radius_mm": 3.0,
                "imaging.bloom_offset_across_mm": 3.0, "imaging.bloom_offset_along_mm": 4.0})
    g = _frame({"imaging.snr": 1e9, "imaging.bloom_radius_mm": 3.0,
                "imaging.bloom_offset_along_mm": 4.0})
    assert np.abs(f.pixels - g.pixels).max() > 0.3


def _scanner(world_keys, robot=None, drop=None):
    drawn = World.preset("thesis").replace(**world_keys).draw(np.random.default_rng(0))
    clock = SimClock()
    robot = robot or SimulatedRobot(SCENE, drawn.robot_errors(), ErrorDraw.nominal(), clock)
    return SimulatedScanner(
        SCENE, drawn.live_rbf_from_pcs(RBF_FROM_PCS), robot, robot.clock,
        np.random.default_rng(1), drawn.realtime_settings(RealtimeSettings()),
        drawn.drop_rate if drop is None else drop,
        reported_plane_decimals=drawn.reported_plane_decimals,
    ), drawn


def test_drop_rate_loses_that_share_of_frames():
    sc, _ = _scanner({"imaging.drop_rate": 0.5})
    for _ in range(200):
        sc.acquire(PLANE)
    assert 0.35 < sc.dropped / (sc.dropped + sc.delivered) < 0.65
    sc0, _ = _scanner({"imaging.drop_rate": 0.0})
    for _ in range(50):
        sc0.acquire(PLANE)
    assert sc0.dropped == 0


def test_latency_is_drawn_per_frame_in_its_range():
    for lat in (0.5, [0.6, 0.9]):
        sc, _ = _scanner({"imaging.latency_s": lat, "imaging.drop_rate": 0.0})
        lags = []
        for _ in range(20):
            f = sc.acquire(PLANE)
            lags.append(f.delivered_s - f.acquired_s)
        lo, hi = (lat, lat) if np.isscalar(lat) else lat
        assert lo - 1e-9 <= min(lags) and max(lags) <= hi + 0.1  # in order: never earlier


def test_reported_plane_positions_have_that_many_decimals_and_frames_are_acquired_exactly():
    tilted = plane_through_needle(
        frames.apply(PCS_FROM_RBF, TIP + [0.123456, 0.0, 0.0]),
        frames.apply_direction(PCS_FROM_RBF, D),
    )
    sc, _ = _scanner({"imaging.reported_plane_decimals": 2, "imaging.drop_rate": 0.0})
    f = sc.acquire(tilted)
    c = f.plane.centre_pcs_mm
    np.testing.assert_array_equal(c, np.round(c, 2))
    assert not np.array_equal(c, tilted.centre_pcs_mm)
    assert np.abs(c - tilted.centre_pcs_mm).max() <= 0.005 + 1e-12
    exact, _ = _scanner({"imaging.drop_rate": 0.0})
    np.testing.assert_array_equal(exact.acquire(tilted).plane.centre_pcs_mm, tilted.centre_pcs_mm)
    # the pixels are those of the plane really acquired
    assert f.acquired_plane is not None
    np.testing.assert_array_equal(f.acquired_plane.centre_pcs_mm, tilted.centre_pcs_mm)


def test_accessi_twin_reports_the_rounded_plane():
    import json

    from sunram_lab.twin.accessi import AccessiTwin, AccessiTwinSettings
    from sunram_lab.world.realtime import rounded_plane

    twin = AccessiTwin(lambda p: np.zeros(p.shape), AccessiTwinSettings(reported_plane_decimals=1))
    msg = json.loads(twin._message(rounded_plane(PLANE, 1), np.zeros(PLANE.shape), 1))
    pos = msg["response"]["value"]["slice"]["positionPcs"]
    for v in pos.values():
        assert round(v, 1) == v


def test_table_shift_moves_the_live_frames_off_the_calibration():
    sc, drawn = _scanner({"calibration.table_shift_mm": 2.0})
    s = drawn.table_shift_pcs_mm
    assert np.linalg.norm(s) == pytest.approx(2.0)
    p_rbf = TIP
    live = frames.apply(frames.invert(sc.t_true), p_rbf)
    np.testing.assert_allclose(live, frames.apply(PCS_FROM_RBF, p_rbf) + s, atol=1e-9)
    a = _frame({"imaging.snr": 1e9})
    b = render_frame(SCENE, PLANE, drawn.live_rbf_from_pcs(RBF_FROM_PCS), Needle.straight(TIP, D),
                     np.random.default_rng(0), RealtimeSettings(snr=None))
    assert np.abs(a.pixels - b.pixels).max() > 0.3


def test_target_pick_scatters_about_the_lesion():
    w = World.preset("thesis").replace(**{"calibration.target_pick_sd_mm": 1.5})
    offs = np.array([w.draw(np.random.default_rng(k)).picked_target_pcs(np.zeros(3))
                     for k in range(400)])
    assert offs.std(axis=0) == pytest.approx([1.5] * 3, rel=0.15)
    assert not World.preset("thesis").draw(np.random.default_rng(0)).picked_target_pcs(np.ones(3)).any() - 1


def test_the_wire_twins_truth_takes_the_world():
    from sunram_lab.twin.lab import twin_truth

    events = [{"kind": "wire", "direction": "rx", "frame": "DONE", "values": [0, 0, 0, 0, 0]}]
    base = twin_truth(events, 4)
    np.testing.assert_array_equal(twin_truth(events, 4, world=World.preset("thesis")), base)
    sag = World.preset("thesis").replace(**{"robot.j4_sag_steps": 8.0})
    assert np.linalg.norm(twin_truth(events, 4, world=sag) - base) > 0.5
