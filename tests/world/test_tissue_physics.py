"""The tissue and air fields of the World change what the twin produces (issue 18: a test per
field): bending in tissue, the lesion pushed and shifted, tracks after retraction, bubbles, the
artefact's dependence on the angle to B0."""

import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.feedback import plane_through_needle
from sunram_lab.robot.kinematics import forward
from sunram_lab.robot.model import SUNRAM7 as M
from sunram_lab.twin.devices import SimClock, SimulatedRobot, SimulatedScanner
from sunram_lab.world.artefacts import Bubbles, b0_scaled, b0_sine, draw_bubbles
from sunram_lab.world.realtime import Needle, NeedleArtefact, RealtimeSettings, render_frame
from sunram_lab.world.robot_error import ErrorDraw, RobotErrorModel
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import Lesions, default_scene
from sunram_lab.world.spec import World
from sunram_lab.world.tissue import Tissue

SCENE = default_scene()
PCS_FROM_RBF = nominal_pcs_from_rbf()
RBF_FROM_PCS = frames.invert(PCS_FROM_RBF)
HOME = M.steps_from_q(M.home_q)
DEEP = HOME + [0, 0, 0, 0, 106]  # tip ~39 mm into the phantom, along +y at x 13.5, z 41
QUIET = RealtimeSettings(snr=None)


def _robot(tissue, scene=SCENE):
    return SimulatedRobot(scene, RobotErrorModel(), ErrorDraw.nominal(), SimClock(), tissue=tissue)


def _plane_along(tip_rbf, d_rbf, **kw):
    return plane_through_needle(
        frames.apply(PCS_FROM_RBF, tip_rbf), frames.apply_direction(PCS_FROM_RBF, d_rbf), **kw
    )


def _scanner(robot, settings=QUIET):
    return SimulatedScanner(SCENE, RBF_FROM_PCS, robot, robot.clock, np.random.default_rng(0),
                            settings, 0.0)


# ------------------------------------------------------------------ tip_response_in_tissue


