"""Targets and entry points: check_target, Algorithm 1, eq. 20, the line crossing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sunram_lab.errors import PlanningError
from sunram_lab.planning import (
    MANUAL_VERTICES,
    automatic_entry,
    check_target,
    line_entry,
    manual_entry,
)
from sunram_lab.robot import SUNRAM7, forward, inverse_batch

TIP_TOL_MM = 1e-6
#: Table II's target and direction: FK of its pose 8 (sunram_lab/data/thesis/table_ii.csv).
TABLE_II_Q8 = np.array([*np.radians([-12.37, -12.49, 16.67, 37.34]), -31.58])


@pytest.fixture(scope="module")
def table_ii_target():
    return forward(TABLE_II_Q8)


# ------------------------------------------------------------------ check_target


def test_check_target_inside_and_reachable(breast_mesh, table_ii_target):
    target, direction = table_ii_target
    reach = check_target(target, breast_mesh)
    assert reach.inside and 0 < reach.n_reachable <= 100
    ok = inverse_batch(np.broadcast_to(target, reach.directions.shape), reach.directions)
    assert np.array_equal(ok.reachable, reach.reachable)


@pytest.mark.parametrize(
    ("target", "message"),
    [
        (
            [[0.0, 120.0, 40.0], [10.0, 120.0, 40.0]],
            r"target_rbf_mm: expected one point \(x, y, z\) in RBF mm, shape \(3,\), got an "
            r"array of shape \(2, 3\); plan one target at a time",
        ),
        ([0.0, 120.0], r"target_rbf_mm: expected one point .* got an array of shape \(2,\)"),
        (5.0, r"target_rbf_mm: expected one point .* got an array of shape \(\)"),
        ([0.0, np.nan, 40.0], r"target_rbf_mm: contains NaN or inf"),
        ("lesion", r"target_rbf_mm: expected one point .* got str"),
    ],
)
def test_check_target_refuses_anything_but_one_point(target, message):
    with pytest.raises(PlanningError, match=message):
        check_target(target)


def test_entries_refuse_several_targets(breast_mesh, table_ii_target):
    target, direction = table_ii_target
    two = np.stack([target, target])
    with pytest.raises(PlanningError, match=r"target_rbf_mm: .*shape \(2, 3\)"):
        manual_entry(breast_mesh, two, direction)
    with pytest.raises(PlanningError, match=r"direction: .*shape \(2, 3\)"):
        manual_entry(breast_mesh, target, np.stack([direction, direction]))


def test_check_target_outside_the_breast(breast_mesh):
    with pytest.raises(PlanningError, match=r"outside the breast surface: pick a point inside"):
        check_target([0.0, 30.0, 40.0], breast_mesh)


def test_check_target_behind_the_robot():
    with pytest.raises(PlanningError, match=r"reachable from none .*behind the robot"):
        check_target([0.0, -60.0, 30.0])


# ------------------------------------------------------------------ Algorithm 1


def _algorithm_1_loop(vertices, target, mask):
    """Algorithm 1 as printed: a Python loop over the sorted masked vertices."""
    inside = vertices[mask.contains(vertices)]
    order = np.argsort(np.linalg.norm(inside - target, axis=1), kind="stable")
    for v in inside[order]:
        d = target - v
        if inverse_batch(v, d).reachable and inverse_batch(target, d).reachable:
            return v
    return None


def test_algorithm_1_entry_and_target_within_limits(breast_mesh, ik_map, table_ii_target):
    target, _ = table_ii_target
    e = automatic_entry(breast_mesh, target, ik_map, threshold=0.4)
    assert SUNRAM7.within_limits(e.q_entry) and SUNRAM7.within_limits(e.q_target)
    assert np.allclose(e.q_entry[:4], e.q_target[:4])
    tip_e, dir_e = forward(e.q_entry)
    tip_t, dir_t = forward(e.q_target)
    assert np.linalg.norm(tip_e - e.entry_rbf_mm) < TIP_TOL_MM
    assert np.linalg.norm(tip_t - target) < TIP_TOL_MM
    assert np.allclose(dir_t, e.direction, atol=1e-9)
    assert e.depth_mm == pytest.approx(np.linalg.norm(target - e.entry_rbf_mm), abs=1e-9)
    assert e.tissue_depth_mm == pytest.approx(e.depth_mm, abs=0.05)  # convex phantom
    assert ik_map.mask(0.4).contains(e.entry_rbf_mm[None])[0]
    # the vectorised search picks the vertex the printed loop breaks at
    loop = _algorithm_1_loop(np.asarray(breast_mesh.vertices), target, ik_map.mask(0.4))
    assert np.array_equal(loop, e.entry_rbf_mm)


def test_algorithm_1_no_vertex_in_the_mask(breast_mesh, ik_map, table_ii_target):
    with pytest.raises(PlanningError, match="lower the mask threshold or choose a manual entry"):
        automatic_entry(breast_mesh, table_ii_target[0], ik_map, threshold=1.01)


def test_algorithm_1_no_vertex_reaches(breast_mesh, ik_map, table_ii_target):
    # a mask holding only the chest-wall side of the breast: every needle would point to -y
    far = ik_map.centres_mm[:, 1] > 135.0
    only_far = dataclasses.replace(
        ik_map, indices=ik_map.indices[far], quality=np.ones(far.sum()), counts=ik_map.counts[far]
    )
    with pytest.raises(PlanningError, match="no surface vertex inside the workspace mask reaches"):
        automatic_entry(breast_mesh, table_ii_target[0], only_far, threshold=0.4)


def test_algorithm_1_refuses_a_target_outside(breast_mesh, ik_map):
    with pytest.raises(PlanningError, match="outside the breast surface"):
        automatic_entry(breast_mesh, [0.0, 30.0, 40.0], ik_map)


# ------------------------------------------------------------------ eq. 20 and the line


def test_manual_entry_is_eq_20(breast_mesh, table_ii_target):
    target, direction = table_ii_target
    e = manual_entry(breast_mesh, target, direction)
    assert len(e.vertex_indices) == MANUAL_VERTICES
    v = np.asarray(breast_mesh.vertices)[e.vertex_indices]
    d = e.vertex_distances_mm
    rel = v - target
    perp = np.linalg.norm(rel - np.outer(rel @ direction, direction), axis=1)
    assert np.allclose(perp, d)
    # eq. 20 by hand
    p_e = np.sum((1 / d)[:, None] * v, axis=0) / np.sum(1 / d)
    assert np.allclose(e.weighted_point_rbf_mm, p_e)
    assert e.weights.sum() == pytest.approx(1.0)
    # the entry is p_e projected on the needle line, at most a voxel off
    assert np.linalg.norm(np.cross(e.entry_rbf_mm - target, direction)) < 1e-9
    assert e.off_line_mm < 1.5
    # and agrees with the exact line crossing to a voxel
    exact = line_entry(breast_mesh, target, direction)
    assert abs(e.depth_mm - exact.depth_mm) < 1.5
    # Table II: 37.88 mm from the entry (pose 4) to the target (pose 8); Table II's entry lies
    # on the default scene's breast (ellipsoid level 1.006), so the crossing is within 1 mm
    assert exact.depth_mm == pytest.approx(-31.58 - -69.46, abs=1.0)


def test_manual_entry_unreachable_direction(breast_mesh, table_ii_target):
    target, _ = table_ii_target
    with pytest.raises(PlanningError, match="cannot be reached along direction"):
        manual_entry(breast_mesh, target, [1.0, 0.2, 0.0])  # sideways: J1/J2 out of range


def test_line_entry_misses(breast_mesh):
    with pytest.raises(PlanningError, match="outside the breast surface"):
        line_entry(breast_mesh, [0.0, 30.0, 40.0], [0.0, 1.0, 0.0])
