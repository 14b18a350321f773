"""Uneven markers at SNR 8, 1.5 mm voxels, random poses (the ``uneven`` recipe set).

The issue's target is every marker within 0.3 mm of the sphere's centre and a mean under
0.1 mm. Measured (12 scans, 72 markers; mean / worst, mm):

=================  ===============  ========================  =====================
feature            model fit        edge fit alone            ``edge_fit="step"``
                   (the default)    (``model_fit=False``)     (``model_fit=False``)
=================  ===============  ========================  =====================
contrast gradient  0.08 / 0.16      0.64 / 0.98               0.14 / 0.21
meniscus           0.13 / 0.23      0.16 / 0.30               0.17 / 0.36
side bubble        0.07 / 0.11      0.07 / 0.14               0.10 / 0.17
dark cap           0.11 / 0.21      0.17 / 0.28               0.12 / 0.21
all                0.096 / 0.225    0.26 / 0.98               0.13 / 0.36
=================  ===============  ========================  =====================

A single half level for the whole marker moves the dim side's edge of a gradient inwards;
the step fit takes the level from the inside's value at the wall and corrects for its
slope, but at SNR 8 its per-ray edges are noisy, and the blurred corner where a flat fluid
surface meets the wall pulls both. The model fit (``fit_marker_model``, the default) fits
the voxels near the wall by a sphere of the known radius whose fill varies linearly, cut
by a flat surface or holding a bubble when that costs less: it meets the target.
"""

from __future__ import annotations

import numpy as np
import pytest

from sunram_lab.calibration import DetectionSettings, calibrate
from sunram_lab.world.datasets import load_recipes
from sunram_lab.world.scans import render_calibration_scan

RECIPES = load_recipes("uneven")
STEP = DetectionSettings(edge_fit="step", model_fit=False)
EDGE = DetectionSettings(model_fit=False)


@pytest.fixture(scope="module")
def scans():
    return [(recipe, *render_calibration_scan(recipe)) for recipe in RECIPES]


def _errors_by_feature(scans, settings):
    out: dict[str, list[float]] = {}
    for recipe, volume, truth in scans:
        cal = calibrate(volume, settings=settings)
        assert cal.found.all(), recipe.name
        err = np.linalg.norm(cal.markers_dcs_mm - truth.markers_dcs_mm, axis=1)
        for (name, feature), e in zip(dict(recipe.marker_features).items(), err, strict=True):
            assert truth.marker_names.index(name) >= 0
            out.setdefault(feature, []).append(float(e))
    return {f: np.array(v) for f, v in out.items()}


@pytest.fixture(scope="module")
def errors_by_feature(scans):
    return _errors_by_feature(scans, None)


@pytest.fixture(scope="module")
def edge_errors_by_feature(scans):
    return _errors_by_feature(scans, EDGE)


@pytest.fixture(scope="module")
def step_errors_by_feature(scans):
    return _errors_by_feature(scans, STEP)


def test_every_recipe_marker_is_uneven():
    for recipe in RECIPES:
        assert [n for n, _ in recipe.marker_features] == [
            "red", "green", "blue", "yellow", "purple", "cyan"
        ]  # fmt: skip
        assert recipe.snr == 8 and recipe.voxel_mm == (1.5, 1.5, 1.5)


@pytest.mark.parametrize("feature", ["meniscus", "side_bubble", "dark_cap"])
def test_meniscus_bubble_and_cap_within_0p3_mm(errors_by_feature, feature):
    err = errors_by_feature[feature]
    assert len(err) >= 12
    assert err.max() < 0.3, err.max()
    assert err.mean() < 0.15, err.mean()


def test_edge_fit_alone_moves_a_gradient_towards_its_bright_side(edge_errors_by_feature):
    """Without the model fit: under 1 mm, about 0.65 mm mean (the thesis's centroid does no
    better)."""
    err = edge_errors_by_feature["contrast_gradient"]
    assert err.max() < 1.0 and err.mean() < 0.7


def test_step_fit_keeps_the_dim_side_of_a_gradient(step_errors_by_feature):
    """The step fit: a gradient of contrast within 0.3 mm (the default: up to 0.98 mm)."""
    err = step_errors_by_feature["contrast_gradient"]
    assert err.max() < 0.3 and err.mean() < 0.2, (err.mean(), err.max())


def test_step_fit_is_bounded_on_every_uneven_marker(step_errors_by_feature):
    err = np.concatenate(list(step_errors_by_feature.values()))
    assert err.max() < 0.45 and err.mean() < 0.15, (err.mean(), err.max())


def test_issue_target_every_uneven_marker_within_0p3_mm(errors_by_feature):
    """The issue's target, with the defaults (no setting per case)."""
    err = np.concatenate(list(errors_by_feature.values()))
    assert len(err) == 72
    assert err.max() < 0.3 and err.mean() < 0.1, (err.mean(), err.max())