@pytest.mark.parametrize("r", [0.3, 0.7])
def test_an_in_tissue_move_moves_the_tip_by_its_share_and_bends_the_shaft(r):
    robot = _robot(Tissue(tip_response=r))
    robot.move_to(DEEP)
    anchor = robot.needle_at(robot.clock()).tip_rbf_mm
    robot.move_to(DEEP + [0, 0, 12, 0, 0])  # J3 in tissue
    q = robot.q_at(robot.clock())
    rigid = forward(q, M)[0]
    bent = robot.needle_at(robot.clock())
    np.testing.assert_allclose(bent.tip_rbf_mm - anchor, r * (rigid - anchor), atol=1e-9)
    assert np.linalg.norm(rigid - anchor) > 1.0
    # the shaft is a curve: its middle in tissue is off the chord from the hub's line
    pts = bent.points_rbf_mm
    assert len(pts) > 10
    d = forward(q, M)[1]
    off = (pts - pts[0]) - ((pts - pts[0]) @ d)[:, None] * d
    assert np.linalg.norm(off[-1]) > 0.5 and np.linalg.norm(off[len(pts) // 2]) < np.linalg.norm(off[-1])
    # rigid (r = 1): the twin's needle, unchanged
    rigid_robot = _robot(Tissue(tip_response=1.0))
    rigid_robot.move_to(DEEP)
    rigid_robot.move_to(DEEP + [0, 0, 12, 0, 0])
    np.testing.assert_array_equal(rigid_robot.needle_at(rigid_robot.clock()).tip_rbf_mm, rigid)


def test_the_frames_render_the_bent_needle():
    robots = {r: _robot(Tissue(tip_response=r)) for r in (1.0, 0.3)}
    for rb in robots.values():
        rb.move_to(DEEP)
        rb.move_to(DEEP + [0, 0, 12, 0, 0])
    n1 = robots[1.0].needle_at(robots[1.0].clock())
    plane = _plane_along(n1.tip_rbf_mm, n1.tip_direction_rbf, fov_mm=(100.0, 100.0))
    px = {r: _scanner(rb).acquire(plane).pixels for r, rb in robots.items()}
    assert np.abs(px[1.0] - px[0.3]).max() > 0.3  # the void is elsewhere: the shaft curves


# ------------------------------------------------------------------ the lesion's motion

LESION_Y = 100.0
LESION_SCENE = SCENE.replace(
    lesions=Lesions([(13.5, LESION_Y, 41.0)], [4.0], [1.25])
)


def test_a_pushed_lesion_moves_along_the_needle_and_recovers_on_retraction():
    t = Tissue(push_mm_per_10mm=1.0)
    rest = LESION_SCENE.lesions.centres_rbf_mm[0]
    d = np.array([0.0, 1.0, 0.0])
    for tip_y, push in ((80.0, 0.0), (90.0, 0.5), (95.0, 1.0), (LESION_Y, 1.5)):
        c = t.lesion_centres(LESION_SCENE, Needle.straight((13.5, tip_y, 41.0), d))[0]
        np.testing.assert_allclose(c - rest, push * d, atol=1e-9)
    # through the twin's robot: found displaced while inserted, back at rest once retracted
    robot = _robot(t, LESION_SCENE)
    steps = HOME.copy()
    steps[4] += int(round((LESION_Y - 5.0 - forward(M.q_from_steps(HOME), M)[0][1]) / M.step_size[4]))
    robot.move_to(steps)
    inserted = robot.clock()
    moved = t.lesions_at(robot, inserted)[0]
    assert moved[1] - rest[1] == pytest.approx(1.0, abs=0.1) and abs(moved[0] - rest[0]) < 1e-9
    robot.move_to(HOME)
    np.testing.assert_allclose(t.lesions_at(robot, robot.clock())[0], rest)
    np.testing.assert_allclose(t.lesions_at(robot, inserted)[0], moved)  # queryable at a time
    # the live frame draws it where it is: the frame through it differs from the rest scene's
    plane = _plane_along(rest, d, fov_mm=(60.0, 60.0))
    scene, _ = t.frame_world(robot, inserted, robot.needle_at(inserted))
    np.testing.assert_allclose(scene.lesions.centres_rbf_mm[0], moved)
    a = render_frame(scene, plane, RBF_FROM_PCS, None, np.random.default_rng(0), QUIET).pixels
    b = render_frame(LESION_SCENE, plane, RBF_FROM_PCS, None, np.random.default_rng(0), QUIET).pixels
    assert np.abs(a - b).max() > 0.2
    # ... and its bright blob is found 1 mm deeper along the needle (the image's read axis)
    cols = np.arange(a.shape[1]) * plane.pixel_spacing_mm[1]
    centroid = [((p > 1.1) * cols).sum() / (p > 1.1).sum() for p in (a, b)]
    assert abs(abs(centroid[0] - centroid[1]) - 1.0) < 0.25


def test_the_lateral_shift_moves_the_lesion_across_the_needle_per_insertion():
    t = Tissue(lateral_shift_mm=2.0, seed=3)
    rest = LESION_SCENE.lesions.centres_rbf_mm[0]
    d = np.array([0.0, 1.0, 0.0])
    needle = Needle.straight((13.5, LESION_Y, 41.0), d)  # level with the lesion: the whole shift
    shifts = [t.lesion_centres(LESION_SCENE, needle, insertion=k)[0] - rest for k in range(3)]
    for s in shifts:
        assert np.linalg.norm(s) == pytest.approx(2.0) and abs(s @ d) < 1e-9
    assert np.linalg.norm(shifts[0] - shifts[1]) > 0.1  # a direction per insertion
    half = t.lesion_centres(LESION_SCENE, Needle.straight((13.5, LESION_Y - 7.5, 41.0), d))[0]
    assert np.linalg.norm(half - rest) == pytest.approx(1.0)
    out = t.lesion_centres(LESION_SCENE, Needle.straight((13.5, 40.0, 41.0), d))[0]  # in air
    np.testing.assert_array_equal(out, rest)


def test_the_procedure_scores_the_tip_against_the_moved_lesion():
    from sunram_lab.studies.closed_loop import ProcedureSettings, run_procedure

    base = run_procedure(11, "open", ProcedureSettings(world="thesis"), keep=True)
    pushed = run_procedure(
        11, "open",
        ProcedureSettings(world=World.preset("thesis").replace(**{"tissue.target_push_mm_per_10mm": 2.0})),
        keep=True,
    )
    assert pushed["final_tip_error_mm"] != pytest.approx(base["final_tip_error_mm"], abs=0.05)
    assert pushed["path_error_mm"] == base["path_error_mm"]  # the robot did the same


# ------------------------------------------------------------------ tracks


def _track_frames(tracks: bool):
    robot = _robot(Tissue(tracks=tracks))
    sc = _scanner(robot)
    n = forward(M.q_from_steps(DEEP), M)
    plane = _plane_along(n[0], n[1], fov_mm=(100.0, 100.0))
    robot.move_to(DEEP)
    during = sc.acquire(plane).pixels
    robot.move_to(HOME)  # retracted out of the phantom
    robot.move_to(HOME + [0, 0, 0, 0, 30])  # still in air, clock on
    after = sc.acquire(plane)
    later = sc.acquire(plane)
    return plane, n, during, after.pixels, later.pixels


def test_a_retracted_insertion_leaves_a_dark_track_in_later_frames():
    plane, n, _, after, later = _track_frames(True)
    _, _, _, clean, _ = _track_frames(False)
    mid = n[0] - 15.0 * n[1]  # on the path, in tissue
    rc = np.round(plane.pixel_from_pcs(frames.apply(PCS_FROM_RBF, mid))[0]).astype(int)
    assert clean[rc[0], rc[1]] > 0.9  # no field: tissue
    assert after[rc[0], rc[1]] < 0.6 and later[rc[0], rc[1]] < 0.6  # dark in every later frame
    # off the path and beyond the deepest tip: untouched
    beyond = n[0] + 8.0 * n[1]
    rb = np.round(plane.pixel_from_pcs(frames.apply(PCS_FROM_RBF, beyond))[0]).astype(int)
    assert after[rb[0], rb[1]] == pytest.approx(clean[rb[0], rb[1]])


def test_no_track_while_the_needle_is_still_in():
    robot = _robot(Tissue(tracks=True))
    robot.move_to(DEEP)
    assert robot.tissue.tracks_at(robot, robot.clock()) == ()
    robot.move_to(HOME)
    (track,) = robot.tissue.tracks_at(robot, robot.clock())
    np.testing.assert_allclose(track[-1], forward(M.q_from_steps(DEEP), M)[0], atol=1e-9)


# ------------------------------------------------------------------ bubbles


def test_bubbles_are_fixed_in_the_phantom_and_dark_in_every_frame_through_them():
    path = (np.array([13.5, 51.4, 41.0]), np.array([13.5, 100.0, 41.0]))
    b = draw_bubbles(np.random.default_rng(5), SCENE, 4, path)
    again = draw_bubbles(np.random.default_rng(5), SCENE, 4, path)
    np.testing.assert_array_equal(b.centres_rbf_mm, again.centres_rbf_mm)  # from the seed
    assert np.all((b.radii_mm >= 0.5) & (b.radii_mm <= 2.0))
    a, e = path
    u = (e - a) / np.linalg.norm(e - a)
    off = b.centres_rbf_mm - a - ((b.centres_rbf_mm - a) @ u)[:, None] * u
    assert np.sum(np.linalg.norm(off, axis=1) <= 0.5) >= 2  # some on the needle's path
    one = Bubbles([b.centres_rbf_mm[0]], [1.5])
    robot = _robot(Tissue(bubbles=one))
    sc = _scanner(robot, RealtimeSettings(snr=10.0))
    plane = _plane_along(one.centres_rbf_mm[0], u, fov_mm=(100.0, 100.0))
    robot.move_to(HOME + [0, 0, 0, 0, 40])
    f1 = sc.acquire(plane).pixels
    robot.move_to(DEEP)
    f2 = sc.acquire(plane).pixels
    rc = np.round(plane.pixel_from_pcs(frames.apply(PCS_FROM_RBF, one.centres_rbf_mm[0]))[0]).astype(int)
    for f in (f1, f2):  # the same dark blob in both frames (noise apart)
        assert f[rc[0] - 1 : rc[0] + 2, rc[1] - 1 : rc[1] + 2].mean() < 0.6  # 3 of 5 mm air
    clean = render_frame(SCENE, plane, RBF_FROM_PCS, None, np.random.default_rng(0), QUIET).pixels
    assert clean[rc[0], rc[1]] > 0.9
    quiet = [render_frame(SCENE, plane, RBF_FROM_PCS, None, np.random.default_rng(k), QUIET,
                          air=robot.tissue.frame_world(robot, 0.0, None)[1]).pixels for k in (1, 2)]
    np.testing.assert_array_equal(quiet[0], quiet[1])


def test_the_world_draws_the_bubbles_from_the_procedure_seed():
    w = World.preset("thesis").replace(**{"imaging.bubbles_per_frame": 3})
    d = w.draw(np.random.default_rng(0))
    path = (np.array([13.5, 51.4, 41.0]), np.array([13.5, 100.0, 41.0]))
    t1, t2, t3 = (d.tissue(SCENE, s, path) for s in (7, 7, 8))
    assert len(t1.bubbles) == 3
    np.testing.assert_array_equal(t1.bubbles.centres_rbf_mm, t2.bubbles.centres_rbf_mm)
    assert not np.array_equal(t1.bubbles.centres_rbf_mm, t3.bubbles.centres_rbf_mm)
    assert World.preset("thesis").draw(np.random.default_rng(0)).tissue(SCENE, 7, path) is None


# ------------------------------------------------------------------ B0


def _void_half_width(theta_deg, b0_dependent):
    """The dark band's half-width (mm) of a needle at ``theta_deg`` to B0 (PCS z)."""
    th = np.radians(theta_deg)
    d_pcs = np.array([np.sin(th), 0.0, np.cos(th)])
    d = frames.apply_direction(RBF_FROM_PCS, d_pcs)
    tip = np.array([0.0, 110.0, 60.0])
    plane = _plane_along(tip, d, fov_mm=(64.0, 64.0), matrix=(256, 256), thickness_mm=1.0)
    art = NeedleArtefact(void_radius_mm=3.0, bloom_radius_mm=0.0, b0_dependent=b0_dependent)
    f = render_frame(SCENE, plane, RBF_FROM_PCS, Needle.straight(tip, d), np.random.default_rng(0),
                     RealtimeSettings(snr=None, psf_sigma_px=0.0, artefact=art))
    empty = render_frame(SCENE, plane, RBF_FROM_PCS, None, np.random.default_rng(0),
                         RealtimeSettings(snr=None, psf_sigma_px=0.0)).pixels
    rows, cols = np.indices(plane.shape)
    pts = frames.apply(RBF_FROM_PCS, plane.pcs_from_pixel(np.stack([rows, cols], -1).reshape(-1, 2)))
    rel = pts - tip
    along = rel @ d
    dist = np.linalg.norm(rel - along[:, None] * d, axis=1)
    dark = (f.pixels.reshape(-1) < 0.5 * empty.reshape(-1)) & (along < -10) & (along > -20)
    return float(dist[dark].max())


@pytest.mark.parametrize("theta", [90.0, 50.0, 30.0])
def test_the_void_width_follows_the_sine_of_the_angle_to_b0(theta):
    assert _void_half_width(theta, True) == pytest.approx(3.0 * np.sin(np.radians(theta)), abs=0.3)
    assert _void_half_width(theta, False) == pytest.approx(3.0, abs=0.3)


def test_b0_scaling_of_the_bloom_and_the_needle_floor():
    along_b0 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 10.0]])
    across = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    art = NeedleArtefact(void_radius_mm=1.5, bloom_radius_mm=3.0, b0_dependent=True)
    assert b0_sine(across) == pytest.approx(1.0) and b0_sine(along_b0) == pytest.approx(0.0)
    a = b0_scaled(art, across)
    assert (a.void_radius_mm, a.bloom_radius_mm) == pytest.approx((1.5, 3.0))
    b = b0_scaled(art, along_b0)
    assert (b.void_radius_mm, b.bloom_radius_mm) == pytest.approx((1.05, 0.0))  # the needle stays
    d = World.preset("thesis").replace(**{"imaging.artefact_width_b0_dependent": True})
    assert d.draw(np.random.default_rng(0)).realtime_settings().artefact.b0_dependent


