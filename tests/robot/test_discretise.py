"""Discretisation (II-E, eq. 21-22, Algorithm 2, Table V): the thesis's methods and ours."""

import json

import numpy as np
import pytest

from sunram_lab import thesis
from sunram_lab.cli import main
from sunram_lab.errors import UnreachableError
from sunram_lab.robot import SUNRAM7, forward
from sunram_lab.robot import discretise as dz
from sunram_lab.studies import discretisation as study

TIP_ERROR_TOL_MM = 1e-9
ANGLE_FIT_TOL_DEG = 0.005  # Table V prints angles to two decimals
#: Trials whose printed inputs give the printed rounded steps (see test_rounding_not_reproduced)
ROUNDING_REPRODUCED = (2, 3, 5)


@pytest.fixture(scope="module")
def trials():
    return study.table_v_trials(thesis.load("table_v"))


# ---- rejected input -------------------------------------------------------------------------


def test_rejects_zero_direction():
    with pytest.raises(ValueError, match="zero length"):
        dz.optimal_steps([0, 100, 30], [0, 0, 0])


def test_rejects_bad_tip_shape():
    with pytest.raises(ValueError, match=r"expected shape \(3,\)"):
        dz.round_steps([[0, 100, 30]] * 2, [0, 1, 0])


def test_rejects_bad_tolerance():
    with pytest.raises(ValueError, match="max_angle_deg"):
        dz.optimal_steps([9.9, 109.25, 55.59], [0, 1, 0], -1.0)


def test_unreachable_target_raises():
    with pytest.raises(UnreachableError):
        dz.round_steps([0, 400, 30], [0, 1, 0])


def test_evaluate_rejects_out_of_limits():
    with pytest.raises(ValueError, match="outside the joint limits"):
        dz.evaluate_steps([0, 0, -1, 0, 0], [0, 100, 30], [0, 1, 0])


# ---- Table V: the thesis's methods ----------------------------------------------------------


def test_directions_reconstructed_from_printed_angles(trials):
    assert (trials["angle_fit_deg"] < ANGLE_FIT_TOL_DEG).all()
    for d, p in zip(trials["direction"], trials["direction_printed"], strict=True):
        assert dz.angle_deg(d, p) < 1.0


@pytest.mark.parametrize("trial", ROUNDING_REPRODUCED)
def test_rounding_reproduces_table_v(trials, trial):
    row = trials.loc[trial]
    assert dz.round_steps(row.tip, row.direction).steps.tolist() == row.steps_rounded.tolist()


@pytest.mark.parametrize("trial, ours", [(1, [80, 14, 51, 81, -4]), (4, [44, -33, 29, 59, -46])])
def test_rounding_not_reproduced(trials, trial, ours):
    """Not reproducible from the printed inputs. Trial 1: no direction in the printed
    direction's rounding box rounds to the printed steps; its target z is a reconstruction
    (missing in the thesis text). Trial 4: the angle-fitted direction rounds J3/J4 to (29, 59),
    one above the printed (28, 58); box directions that give (28, 58) miss a printed angle by
    ≥ 0.009°, beyond two-decimal printing (0.005°). Recorded, not hidden by a tolerance."""
    row = trials.loc[trial]
    got = dz.round_steps(row.tip, row.direction).steps.tolist()
    assert got != row.steps_rounded.tolist()
    assert got == ours  # pinned: what the printed inputs do give


@pytest.mark.parametrize("trial", (1, 2, 3, 4, 5))
def test_grid_reproduces_table_v_with_iteration(trials, trial):
    """Offsets −5..+4 about the printed rounded steps, joint 1 outermost, 1-based index."""
    row = trials.loc[trial]
    res = dz.grid_search(row.tip, row.direction, start=row.steps_rounded)
    assert res.steps.tolist() == row.steps_grid.tolist()
    assert res.iteration == row.iteration_grid
    assert res.evaluations == 100_000


