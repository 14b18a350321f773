"""The MPR target picker: state and callbacks without a browser, then the widget's handlers."""

from __future__ import annotations

import types

import matplotlib
import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.imaging import PLANES, Volume, pixel_from_dcs
from sunram_lab.imaging.volume import pcs_from_dcs_matrix
from sunram_lab.planning import surface_nets
from sunram_lab.widgets import PickerWidget, TargetPicker

ROUND_TRIP_TOL_PX = 1e-9
ROUND_TRIP_TOL_MM = 1e-9


def _rotation(ax_deg=20.0, az_deg=-35.0):
    a, b = np.radians([ax_deg, az_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    rz = np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
    return rz @ rx


@pytest.fixture(scope="module")
def oblique_volume():
    """Oblique, anisotropic (2.5, 0.8, 1.1) mm, 12 x 20 x 16 voxels."""
    rot = _rotation()
    pcs_from_dcs = pcs_from_dcs_matrix(rot[:, 0], rot[:, 1], [-20.0, 35.0, 12.0], (2.5, 0.8, 1.1))
    rng = np.random.default_rng(5)
    return Volume(rng.normal(size=(12, 20, 16)).astype(np.float32), (2.5, 0.8, 1.1), pcs_from_dcs)


@pytest.fixture(scope="module")
def rbf_from_pcs():
    return frames.make_transform(_rotation(-10.0, 50.0), [5.0, 90.0, 30.0])


@pytest.fixture(scope="module")
def phantom():
    """A volume covering a ball of tissue in front of the robot, and its mesh in RBF.

    Identity orientation: DCS = RBF − origin, 2 mm voxels; the ball (r = 25 mm) is centred at
    (0, 100, 30) RBF, where the Sunram 7 reaches from many directions.
    """
    origin = np.array([-40.0, -80.0, -20.0])
    spacing = np.array([2.0, 2.0, 2.0])
    shape = (41, 111, 41)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    rbf = idx * spacing + origin
    field = 25.0 - np.linalg.norm(rbf - [0.0, 100.0, 30.0], axis=-1)
    mesh = surface_nets(field, 0.0, spacing)
    mesh.apply_transform(frames.make_transform(None, origin))
    vol = Volume((field > 0).astype(np.float32) * 1000, spacing, np.eye(4))
    rbf_from_dcs = frames.make_transform(None, origin)  # PCS = DCS here
    return vol, rbf_from_dcs, mesh


# ------------------------------------------------------------------ pixel <-> DCS round trips


@pytest.mark.parametrize("plane", PLANES)
def test_click_pixel_round_trip(oblique_volume, rbf_from_pcs, plane):
    rbf_from_dcs = rbf_from_pcs @ oblique_volume.pcs_from_dcs
    p = TargetPicker(oblique_volume, rbf_from_dcs, check_reach=False)
    p.set_index(5, 9, 7)
    pixel = np.array([3.25, 4.75])
    assert p.click_pixel(plane, *pixel)
    s, back = pixel_from_dcs(oblique_volume, plane, p.target_dcs)
    assert np.abs(back - pixel).max() < ROUND_TRIP_TOL_PX
    assert float(s) == pytest.approx(p.views()[plane].slice_index)
    # the three frames are one point
    assert np.allclose(frames.apply(oblique_volume.pcs_from_dcs, p.target_dcs), p.target_pcs)
    assert np.allclose(frames.apply(rbf_from_pcs, p.target_pcs), p.target_rbf)


@pytest.mark.parametrize("plane", PLANES)
def test_click_in_mm_equals_click_in_pixels(oblique_volume, plane):
    p = TargetPicker(oblique_volume, np.eye(4), check_reach=False)
    view = p.views()[plane]
    assert p.click(plane, *(np.array([2.0, 7.0]) * view.pixel_spacing_mm))
    by_mm = p.target_dcs
    assert p.click_pixel(plane, 2.0, 7.0)
    assert np.allclose(by_mm, p.target_dcs)
    # the crosshair follows the click, the views go through the target's voxel
    assert np.allclose(p.views().point_dcs, p.target_dcs)


@pytest.mark.parametrize("frame", ["RBF", "DCS", "PCS"])
def test_typed_coordinates_round_trip(oblique_volume, rbf_from_pcs, frame):
    rbf_from_dcs = rbf_from_pcs @ oblique_volume.pcs_from_dcs
    p = TargetPicker(oblique_volume, rbf_from_dcs, check_reach=False)
    dcs = np.array([11.0, 6.3, 9.9])
    point = {
        "DCS": dcs,
        "PCS": frames.apply(oblique_volume.pcs_from_dcs, dcs),
        "RBF": frames.apply(rbf_from_dcs, dcs),
    }[frame]
    assert p.set_target(point, frame)
    assert np.abs(p.target_dcs - dcs).max() < ROUND_TRIP_TOL_MM
    table = p.table()
    assert list(table.index) == ["DCS", "PCS", "RBF"]


# ------------------------------------------------------------------ refusals, not tracebacks


def test_click_outside_the_image(oblique_volume):
    p = TargetPicker(oblique_volume, np.eye(4), check_reach=False)
    assert not p.click_pixel("xy", 100.0, 2.0)
    assert "outside the volume" in p.status and p.target_dcs is None


def test_typed_point_outside_the_scan(oblique_volume):
    p = TargetPicker(oblique_volume, np.eye(4), check_reach=False)
    assert not p.set_target([500.0, 0.0, 0.0], "DCS")
    assert "outside the scanned volume" in p.error


def test_bad_input_is_refused(oblique_volume):
    p = TargetPicker(oblique_volume, np.eye(4), check_reach=False)
    assert not p.set_target([np.nan, 1.0, 2.0])
    assert "three coordinates" in p.error
    assert not p.set_target([1.0, 2.0, 3.0], "ICS")
    assert not p.click_pixel("ab", 1.0, 1.0)


def test_target_inside_the_breast_and_reachable(phantom):
    vol, rbf_from_dcs, mesh = phantom
    p = TargetPicker(vol, rbf_from_dcs, mesh)
    assert p.set_target_rbf([0.0, 100.0, 30.0])
    assert p.reachable and p.reach.inside
    assert "inside the breast, reachable from" in p.status
    assert len(p.reachable_directions()) == p.reach.n_reachable > 0


def test_target_outside_the_breast_is_refused(phantom):
    vol, rbf_from_dcs, mesh = phantom
    p = TargetPicker(vol, rbf_from_dcs, mesh)
    assert p.set_target_rbf([0.0, 100.0, 30.0])
    assert not p.set_target_rbf([0.0, 60.0, 30.0])  # in the scan, outside the ball
    assert p.status.startswith("refused: target (0.00, 60.00, 30.00) RBF is outside the breast")
    assert p.target_rbf.tolist() == [0.0, 100.0, 30.0]  # the last good target is kept


def test_target_behind_the_robot_is_refused(phantom):
    vol, rbf_from_dcs, _ = phantom
    p = TargetPicker(vol, rbf_from_dcs)  # no mesh: only reachability
    assert not p.set_target_rbf([0.0, -60.0, 30.0])
    assert "behind the robot" in p.error and "pick a target in front of the robot" in p.error
    assert not p.reachable


def test_observers_are_called(oblique_volume):
    p = TargetPicker(oblique_volume, np.eye(4), check_reach=False)
    seen = []
    p.observe(lambda picker: seen.append(picker.index))
    p.set_index(k=2)
    p.click_pixel("yz", 1.0, 1.0)
    p.click_pixel("yz", 999.0, 1.0)  # refused: observers still told (the status changed)
    assert len(seen) == 3 and seen[0][0] == 2


# ------------------------------------------------------------------ the widget's handlers


def test_widget_handlers_drive_the_picker(phantom, capsys):
    matplotlib.use("Agg")
    vol, rbf_from_dcs, mesh = phantom
    w = PickerWidget(TargetPicker(vol, rbf_from_dcs, mesh))
    assert not w.interactive  # Agg: typed coordinates and sliders, no clicks
    w.sliders[1].value = 60
    assert w.picker.index[1] == 60
    for box, v in zip(w.coords, (0.0, 100.0, 30.0), strict=True):
        box.value = v
    w.frame.value = "RBF"
    w.button.click()
    assert w.picker.reachable
    assert "reachable from" in w.status.value
    assert [s.value for s in w.sliders] == list(w.picker.index)
    # a click event as matplotlib delivers it, in the xy view's mm coordinates
    ax = w.axes["xy"]
    view = w.picker.views()["xy"]
    event = types.SimpleNamespace(inaxes=ax, xdata=180.0, ydata=40.0)
    w._on_press(event)
    assert w.picker.target_dcs[0] == pytest.approx(40.0)
    assert w.picker.target_dcs[1] == pytest.approx(180.0)
    assert w.picker.target_dcs[2] == pytest.approx(view.slice_index * 2.0)
    w._on_press(types.SimpleNamespace(inaxes=None, xdata=None, ydata=None))  # outside: ignored


IPYMPL_CLICK = """
import matplotlib
matplotlib.use("module://ipympl.backend_nbagg")
import numpy as np
from matplotlib.backend_bases import MouseEvent
from sunram_lab.imaging import Volume
from sunram_lab.widgets import PickerWidget, TargetPicker
vol = Volume(np.zeros((20, 30, 40), np.float32), [1.5, 1.5, 1.5], np.eye(4))
w = PickerWidget(TargetPicker(vol, np.eye(4), check_reach=False))
assert w.interactive and w.widget.children[0] is w.fig.canvas
w.fig.canvas.draw()
x, y = w.axes["xy"].transData.transform((9.0, 6.0))   # plot mm: y_DCS = 9, x_DCS = 6
MouseEvent("button_press_event", w.fig.canvas, x, y, button=1)._process()
print(np.round(w.picker.target_dcs, 6).tolist())
"""


def test_ipympl_click_sets_the_target():
    """With ipympl the canvas is the widget and a real matplotlib click event sets the target
    (run in a subprocess: the backend is process-wide)."""
    import subprocess
    import sys

    import ipympl  # noqa: F401  a dependency: a missing one is an error here, not a skip

    out = subprocess.run(
        [sys.executable, "-c", IPYMPL_CLICK], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[6.0, 9.0, 28.5]"


def test_click_lands_where_the_dicom_formula_puts_it(oblique_volume):
    """PCS of a click, computed by hand from the DICOM geometry (IPP + k·Δk·n + i·Δr·c +
    j·Δc·r, n = r × c) and eq. 17 (yz plane: x_px is the column j, y_px the row i)."""
    rot = _rotation()
    r, c = rot[:, 0], rot[:, 1]
    n = np.cross(r, c)
    ipp = np.array([-20.0, 35.0, 12.0])
    dk, di, dj = 2.5, 0.8, 1.1
    p = TargetPicker(oblique_volume, np.eye(4), check_reach=False)
    p.set_index(5, 9, 7)
    k = p.views()["yz"].slice_index
    x_px, y_px = 3.0, 11.0
    assert p.click_pixel("yz", x_px, y_px)
    expected = ipp + k * dk * n + y_px * di * c + x_px * dj * r
    np.testing.assert_allclose(p.target_pcs, expected, atol=1e-9)
