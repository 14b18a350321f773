"""The MPR target picker as a researcher uses it: JupyterLab in chromium, a click on a view.

JupyterLab is started headless on loopback, a small picker notebook (``%matplotlib widget``, the
picker on a simulated calibration scan) is opened in Debian's chromium, its cells are run from
JupyterLab's Run menu, and the mouse clicks the lesion in the ``yz`` view. The test then reads
back, from the page's text, the target, its reachability and the three views' crosshairs, and
checks them against the scan's ground truth. A second click, in the air beside the breast, must
be refused with a message while the first target is kept.

The notebook prints where the lesion lies in the figure (matplotlib's own layout, fractions of
the canvas), as a person sees the lesion; everything asserted comes from the page.
"""

from __future__ import annotations

import json
import re

import browser_support
import nbformat
import numpy as np
import pytest

pytestmark = pytest.mark.browser

#: Generous waits for a loaded 2-core machine (ms); no fixed sleeps anywhere.
LAB_READY_MS = 90_000
CELLS_DONE_MS = 120_000
KERNEL_ANSWER_MS = 60_000

NOTEBOOK = "picker_demo.ipynb"

CELLS = [
    (
        "markdown",
        "# MPR target picker\n\nThe picker on a simulated calibration scan (its true calibration). "
        "Click the lesion in a view; the status under the views gives the target, its "
        "reachability and the crosshairs.",
    ),
    ("code", "%matplotlib widget"),
    (
        "code",
        """\
import json

from sunram_lab import planning
from sunram_lab.world.datasets import load_recipes
from sunram_lab.world.scans import render_calibration_scan
from sunram_lab.widgets import PickerWidget, TargetPicker

volume, truth = render_calibration_scan(load_recipes("calibration_32")[0])
mesh = planning.breast_mesh_from_scan(
    volume, truth.rbf_from_dcs, truth.markers_dcs_mm[truth.markers_present]
)
picker = TargetPicker(volume, truth.rbf_from_dcs, mesh)
lesion_rbf = truth.lesions_rbf_mm[0]
slice_k, lesion_px = picker.pixel_of("yz", lesion_rbf)
picker.set_index(k=round(slice_k))  # scroll the yz view to the lesion's slice
widget = PickerWidget(picker)
widget""",
    ),
    (
        "code",
        """\
# where the lesion and the image corner show, as fractions of the figure (from its top left);
# apply_aspect places the axes as drawing does (a canvas.draw() here, before the page has
# set up the figure, would leave ipympl's canvas empty)
for a in widget.axes.values():
    a.apply_aspect()
ax, view = widget.axes["yz"], picker.views()["yz"]
width, height = widget.fig.bbox.width, widget.fig.bbox.height


def in_figure(xy_mm):
    x, y = ax.transData.transform(xy_mm)
    return [float(x / width), float(1 - y / height)]


print(
    "GEOMETRY",
    json.dumps(
        {
            "lesion": in_figure(lesion_px * view.pixel_spacing_mm),
            "corner": in_figure([4.0 * view.pixel_spacing_mm[0], 4.0 * view.pixel_spacing_mm[1]]),
            "lesion_rbf_mm": lesion_rbf.tolist(),
            "lesion_dcs_mm": truth.lesions_dcs_mm[0].tolist(),
            "spacing_mm": volume.spacing_mm.tolist(),
            "axes_px": [float(ax.bbox.width), float(ax.bbox.height)],
            "view_mm": [
                float(abs(view.extent_mm[1] - view.extent_mm[0])),
                float(abs(view.extent_mm[3] - view.extent_mm[2])),
            ],
            "figure_px": [float(width), float(height)],
        }
    ),
)""",
    ),
]


def picker_notebook() -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    nb.cells = [
        nbformat.v4.new_markdown_cell(src) if kind == "markdown" else nbformat.v4.new_code_cell(src)
        for kind, src in CELLS
    ]
    return nb


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """JupyterLab serving a temporary folder that holds the picker notebook."""
    browser_support.require_chromium()  # no server where there is no browser to use it
    root = tmp_path_factory.mktemp("lab_root")
    nbformat.write(picker_notebook(), root / NOTEBOOK)
    server = browser_support.JupyterLab(root, tmp_path_factory.mktemp("lab_state")).start()
    try:
        yield server
    finally:
        server.stop()


# ------------------------------------------------------------------ reading the page

NUMBER = r"(-?\d+(?:\.\d+)?)"


def read_status(page) -> dict:
    """The picker's status as the page shows it: the line, the crosshairs, the frames table."""
    status = page.locator(".sunram-picker-status")
    text = status.inner_text()
    line = text.strip().splitlines()[0]
    voxel = re.search(r"crosshair voxel \(k, i, j\) = \((\d+), (\d+), (\d+)\)", text)
    views = {
        m.group(1): {
            "slice": int(m.group(2)),
            "crosshair_mm": {m.group(3): float(m.group(4)), m.group(5): float(m.group(6))},
        }
        for m in re.finditer(
            rf"(yz|xz|xy) \(\w+\), slice (\d+): crosshair at (\w+) = {NUMBER}, (\w+) = {NUMBER} mm",
            text,
        )
    }
    table = {}
    for row in status.locator("table tr").all():
        cells = [c.strip() for c in row.locator("th, td").all_inner_texts()]
        if cells and cells[0] in ("DCS", "PCS", "RBF"):
            table[cells[0]] = np.array([float(c) for c in cells[1:4]])
    return {
        "line": line,
        "voxel": tuple(int(v) for v in voxel.groups()) if voxel else None,
        "views": views,
        "frames": table,
    }