@pytest.mark.parametrize("trial", ROUNDING_REPRODUCED)
def test_grid_from_our_rounding_reproduces(trials, trial):
    row = trials.loc[trial]
    res = dz.grid_search(row.tip, row.direction)
    assert res.steps.tolist() == row.steps_grid.tolist()


@pytest.mark.xfail(
    reason="Algorithm 2 as printed (eq. 21-22) wanders differently from the "
    "thesis's code after a few iterations; no reading tried (eq. 22 as printed "
    "or with normalised effects, signed or absolute order) gives Table V's "
    "joint-effect configurations",
    strict=True,
)
@pytest.mark.parametrize("trial", ROUNDING_REPRODUCED)
def test_joint_effect_reproduces_table_v(trials, trial):
    row = trials.loc[trial]
    res = dz.joint_effect_search(row.tip, row.direction, start=row.steps_rounded)
    assert res.steps.tolist() == row.steps_joint_effect.tolist()


def test_joint_effect_follows_algorithm_2(trials):
    row = trials.loc[3]
    res = dz.joint_effect_search(row.tip, row.direction, iterations=50)
    assert len(res.history_mm) == 51
    assert res.history_mm[0] == pytest.approx(dz.round_steps(row.tip, row.direction).tip_error_mm)
    assert res.tip_error_mm == pytest.approx(res.history_mm.min())
    assert res.history_mm[res.iteration] == pytest.approx(res.tip_error_mm)
    # the first move is one step of the joint with the largest |w_i| (eq. 21-22)
    c = dz.round_steps(row.tip, row.direction).steps
    t, _ = forward(SUNRAM7.q_from_steps(np.vstack([c, c + np.eye(5, dtype=int)])))
    te = row.tip - t[0]
    w = (t[1:] - t[0]) @ te / np.linalg.norm(te)
    i = int(np.argmax(np.abs(w)))
    c1 = c.copy()
    c1[i] += int(np.sign(w[i]))
    t1, _ = forward(SUNRAM7.q_from_steps(c1))
    assert res.history_mm[1] == pytest.approx(np.linalg.norm(t1 - row.tip))


def test_joint_effect_beats_rounding(trials):
    for row in trials.itertuples():
        r = dz.round_steps(row.tip, row.direction)
        j = dz.joint_effect_search(row.tip, row.direction, iterations=200)
        assert j.tip_error_mm < r.tip_error_mm
        assert SUNRAM7.within_limits(j.q)


# ---- ours -----------------------------------------------------------------------------------


BOX_TOLERANCES_DEG = (0.5, 1.0, 2.0, 3.0, 5.0, 1.5, 2.5, 4.0)


def _box_cases():
    """Seeded targets, each with an off-centre box of 7 x 5 x 7 x 7 x 5 step vectors."""
    rng = np.random.default_rng(20240501)
    tips, dirs = study.random_targets(len(BOX_TOLERANCES_DEG), rng)
    cases = []
    for t, d, angle in zip(tips, dirs, BOX_TOLERANCES_DEG, strict=True):
        centre = dz.round_steps(t, d).steps
        half = np.array([3, 2, 3, 3, 2])
        lo = centre - half + rng.integers(-2, 3, size=5)
        cases.append((t, d, lo, lo + 2 * half, angle))
    return cases


@pytest.mark.parametrize("case", range(len(BOX_TOLERANCES_DEG)))
def test_optimal_equals_brute_force_on_small_boxes(case):
    tip, d, lo, hi, angle = _box_cases()[case]
    ours = dz.optimal_steps(tip, d, angle, step_lower=lo, step_upper=hi)
    ref = dz.brute_force(tip, d, lo, hi, angle)
    assert ours.tip_error_mm == pytest.approx(ref.tip_error_mm, abs=TIP_ERROR_TOL_MM)
    assert ours.steps.tolist() == ref.steps.tolist()
    assert ours.angle_deg <= angle + 1e-9


