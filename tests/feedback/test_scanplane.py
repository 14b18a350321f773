"""Scan plane from a pose (eq. 23): the needle in-plane, round trips, the two encodings."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sunram_lab import frames
from sunram_lab.errors import FeedbackError
from sunram_lab.feedback import ScanPlane, plane_through_needle, scan_plane
from sunram_lab.imaging import Plane
from sunram_lab.robot import SUNRAM7, forward

unit = st.floats(0.0, 1.0)


def _rotation(u1, u2, u3):
    """A rotation matrix from three uniforms (Shoemake's quaternion)."""
    a, b = np.sqrt(1 - u1), np.sqrt(u1)
    w, x, y, z = (
        a * np.sin(2 * np.pi * u2),
        a * np.cos(2 * np.pi * u2),
        b * np.sin(2 * np.pi * u3),
        b * np.cos(2 * np.pi * u3),
    )
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@st.composite
def pose_and_calibration(draw):
    frac = np.array([draw(unit) for _ in range(5)])
    q = SUNRAM7.lower + frac * (SUNRAM7.upper - SUNRAM7.lower)
    rot = _rotation(draw(unit), draw(unit), draw(unit))
    shift = np.array([draw(st.floats(-300, 300)) for _ in range(3)])
    return q, frames.make_transform(rot, shift)


@settings(max_examples=150)
@given(
    pose_and_calibration(), st.floats(5.0, 80.0), st.sampled_from(["sagittal", "coronal", "axial"])
)
def test_tip_and_base_project_into_the_plane(case, base_back_mm, prefer):
    q, rbf_from_pcs = case
    plane = scan_plane(q, rbf_from_pcs, prefer=prefer)
    tip, d = forward(q)
    base = tip - base_back_mm * d
    rc, offset = plane.pixel_from_rbf(np.stack([tip, base]), rbf_from_pcs)
    assert np.all(np.abs(offset) < 0.1)
    # the tip is the slice-group centre; the base lies along −read (towards column 0)
    np.testing.assert_allclose(rc[0], (np.array(plane.shape) - 1) / 2, atol=1e-6)
    assert rc[1, 1] < rc[0, 1]
    back = plane.rbf_from_pixel(rc, rbf_from_pcs)
    np.testing.assert_allclose(back, np.stack([tip, base]), atol=0.1)


@settings(max_examples=100)
@given(pose_and_calibration(), st.floats(-20, 280), st.floats(-20, 280))
def test_ics_pcs_rbf_round_trip(case, row, col):
    q, rbf_from_pcs = case
    plane = scan_plane(q, rbf_from_pcs)
    rc = np.array([row, col])
    ics = plane.ics_mm_from_pixel(rc)
    pcs = frames.apply(plane.pcs_from_ics, ics)
    rbf = frames.apply(rbf_from_pcs, pcs)
    pcs_back = frames.apply(frames.invert(rbf_from_pcs), rbf)
    rc_back, off = plane.pixel_from_pcs(pcs_back)
    np.testing.assert_allclose(rc_back, rc, atol=1e-8)
    assert abs(off) < 1e-8
    np.testing.assert_allclose(plane.rbf_from_ics(rbf_from_pcs) @ [*ics, 1], [*rbf, 1], atol=1e-8)


def test_axes_follow_access_i_conventions():
    plane = scan_plane(SUNRAM7.q_from_steps([70, 7, 20, 52, -59]), np.eye(4))
    np.testing.assert_allclose(np.cross(plane.normal, plane.read), plane.phase, atol=1e-12)
    np.testing.assert_allclose(plane.read, forward(SUNRAM7.q_from_steps([70, 7, 20, 52, -59]))[1])
    # the normal is the sagittal axis made perpendicular to the needle: closest possible
    e = np.array([1.0, 0.0, 0.0])
    best = np.linalg.norm(e - (e @ plane.read) * plane.read)
    assert plane.normal @ e == pytest.approx(best)


def test_fallback_when_needle_is_along_the_preferred_axis():
    plane = plane_through_needle([0, 0, 0], [1, 0, 0], prefer="sagittal")
    assert abs(plane.normal @ [1, 0, 0]) < 1e-12
    np.testing.assert_allclose(plane.normal, [0, 1, 0], atol=1e-12)


def test_same_geometry_as_the_reslice_plane():
    plane = scan_plane(SUNRAM7.q_from_steps([10, -20, 30, 40, -50]), np.eye(4))
    np.testing.assert_allclose(plane.pcs_from_ics, plane.as_reslice_plane().pcs_from_ics)
    assert isinstance(plane.as_reslice_plane(), Plane)


def test_access_i_and_openigtlink_encodings_agree_through_ras_from_lps():
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = SUNRAM7.lower + rng.uniform(size=5) * (SUNRAM7.upper - SUNRAM7.lower)
        t = frames.make_transform(_rotation(*rng.uniform(size=3)), rng.uniform(-100, 100, 3))
        plane = scan_plane(q, t)
        group = plane.accessi_slice_group()
        m = plane.igtl_plane_transform()

        def vec(k, group=group):
            return np.array([group[k]["sag"], group[k]["cor"], group[k]["tra"]])

        np.testing.assert_allclose(frames.ras_from_lps(vec("position_pcs")), m[:3, 3], atol=1e-9)
        for i, k in enumerate(("read", "phase", "normal")):
            np.testing.assert_allclose(frames.ras_from_lps(vec(k)), m[:3, i], atol=1e-12)
        # both decode to the same plane
        a = ScanPlane.from_accessi_slice_group(group)
        b = ScanPlane.from_igtl_plane_transform(m, plane.pixel_spacing_mm, plane.shape)
        np.testing.assert_allclose(a.pcs_from_ics, b.pcs_from_ics, atol=1e-9)
        np.testing.assert_allclose(a.pcs_from_ics, plane.pcs_from_ics, atol=1e-9)


def test_scanner_device_position_is_named_apart():
    plane = scan_plane(np.zeros(5), np.eye(4))
    device = frames.make_transform(np.eye(3), [0.0, 0.0, -1200.0])  # table offset
    group = plane.accessi_slice_group(device)
    assert group["position_scanner_device"]["z"] == pytest.approx(plane.centre_pcs_mm[2] - 1200)
    assert "position_scanner_device" not in plane.accessi_slice_group()


def test_bad_inputs_raise_feedback_errors():
    with pytest.raises(FeedbackError, match="q: expected"):
        scan_plane([0, 0, 0], np.eye(4))
    with pytest.raises(FeedbackError, match="prefer"):
        plane_through_needle([0, 0, 0], [0, 1, 0], prefer="oblique")
    with pytest.raises(FeedbackError, match="phase = normal × read"):
        ScanPlane([0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, -1], (1, 1), (4, 4))
    with pytest.raises(FeedbackError, match="pixel_spacing_mm"):
        ScanPlane([0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], (0, 1), (4, 4))
    with pytest.raises(FeedbackError, match="Access-i slice group"):
        ScanPlane.from_accessi_slice_group({"normal": {}})


def test_the_planes_transforms_are_computed_once_and_read_only():
    """Every pixel mapping uses ``pcs_from_ics`` and its inverse: kept on the (frozen) plane,
    read-only, and the same values as computed afresh."""
    plane = plane_through_needle(np.array([10.0, -20.0, 30.0]), np.array([0.0, 0.6, 0.8]))
    m, inv = plane.pcs_from_ics, plane.ics_from_pcs
    assert m is plane.pcs_from_ics and inv is plane.ics_from_pcs
    assert not m.flags.writeable and not inv.flags.writeable
    with pytest.raises(ValueError):
        m[0, 3] = 1.0
    fresh = dataclasses.replace(plane)
    assert np.array_equal(fresh.pcs_from_ics, m) and np.array_equal(fresh.ics_from_pcs, inv)
    np.testing.assert_allclose(m @ inv, np.eye(4), atol=1e-12)
