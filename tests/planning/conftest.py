"""Fixtures for the planning tests: an analytic breast mesh in RBF, a rendered scan, a
workspace map (all session-scoped: built once)."""

from __future__ import annotations

import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.planning import surface_nets
from sunram_lab.robot.workspace import WorkspaceSettings, ik_quality_map, monte_carlo_map
from sunram_lab.world.scene import default_scene

GRID_MM = 1.5


def ellipsoid_breast_mesh(breast, spacing_mm: float = GRID_MM):
    """Surface nets of the scene's analytic breast (ellipsoid cut at ``base_y_mm``) in RBF."""
    lo = breast.centre_rbf_mm - breast.semi_axes_mm - 5.0
    hi = breast.centre_rbf_mm + breast.semi_axes_mm + 5.0
    axes = [np.arange(a, b, spacing_mm) for a, b in zip(lo, hi, strict=True)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    level = np.sqrt(
        ((x - breast.centre_rbf_mm[0]) / breast.semi_axes_mm[0]) ** 2
        + ((y - breast.centre_rbf_mm[1]) / breast.semi_axes_mm[1]) ** 2
        + ((z - breast.centre_rbf_mm[2]) / breast.semi_axes_mm[2]) ** 2
    )
    field = np.minimum((1.0 - level) * breast.semi_axes_mm.min(), breast.base_y_mm - y)
    mesh = surface_nets(field, 0.0, (spacing_mm,) * 3)
    mesh.apply_transform(frames.make_transform(None, lo))
    return mesh


@pytest.fixture(scope="session")
def scene():
    return default_scene()


@pytest.fixture(scope="session")
def breast_mesh(scene):
    return ellipsoid_breast_mesh(scene.breast)


@pytest.fixture(scope="session")
def ik_map():
    settings = WorkspaceSettings(n_samples=40_000)
    mc, _ = monte_carlo_map(np.random.default_rng(20240611), settings)
    return ik_quality_map(mc, settings)


@pytest.fixture(scope="session")
def clean_scan():
    """A noise-free simulated calibration scan (axial, random pose) and its truth."""
    from sunram_lab.world.scans import ScanRecipe, render_calibration_scan

    return render_calibration_scan(ScanRecipe(name="planning_test", seed=7, snr=None))