# ------------------------------------------------------------------ presets


@pytest.mark.parametrize("name", ["lab", "harsh"])
def test_lab_and_harsh_set_every_tissue_and_air_field_and_are_modelled(name):
    w = World.preset(name).require_modelled()
    thesis = World.preset("thesis")
    for key in ("tissue.tip_response_in_tissue", "tissue.target_push_mm_per_10mm",
                "tissue.target_lateral_shift_mm", "tissue.track_after_retraction",
                "imaging.bubbles_per_frame", "imaging.artefact_width_b0_dependent"):
        assert w._get(key) != thesis._get(key), key
    d = w.draw(np.random.default_rng(2))
    t = d.tissue(SCENE, 2, (np.array([13.5, 51.4, 41.0]), np.array([13.5, 100.0, 41.0])))
    assert t is not None and t.tracks and t.tip_response < 1 and t.moves_lesions


# ------------------------------------------------------------------ the wire twin


def test_the_wire_twin_takes_the_bending_and_its_board_history():
    from sunram_lab.hardware.controller import home_steps, wire_from_steps
    from sunram_lab.twin.lab import twin_truth

    def done(steps):
        return {"kind": "wire", "direction": "rx", "frame": "DONE",
                "values": list(wire_from_steps(np.asarray(steps), M))}

    home = home_steps(M)
    deep = home + [0, 0, 0, 0, 106]
    events = [done(deep), done(deep + [0, 0, 12, 0, 0])]
    ideal = World.preset("ideal")
    rigid = twin_truth(events, 4, preset="ideal", world=ideal)
    bent = twin_truth(events, 4, preset="ideal",
                      world=ideal.replace(**{"tissue.tip_response_in_tissue": 0.5}))
    anchor = twin_truth(events[:1], 4, preset="ideal", world=ideal)
    np.testing.assert_allclose(bent - anchor, 0.5 * (rigid - anchor), atol=1e-6)
    # the frame world of the board: the lesion moved by the needle, the track after retraction
    t = Tissue(push_mm_per_10mm=1.0, tracks=True)
    history = np.array([home, deep, home], dtype=np.int64)
    e, dr = RobotErrorModel(), ErrorDraw.nominal()
    needle, scene, air = t.on_board(history[:2], e, dr, LESION_SCENE)
    assert np.linalg.norm(scene.lesions.centres_rbf_mm[0] - LESION_SCENE.lesions.centres_rbf_mm[0]) > 0.5
    assert air is None
    _, scene, air = t.on_board(history, e, dr, LESION_SCENE)
    np.testing.assert_allclose(scene.lesions.centres_rbf_mm, LESION_SCENE.lesions.centres_rbf_mm)
    assert len(air.tracks) == 1