def test_pruning_bound_never_exceeds_the_true_error():
    """The bound that prunes (s1, s2) pairs is a true lower bound of every step vector's
    tip error with those J1/J2 steps (the optimality argument rests on it)."""
    rng = np.random.default_rng(11)
    steps = rng.integers(SUNRAM7.step_lower, SUNRAM7.step_upper + 1, size=(20_000, 5))
    tips, _ = forward(SUNRAM7.q_from_steps(steps))
    targets = tips + rng.normal(scale=5.0, size=tips.shape)
    p_x = SUNRAM7.p_ee_mm[0]  # J3/J4 turn about x: the part's tip keeps x = 13.5 mm
    for target, s, tip in zip(targets[:2000], steps[:2000], tips[:2000], strict=True):
        _, bound = dz.yaw_pair_lower_bound_mm(target, s[:1], s[1:2], p_x, p_x)
        assert bound[0] <= np.linalg.norm(target - tip) + 1e-9
    # and it is tight: over the random vectors it reaches 99.99 % of the true error ...
    _, b = dz.yaw_pair_lower_bound_mm(targets[0], steps[:, 0], steps[:, 1], p_x, p_x)
    ratio = b / np.linalg.norm(targets[0] - tips, axis=1)
    assert ratio.max() == pytest.approx(0.99995, abs=1e-5)
    # ... and equals it where the target is off along the J1/J2 frame's x axis (the only
    # direction the J3/J4/J5 part cannot move the tip): a 2 mm miss gives a 2 mm bound
    for s, tip in zip(steps[:50], tips[:50], strict=True):
        yaw = SUNRAM7.step_size[0] * s[0] + SUNRAM7.step_size[1] * s[1]
        target = tip + 2.0 * np.array([np.cos(yaw), np.sin(yaw), 0.0])
        _, bound = dz.yaw_pair_lower_bound_mm(target, s[:1], s[1:2], p_x, p_x)
        assert bound[0] == pytest.approx(2.0, abs=1e-9)


def test_optimal_solves_a_pose_just_past_a_joint_limit():
    """J4 = −0.3° is outside [0, 50]°, but step vectors inside the limits come close: the
    optimum over them is returned (brute force on a box at the limit agrees)."""
    q = np.radians([0.0, 0.0, 20.0, -0.3, 0.0])
    q[4] = -40.0
    tip, d = forward(q)
    ours = dz.optimal_steps(tip, d, 1.0)
    assert SUNRAM7.within_limits(SUNRAM7.q_from_steps(ours.steps))
    lo = ours.steps - np.array([3, 3, 3, 3, 3])
    hi = ours.steps + np.array([3, 3, 3, 3, 3])
    ref = dz.brute_force(tip, d, lo, hi, 1.0)
    assert ours.tip_error_mm <= ref.tip_error_mm + TIP_ERROR_TOL_MM
    assert ours.tip_error_mm < 0.2


def test_optimal_equals_brute_force_on_table_v_boxes(trials):
    """Boxes around the thesis's own results, at the joint effect's printed angle."""
    for row in trials.itertuples():
        lo = np.minimum(row.steps_rounded, row.steps_joint_effect) - 1
        hi = lo + np.array([5, 4, 5, 5, 4])
        angle = float(dz.evaluate_steps(row.steps_joint_effect, row.tip, row.direction).angle_deg)
        ours = dz.optimal_steps(row.tip, row.direction, angle, step_lower=lo, step_upper=hi)
        ref = dz.brute_force(row.tip, row.direction, lo, hi, angle)
        assert ours.steps.tolist() == ref.steps.tolist()


