"""Shared test settings (hypothesis seeded and bounded, so CI runs are repeatable) and the
one way transforms are compared: by their error in mm at points that matter and in degrees."""

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from sunram_lab.report import CHECKED_VERDICTS, Comparison, Report

settings.register_profile(
    "sunram",
    derandomize=True,
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("sunram")


def transform_error(a, b, points_mm):
    """How far two 4x4 transforms ``to_from_from`` disagree, in the units that matter.

    Parameters
    ----------
    a, b : (4, 4) rigid or similarity transforms, mm.
    points_mm : (N, 3) points in the transforms' source frame (e.g. the corners of a scan's
        field of view in PCS), mm.

    Returns
    -------
    max_mm : the largest distance |a·p − b·p| over the points, mm.
    angle_deg : the angle of the rotation between a's and b's rotations (scale removed), deg.
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    p = np.asarray(points_mm, float).reshape(-1, 3)
    pa = p @ a[:3, :3].T + a[:3, 3]
    pb = p @ b[:3, :3].T + b[:3, 3]
    ra = a[:3, :3] / np.cbrt(np.linalg.det(a[:3, :3]))
    rb = b[:3, :3] / np.cbrt(np.linalg.det(b[:3, :3]))
    cos = np.clip((np.trace(ra.T @ rb) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(pa - pb, axis=1).max()), float(np.degrees(np.arccos(cos)))


def box_corners_mm(lo, hi):
    """(8, 3) corners of the axis-aligned box [lo, hi] (mm)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return np.array(
        [[(lo, hi)[s][k] for k, s in enumerate(c)] for c in itertools.product((0, 1), repeat=3)]
    )


@pytest.fixture(name="transform_error")
def _transform_error_fixture():
    """``transform_error(a, b, points_mm) -> (max_mm, angle_deg)`` (see the function)."""
    return transform_error


@pytest.fixture(name="box_corners_mm")
def _box_corners_fixture():
    return box_corners_mm


def open_handles() -> set:
    """This process's open sockets, ptys and pipes, as (fd, target) pairs (Linux /proc)."""
    import os

    out = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith(("socket:", "/dev/pts", "/dev/ptmx", "pipe:")):
            out.add((fd, target))
    return out


def child_processes() -> set:
    """The pids of this process's children (every thread's, from /proc)."""
    import os
    from pathlib import Path

    out = set()
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        try:
            out |= set((task / "children").read_text().split())
        except OSError:
            continue
    return out


@pytest.fixture
def nothing_left_behind():
    """Every test that uses it stops what it starts: after it, no socket, pty, pipe, thread or
    child process is open that was not open before (waits up to 2 s for them to close).
    Device and twin tests use it with ``pytestmark = pytest.mark.usefixtures(...)``."""
    import threading
    import time

    fds, threads, kids = open_handles(), set(threading.enumerate()), child_processes()
    yield
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        if (
            open_handles() <= fds
            and set(threading.enumerate()) <= threads
            and child_processes() <= kids
        ):
            break
        time.sleep(0.02)
    assert open_handles() <= fds, f"left open: {open_handles() - fds}"
    assert set(threading.enumerate()) <= threads, "threads left running"
    assert child_processes() <= kids, f"child processes left: {child_processes() - kids}"


@pytest.fixture
def report(tmp_path, monkeypatch):
    """A ``Report`` writing into ``tmp_path`` (``SUNRAM_LAB_REPORTS``)."""
    monkeypatch.setenv("SUNRAM_LAB_REPORTS", str(tmp_path))
    return Report("00_test")


@pytest.fixture
def well_formed(report):
    """The check of a study's comparisons: ``Comparison`` objects only, checked verdicts with a
    tolerance, deviations with a reason; then ``report.record`` (which validates each verdict)
    takes them."""

    def check(comparisons):
        assert comparisons and all(isinstance(c, Comparison) for c in comparisons)
        for c in comparisons:
            if c.verdict in CHECKED_VERDICTS:
                assert c.tolerance is not None, c.quantity
            if c.verdict in ("documented deviation", "not reproducible"):
                assert c.reason or c.note, c.quantity
        report.record(comparisons)

    return check