def wait_for_status(page, needle: str, timeout_ms: int = KERNEL_ANSWER_MS) -> dict:
    page.locator(".sunram-picker-status", has_text=needle).wait_for(timeout=timeout_ms)
    return read_status(page)


def click_in_canvas(page, fraction_xy) -> None:
    """A left click where a point of the figure (fractions from its top left) is on screen."""
    canvas = page.locator(".jupyter-matplotlib-canvas-div canvas").first
    canvas.scroll_into_view_if_needed()
    box = canvas.bounding_box()  # in the viewport, after scrolling
    page.mouse.click(
        box["x"] + fraction_xy[0] * box["width"], box["y"] + fraction_xy[1] * box["height"]
    )


def run_all_cells(page) -> None:
    """Run > Run All Cells, as from JupyterLab's menu bar."""
    page.locator(".lm-MenuBar-itemLabel", has_text=re.compile(r"^Run$")).click()
    page.locator(".lm-Menu-itemLabel", has_text=re.compile(r"^Run All Cells$")).click()


def check_crosshairs(state, spacing) -> None:
    """Each view's slice and crosshair agree with the crosshair voxel (DCS = index · spacing)."""
    k, i, j = state["voxel"]
    axes_mm = {"x_DCS": k * spacing[0], "y_DCS": i * spacing[1], "z_DCS": j * spacing[2]}
    assert set(state["views"]) == {"yz", "xz", "xy"}, state
    assert [state["views"][p]["slice"] for p in ("yz", "xz", "xy")] == [k, i, j]
    for plane, view in state["views"].items():
        for axis, mm in view["crosshair_mm"].items():
            assert mm == pytest.approx(axes_mm[axis], abs=0.006), (plane, axis, state)


# ------------------------------------------------------------------ the test


def test_click_on_the_lesion_sets_the_target_in_jupyterlab(lab, page):
    page.set_default_timeout(LAB_READY_MS)
    page.goto(lab.lab_url(NOTEBOOK))
    page.locator(".jp-Notebook .jp-Cell").first.wait_for(timeout=LAB_READY_MS)
    # the kernel connected and idle (before that, the status bar says "No Kernel", "Connecting")
    page.locator("#jp-main-statusbar", has_text=re.compile(r"ipykernel\)\W*Idle")).wait_for(
        timeout=LAB_READY_MS
    )
    run_all_cells(page)

    geometry_out = page.locator(".jp-OutputArea-output", has_text="GEOMETRY")
    geometry_out.wait_for(timeout=CELLS_DONE_MS)
    geo = json.loads(geometry_out.inner_text().split("GEOMETRY", 1)[1].strip())
    canvas = page.locator(".jupyter-matplotlib-canvas-div canvas").first
    canvas.wait_for(state="visible")

    spacing = np.array(geo["spacing_mm"])
    before = wait_for_status(page, "no target: click a view")
    assert before["frames"] == {}
    check_crosshairs(before, spacing)

    # the click, on the lesion where it shows in the yz view
    click_in_canvas(page, geo["lesion"])
    after = wait_for_status(page, "target RBF")
    m = re.search(r"reachable from (\d+) of (\d+) directions", after["line"])
    assert m, after["line"]
    assert 0 < int(m.group(1)) <= int(m.group(2)) == 100
    assert "inside the breast" in after["line"]

    # the target lands on the lesion: within two screen pixels in the view's plane, within
    # half a voxel across it (the slice)
    mm_per_figure_px = max(np.divide(geo["view_mm"], geo["axes_px"]))
    mm_per_screen_px = mm_per_figure_px * geo["figure_px"][0] / canvas.bounding_box()["width"]
    dcs, lesion_dcs = after["frames"]["DCS"], np.array(geo["lesion_dcs_mm"])
    in_plane = np.abs(dcs[1:] - lesion_dcs[1:])  # yz view: y_DCS and z_DCS
    assert np.all(in_plane <= 2 * mm_per_screen_px + 0.01), (dcs, lesion_dcs, mm_per_screen_px)
    assert abs(dcs[0] - lesion_dcs[0]) <= spacing[0] / 2 + 0.01
    rbf_error = np.linalg.norm(after["frames"]["RBF"] - np.array(geo["lesion_rbf_mm"]))
    assert rbf_error <= 2 * np.sqrt(2) * mm_per_screen_px + spacing[0] / 2 + 0.02, rbf_error
    assert set(after["frames"]) == {"DCS", "PCS", "RBF"}

    # the crosshairs followed the click: the voxel of the target, the clicked slice kept
    assert after["voxel"] == tuple(int(v) for v in np.rint(dcs / spacing))
    assert after["views"]["yz"]["slice"] == before["views"]["yz"]["slice"]
    assert after["voxel"][1:] != before["voxel"][1:]
    check_crosshairs(after, spacing)

    # a click in the air beside the breast: refused with a message, the target kept
    click_in_canvas(page, geo["corner"])
    refused = wait_for_status(page, "refused:")
    assert "outside the breast" in refused["line"], refused["line"]
    np.testing.assert_allclose(refused["frames"]["RBF"], after["frames"]["RBF"])
    assert refused["voxel"] == after["voxel"]