@pytest.mark.parametrize("normal", [[0.0, 0.0, 1.0], [0.3, -0.2, 0.93], [1.0, 0.0, 0.0]])
def test_the_cylinders_chords_are_the_slab_sampled_densely(normal):
    """``cylinders_fraction`` (the tracks' and the needle void's kernel, every pixel-segment
    pair at once): the share of the slab along the normal through each point inside any
    segment's cylinder, against 4001 samples of the slab, for a bent polyline crossing the slab
    (one segment of zero length among them); a segment along the normal through the slab is a
    disc; the grid path equals the whole block's."""
    from sunram_lab.world.artefacts import cylinders_fraction, segments_near

    n = np.asarray(normal) / np.linalg.norm(normal)
    e1 = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    frame = np.stack([e1, e2, n])
    poly = np.array([[-9.0, -1.0, -3.0], [-3.0, 0.5, -0.5], [2.0, 0.2, 1.0], [2.0, 0.2, 1.0],
                     [6.0, -1.5, 1.8]]) @ frame  # fmt: skip
    radius, half, sp = 1.05, 1.5, 0.5
    rows, cols = np.mgrid[0:36, 0:44]
    origin = -10.0 * e1 - 9.0 * e2
    pts = origin + (rows[..., None] * sp) * e2 + (cols[..., None] * sp) * e1
    got = cylinders_fraction(pts.reshape(-1, 3), n, poly, radius, half)
    # the dense reference, the model's: a segment is the cylinder about its line for the
    # points whose own (mid-slab) point lies beside it, not beyond its ends; the largest share
    u = np.linspace(-half, half, 4001)
    want = np.zeros(pts.size // 3)
    for a, b in zip(poly[:-1], poly[1:], strict=True):
        ab = b - a
        if ab @ ab < 1e-18:
            continue
        beside = (pts.reshape(-1, 3) - a) @ ab / (ab @ ab)
        q = pts.reshape(-1, 3)[None] + u[:, None, None] * n - a
        t = q @ ab / (ab @ ab)
        dist2 = np.einsum("kij,kij->ki", q - t[..., None] * ab, q - t[..., None] * ab)
        share = (dist2 <= radius**2).mean(axis=0)
        want = np.maximum(want, np.where((beside >= 0) & (beside <= 1), share, 0.0))
    np.testing.assert_allclose(got, want, atol=2e-3)
    assert 50 < np.count_nonzero(got) < got.size
    disc_axis = np.array([[5.0, 5.0, -2.5], [5.0, 5.0, 2.5]]) @ frame  # along the normal
    disc = cylinders_fraction(pts.reshape(-1, 3), n, disc_axis, radius, half)
    in_disc = np.linalg.norm((pts.reshape(-1, 3) - disc_axis[0]) @ frame[:2].T, axis=1) <= radius
    assert np.array_equal(disc, in_disc.astype(float)) and in_disc.sum() > 5
    # the grid path (pixels near each segment only) gives the same values as the whole block
    rc = np.stack([(poly - origin) @ e2 / sp, (poly - origin) @ e1 / sp], axis=1)
    grid = (rows.shape, rc, poly @ n, np.array([sp, sp]))
    np.testing.assert_array_equal(cylinders_fraction(pts.reshape(-1, 3), n, poly, radius, half,
                                                     grid=grid), got)  # fmt: skip
    assert segments_near(*grid, radius + half)[1]


@pytest.mark.parametrize("normal", [(0.0, 0.0, 1.0), (0.3, -0.5, 0.8)])
def test_the_spheres_chords_are_the_slab_sampled_densely(normal):
    """``sphere_fraction`` (a bubble's kernel and the needle's bloom's): the share of the slab
    along the normal through each point inside the ball, against 4001 samples of the slab, for
    a ball cutting the slab's face and one inside it; zero beyond the ball's reach."""
    from sunram_lab.world.artefacts import sphere_fraction

    n = np.asarray(normal) / np.linalg.norm(normal)
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    half, sp = 1.5, 0.25
    rows, cols = np.mgrid[0:40, 0:48]
    pts = (-5.0 * e1 - 5.0 * e2 + (rows[..., None] * sp) * e2 + (cols[..., None] * sp) * e1)
    pts = pts.reshape(-1, 3)
    u = np.linspace(-half, half, 4001)
    for centre, radius in (([0.5, 0.2, 1.2], 2.0), ([1.0, -0.5, -0.3], 1.0)):
        c = np.asarray(centre) @ np.stack([e1, e2, n])
        got = sphere_fraction(pts, n, c, radius, half)
        q = pts[None] + u[:, None, None] * n - c
        want = (np.einsum("kij,kij->ki", q, q) <= radius**2).mean(axis=0)
        np.testing.assert_allclose(got, want, atol=2e-3)
        assert 20 < np.count_nonzero(got) < got.size
        far = np.linalg.norm((pts - c) - np.outer((pts - c) @ n, n), axis=1) > radius + 1e-6
        assert np.all(got[far] == 0.0)