@pytest.mark.parametrize("angle", (0.5, 2.0, 3.0, 8.0))
def test_admissible_pairs_contain_every_step_vector_within_tolerance(trials, angle):
    """The bands are necessary: random step vectors within the tolerance all fall in them."""
    rng = np.random.default_rng(7)
    row = trials.loc[2]
    (s1, s2), (s3, s4) = dz.admissible_pairs(row.direction, angle)
    yaw_set, pitch_set = set(zip(s1, s2, strict=True)), set(zip(s3, s4, strict=True))
    centre = dz.round_steps(row.tip, row.direction).steps
    spread = np.array([60, 40, 20, 20, 5])
    steps = np.clip(
        centre + rng.integers(-spread, spread + 1, size=(200_000, 5)),
        SUNRAM7.step_lower,
        SUNRAM7.step_upper,
    )
    _, u = forward(SUNRAM7.q_from_steps(steps))
    inside = steps[dz.angle_deg(u, row.direction) <= angle]
    assert len(inside) > 100
    assert all((a, b) in yaw_set for a, b in inside[:, :2])
    assert all((a, b) in pitch_set for a, b in inside[:, 2:4])


def test_optimal_full_range_not_worse_than_box_brute_force(trials):
    for row in trials.itertuples():
        best = dz.optimal_steps(row.tip, row.direction, 2.0)
        c = best.steps
        ref = dz.brute_force(row.tip, row.direction, c - 3, c + 3, 2.0)
        assert ref.tip_error_mm >= best.tip_error_mm - TIP_ERROR_TOL_MM
        cert = best.certificate
        assert cert.pruned_lower_bound_mm >= best.tip_error_mm
        assert cert.n_evaluated <= cert.n_candidates


def test_optimal_never_worse_than_thesis_at_its_angle(trials):
    for row in trials.itertuples():
        for method in ("rounded", "grid", "joint_effect"):
            theirs = dz.evaluate_steps(getattr(row, f"steps_{method}"), row.tip, row.direction)
            ours = dz.optimal_steps(row.tip, row.direction, theirs.angle_deg + 1e-9)
            assert ours.tip_error_mm <= theirs.tip_error_mm + TIP_ERROR_TOL_MM


def test_optimal_rejects_a_target_outside_the_workspace():
    # its speed (< 0.2 s per target up to 3°) is measured in benchmarks/bench_discretise.py
    with pytest.raises(UnreachableError, match="J5 = 273.00 mm outside"):
        dz.optimal_steps([13.5, 400.0, 41.0], [0.0, 1.0, 0.0], 2.0)


def test_pareto_front_is_monotone(trials):
    row = trials.loc[4]
    front = dz.pareto_front(row.tip, row.direction, 3.0)
    assert len(front) >= 2
    assert np.all(np.diff(front["angle_deg"]) > 0)
    assert np.all(np.diff(front["tip_error_mm"]) < 0)
    best = dz.optimal_steps(row.tip, row.direction, 3.0)
    assert dz.error_at_angle(front, 3.0) == pytest.approx(best.tip_error_mm)


# ---- command --------------------------------------------------------------------------------


def test_command_json(capsys):
    rc = main(
        [
            "discretise",
            "--tip",
            "9.90",
            "109.25",
            "55.59",
            "--direction",
            "-0.07",
            "1.00",
            "-0.05",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"steps", "q", "tip_error_mm", "angle_deg", "seconds"}
    assert len(out["steps"]) == 5 and all(isinstance(s, int) for s in out["steps"])
    assert out["angle_deg"] <= 2.0


def test_command_text_and_methods(capsys):
    for method in ("rounding", "grid", "joint_effect"):
        rc = main(
            [
                "discretise",
                "--tip",
                "9.90",
                "109.25",
                "55.59",
                "--direction",
                "-0.07",
                "1.00",
                "-0.05",
                "--method",
                method,
                "--iterations",
                "20",
            ]
        )
        assert rc == 0
        assert "tip error" in capsys.readouterr().out


def test_command_rejects_unreachable(capsys):
    rc = main(
        [
            "discretise",
            "--tip",
            "0",
            "400",
            "30",
            "--direction",
            "0",
            "1",
            "0",
            "--method",
            "rounding",
        ]
    )
    assert rc == 2
    assert "unreachable" in capsys.readouterr().err.lower()
