"""The test suite's transform comparison (``conftest.transform_error``) on known cases."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sunram_lab import frames


def test_a_rotation_about_a_point_is_seen_in_mm_and_degrees(transform_error, box_corners_mm):
    corners = box_corners_mm([-50, -50, -50], [50, 50, 50])
    a = frames.make_transform(None, [10.0, 20.0, 30.0])
    turn = frames.make_transform(Rotation.from_rotvec([0, 0, np.radians(3.0)]).as_matrix())
    max_mm, angle_deg = transform_error(a, a @ turn, corners)
    assert angle_deg == pytest.approx(3.0, abs=1e-9)
    # corners 50·√2 mm from the z axis move by 2 r sin(θ/2)
    assert max_mm == pytest.approx(2 * 50 * np.sqrt(2) * np.sin(np.radians(1.5)), rel=1e-9)


def test_scale_is_seen_in_mm_not_in_degrees(transform_error, box_corners_mm):
    corners = box_corners_mm([0, 0, 0], [100, 100, 100])
    max_mm, angle_deg = transform_error(np.eye(4), frames.make_transform(1.01 * np.eye(3)), corners)
    assert angle_deg == pytest.approx(0.0, abs=1e-6)
    assert max_mm == pytest.approx(np.sqrt(3) * 100 * 0.01, rel=1e-9)
