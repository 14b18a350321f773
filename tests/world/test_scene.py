"""The phantom scene: ground truth, shapes and variations."""

from __future__ import annotations

import numpy as np
import pytest

from sunram_lab.robot.model import SUNRAM7
from sunram_lab.world import scene as S


def test_default_scene_markers_are_table_iv_ground_truth():
    sc = S.default_scene()
    np.testing.assert_array_equal(sc.markers.centres_rbf_mm, SUNRAM7.markers_rbf_mm)
    assert sc.markers.diameter_mm == 10.0
    assert sc.markers.names == SUNRAM7.marker_names


def test_breast_between_marker_columns_and_lesions_inside():
    sc = S.default_scene()
    sig = S.intensity_rbf(sc, sc.lesions.centres_rbf_mm)
    np.testing.assert_allclose(sig, sc.lesions.signals)
    assert S.intensity_rbf(sc, S.THESIS_TARGET_RBF_MM) == pytest.approx(1.25)
    # a gap of air between the breast and the marker columns at x = ±90 mm
    line = np.stack([np.linspace(-84, 84, 400), np.full(400, 100.0), np.full(400, 25.0)], -1)
    sig = S.intensity_rbf(sc, line)
    assert sig[0] == 0 and sig[-1] == 0 and sig[200] == 1.0


def test_edge_bound_never_exceeds_true_distance():
    sc = S.default_scene()
    rng = np.random.default_rng(0)
    box = S.roi_box_rbf_mm(sc)
    pts = rng.uniform(box[0], box[1], size=(20000, 3))
    bound = S.edge_distance_bound_rbf(sc, pts)
    sig = S.intensity_rbf(sc, pts)
    # move each point by less than its bound: the signal must not change
    step = rng.standard_normal(pts.shape)
    step *= (0.99 * np.minimum(bound, 5.0) / np.linalg.norm(step, axis=1))[:, None]
    np.testing.assert_array_equal(S.intensity_rbf(sc, pts + step), sig)


@pytest.mark.parametrize("feature", S.MARKER_FEATURES)
def test_marker_features(feature):
    look = S.marker_look_feature(feature, np.random.default_rng(1))
    assert look.is_even == (feature == "even")


def test_hollow_shell_has_dark_core():
    sc = S.default_scene()
    look = S.marker_look_feature("hollow_shell", np.random.default_rng(1))
    looks = (look,) + sc.markers.looks[1:]
    sc = sc.replace(markers=S.Markers(sc.markers.names, sc.markers.centres_rbf_mm, 10.0, looks))
    c = sc.markers.centres_rbf_mm[0]
    assert S.intensity_rbf(sc, c) < 0.2
    assert S.intensity_rbf(sc, c + [4.5, 0, 0]) > 1.0


def test_breast_touching_marker_touches():
    sc = S.with_breast_touching(S.default_scene(), "purple")
    c = sc.markers.centres_rbf_mm[sc.markers.index("purple")]
    br = sc.breast
    # the breast reaches within 0.1 mm of the marker's surface, not beyond
    dirs = np.random.default_rng(0).standard_normal((5000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    shell = c + 5.0 * dirs
    level = np.sqrt(np.sum(((shell - br.centre_rbf_mm) / br.semi_axes_mm) ** 2, axis=1))
    assert level.min() == pytest.approx(1.0, abs=0.002)
    assert len(sc.lesions) == 3
    assert np.all(S.intensity_rbf(sc, sc.lesions.centres_rbf_mm) != 1.0)


def test_debris_is_clear_of_markers_and_breast():
    sc = S.default_scene()
    blobs = S.random_debris(np.random.default_rng(4), sc, 3)
    assert len(blobs) == 3
    centres = np.array([b.centre_rbf_mm for b in blobs])
    assert np.all(S.edge_distance_bound_rbf(sc, centres) > 8.0)
    assert np.all(S.intensity_rbf(sc, centres) == 0.0)


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="unknown marker"):
        S.default_scene().markers.index("magenta")
    with pytest.raises(ValueError, match="unknown marker feature"):
        S.marker_look_feature("glow", np.random.default_rng(0))
    with pytest.raises(ValueError, match="unevenness"):
        S.random_marker_looks(np.random.default_rng(0), "wild")
