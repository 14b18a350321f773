"""Kinematics against Table V, III-5 and its own inverse (eq. 1-9)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sunram_lab import thesis
from sunram_lab.robot import (
    SUNRAM7,
    SUNRAM7_TABLE_I,
    UnreachableError,
    direction_from_q,
    forward,
    forward_pose,
    inverse,
    inverse_batch,
)

TIP_TOL_MM = 1e-9
DIR_TOL = 1e-12
TABLE_V_TOL_MM = 0.01  # Table V prints positions to two decimals


def _table_v():
    t = thesis.load("table_v")
    steps = t[["s1", "s2", "s3", "s4", "s5"]].to_numpy()
    printed = t[["ee_x_mm", "ee_y_mm", "ee_z_mm"]].to_numpy()
    return t, steps, printed


# Trial 4's grid row prints z = 28.39 mm, but its own printed error is 0.04 mm from the target
# z = 28.33 mm: the row contradicts itself; FK of its steps gives z = 28.29 mm (error 0.04).
INCONSISTENT_ROWS = {(4, "grid")}


def test_home_is_p_ee():
    tip, d = forward(np.zeros(5))
    np.testing.assert_allclose(tip, SUNRAM7.p_ee_mm, atol=TIP_TOL_MM)
    np.testing.assert_allclose(d, [0, 1, 0], atol=DIR_TOL)


def test_table_v_positions_with_fitted_step_sizes():
    t, steps, printed = _table_v()
    tip, _ = forward(SUNRAM7.q_from_steps(steps))
    miss = np.abs(tip - printed).max(axis=1)
    for row, m in zip(t.itertuples(), miss, strict=True):
        if (row.trial, row.method) in INCONSISTENT_ROWS:
            assert 0.09 < m < 0.11, "the known misprint in trial 4 grid's z should show"
            # the row's own printed error is what FK of its steps gives
            target = np.array([row.target_x_mm, row.target_y_mm, row.target_z_mm])
            err = np.linalg.norm(tip[row.Index] - target)
            assert abs(err - row.error_mm) < 0.005
        else:
            assert m < TABLE_V_TOL_MM, f"trial {row.trial} {row.method}: {m:.4f} mm"


def test_table_v_misses_with_table_i_rounded_step_sizes():
    _, steps, printed = _table_v()
    tip, _ = forward(SUNRAM7_TABLE_I.q_from_steps(steps))
    miss = np.abs(tip - printed).max(axis=1)
    assert 0.3 < miss.max() < 0.4  # the 0.35 mm miss of the two-digit step sizes


def test_iii5_example_within_printed_precision():
    r = thesis.results()["value"]
    tip = [r["path_target_x"], r["path_target_y"], r["path_target_z"]]
    d = np.array([r["path_direction_x"], r["path_direction_y"], r["path_direction_z"]])
    published = np.array([r["path_q1"], r["path_q2"], r["path_q3"], r["path_q4"], r["path_d5"]])
    q = inverse(tip, d)
    # J1-J4 agree when truncated to the printed two decimals (the thesis truncates: 0.205 and
    # 0.5295 rad print as 0.20 and 0.52) ...
    np.testing.assert_array_equal(np.trunc(q[:4] * 100) / 100, published[:4])
    # ... and the direction is printed to two decimals: inside its rounding box (±0.005 per
    # component, an 11³ grid) 410 of the 1,331 directions give IK that rounds to the printed
    # J1-J4, and 8 of them also give J5 = -35.64 mm to its printed precision; J5 spreads over
    # 0.58 mm (-35.89 to -35.31 mm) across the box.
    g = np.linspace(-0.005, 0.005, 11)
    box = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3) + d
    qs = inverse(tip, box)
    joints_round = np.all(np.isclose(np.round(qs[:, :4], 2), published[:4]), axis=1)
    rounds = joints_round & (np.abs(qs[:, 4] - published[4]) <= 0.005)
    assert (len(box), joints_round.sum(), rounds.sum()) == (1331, 410, 8)
    assert qs[:, 4].min() == pytest.approx(-35.888, abs=1e-3)
    assert qs[:, 4].max() == pytest.approx(-35.307, abs=1e-3)
    # at the printed direction itself J5 is -35.607 mm: 0.033 mm from the print, a tenth of
    # the spread the direction's rounding allows
    assert abs(q[4] - published[4]) < 0.1 * np.ptp(qs[:, 4])


def test_iii5_printed_joints_read_as_a_discretised_configuration():
    """The other reading of III-5's "ending up with joint configuration": the printed joints are
    the discretised pose. The optimal step vector (any tolerance from 0.5° to 3°) rounds to the
    printed J1-J4 with ordinary rounding, and its J5 is within 0.01 mm of the print."""
    from sunram_lab.robot.discretise import optimal_steps

    r = thesis.results()["value"]
    tip = [r["path_target_x"], r["path_target_y"], r["path_target_z"]]
    d = [r["path_direction_x"], r["path_direction_y"], r["path_direction_z"]]
    published = np.array([r["path_q1"], r["path_q2"], r["path_q3"], r["path_q4"], r["path_d5"]])
    for max_angle_deg in (0.5, 3.0):
        q = optimal_steps(tip, d, max_angle_deg).q
        np.testing.assert_array_equal(np.round(q[:4], 2), published[:4])
        assert abs(q[4] - published[4]) < 0.01


def test_forward_matches_4x4_product_path():
    rng = np.random.default_rng(1)
    q = rng.uniform(SUNRAM7.lower, SUNRAM7.upper, (500, 5))
    tip, d = forward(q)
    g = forward_pose(q)
    np.testing.assert_allclose(g[:, :3, 3], tip, atol=TIP_TOL_MM)
    np.testing.assert_allclose(g[:, :3, 1], d, atol=DIR_TOL)
    np.testing.assert_allclose(direction_from_q(q), d, atol=DIR_TOL)


def test_vectorised_over_leading_axes():
    rng = np.random.default_rng(2)
    q = rng.uniform(SUNRAM7.lower, SUNRAM7.upper, (4, 3, 5))
    tip, d = forward(q)
    assert tip.shape == d.shape == (4, 3, 3)
    np.testing.assert_allclose(forward(q[2, 1])[0], tip[2, 1], atol=1e-12)
    assert inverse(tip, d).shape == (4, 3, 5)


joint = st.tuples(
    *[st.floats(float(lo), float(hi)) for lo, hi in zip(SUNRAM7.lower, SUNRAM7.upper, strict=True)]
)


@given(joint)
def test_forward_of_inverse_is_identity(q):
    tip, d = forward(np.array(q))
    q2 = inverse(tip, d)
    tip2, d2 = forward(q2)
    np.testing.assert_allclose(tip2, tip, atol=TIP_TOL_MM, rtol=0)
    np.testing.assert_allclose(d2, d, atol=DIR_TOL, rtol=0)


@given(joint)
def test_inverse_of_forward_is_identity(q):
    # within the limits the geometric solution is unique: the near 228 mm intersection and
    # the forward 60 mm intersection are the only ones inside the joint ranges
    q = np.array(q)
    q2 = inverse(*forward(q))
    np.testing.assert_allclose(q2, q, atol=1e-9, rtol=0)


def test_batch_mask_instead_of_raising():
    tips = np.array([[33.47, 94.32, 23.93], [13.5, 400.0, 41.0], [13.5, 127.0, 41.0]])
    dirs = np.array([[-0.20, 0.93, -0.32], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    res = inverse_batch(tips, dirs)
    assert res.reachable.tolist() == [True, False, True]
    assert res.reason[1] == 7  # J5 beyond its travel


@pytest.mark.parametrize(
    "tip, direction, match",
    [
        ([13.5, 400.0, 41.0], [0, 1, 0], r"J5 = 273.00 mm outside \[-120, 15\] mm"),
        ([13.5, 127.0, 41.0], [0, 1, -0.3], r"J4 = 61.10° outside \[0, 50\]°"),
        ([0.0, 400.0, 0.0], [0, 1, 0], r"J3 = -43.10° outside \[0, 50\]°"),
        ([13.5, 127.0, 41.0], [1, 1, 0], r"J[12] = .* outside"),
        ([13.5, 127.0, 41.0], [0, 0, 1], r"vertical"),
        ([500.0, -300.0, 41.0], [1, 0.1, 0], r"228 mm circle"),
        ([13.5, 127.0, 300.0], [0, 1, 0], r"60 mm circle"),
        ([13.5, 127.0, 41.0], [0, 1, 1], r"60 mm circle"),
    ],
)
def test_unreachable_names_the_reason(tip, direction, match):
    with pytest.raises(UnreachableError, match=match):
        inverse(tip, direction)


def test_unreachable_error_carries_reason():
    with pytest.raises(UnreachableError) as info:
        inverse([13.5, 400.0, 41.0], [0, 1, 0])
    assert "J5" in info.value.reason


def test_unreachable_advice_names_no_python_call():
    """The message reaches command-line users too (``sunram-lab discretise``)."""
    with pytest.raises(
        UnreachableError,
        match=r"\. Choose another needle direction, or a target inside the robot's workspace\.$",
    ) as info:
        inverse([13.5, 400.0, 41.0], [0, 1, 0])
    assert "inverse_batch" not in str(info.value)


@pytest.mark.parametrize(
    "tip, direction, match",
    [
        ([1.0, 2.0], [0, 1, 0], r"tip: expected shape \(\.\.\., 3\)"),
        ([1.0, 2.0, 3.0], [0, 1], r"direction: expected shape \(\.\.\., 3\)"),
        ([np.nan, 2.0, 3.0], [0, 1, 0], r"tip: contains NaN"),
        ([1.0, 2.0, 3.0], [0, np.inf, 0], r"direction: contains NaN or inf"),
        ([1.0, 2.0, 3.0], [0, 0, 0], r"zero length"),
    ],
)
def test_inverse_rejects_bad_input(tip, direction, match):
    with pytest.raises(ValueError, match=match):
        inverse(tip, direction)


@pytest.mark.parametrize(
    "q, match",
    [
        ([0.0, 0.0, 0.0, 0.0], r"expected shape \(\.\.\., 5\)"),
        ([0.0, 0.0, np.nan, 0.0, 0.0], r"NaN"),
    ],
)
def test_forward_rejects_bad_input(q, match):
    with pytest.raises(ValueError, match=match):
        forward(q)


def test_one_configurations_pose_is_kept_as_computed_and_handed_out_as_a_copy():
    """``forward`` keeps the single configurations it computed (the loop asks for the same
    poses again): the values are those of the batch path, bit for bit, and what a caller
    changes in a returned array is not what the next caller gets."""
    import dataclasses

    from sunram_lab.robot import kinematics

    kinematics._ONE_POSE.clear()
    q = np.array([0.1, -0.2, 0.05, 0.02, -30.0])
    batch_tip, batch_d = forward(q[None])  # a batch of one: computed, not kept
    tip, d = forward(q)
    assert np.array_equal(tip, batch_tip[0]) and np.array_equal(d, batch_d[0])
    assert kinematics._ONE_POSE  # kept
    tip[:] = 0.0
    again, _ = forward(q)
    assert np.array_equal(again, batch_tip[0])
    other = dataclasses.replace(SUNRAM7, p_ee_mm=SUNRAM7.p_ee_mm + 1.0)  # kept per model
    assert not np.array_equal(forward(q, other)[0], again)
