"""Fixtures for the imaging tests (helpers live in ``imaging_synth.py``)."""

from __future__ import annotations

import numpy as np
import pytest
from imaging_synth import ANISO_SPACING_MM, make_volume, oblique_rotation

from sunram_lab.imaging import Volume
from sunram_lab.imaging.dicom_writer import write_series


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


@pytest.fixture
def oblique_volume(rng) -> Volume:
    """Oblique, anisotropic (2.5, 0.8, 1.1) mm, non-square 6 x 9 x 11 voxels, float data."""
    voxels = rng.normal(300.0, 80.0, size=(6, 9, 11))
    return make_volume(voxels, ANISO_SPACING_MM, oblique_rotation())


@pytest.fixture
def integer_volume(rng) -> Volume:
    """Axial, anisotropic, 5 x 7 x 8 voxels of integers 0..4095 (stored without rescale)."""
    voxels = rng.integers(0, 4096, size=(5, 7, 8))
    return make_volume(voxels, (3.0, 0.7, 0.9))


@pytest.fixture
def series_dir(tmp_path, oblique_volume):
    """(folder, files in slice order, volume) of the oblique volume written as a series."""
    folder = tmp_path / "series"
    files = write_series(oblique_volume, folder)
    return folder, files, oblique_volume
