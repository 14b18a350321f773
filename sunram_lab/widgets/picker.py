"""MPR target picking (thesis II-D.1): state and callbacks in plain Python, an ipywidgets shell.

``TargetPicker`` is the state: the crosshair voxel of the three linked orthogonal views, the
target in DCS, PCS and RBF (eq. 17-19 generalised, then ``pcs_from_dcs`` and the calibration's
``rbf_from_dcs``), and whether the Sunram 7 reaches it and from which directions
(``planning.check_target``). Every input — a slider, a click, typed coordinates — is a method
call; bad picks (outside the volume, outside the breast, behind the robot) never raise: they
set ``error`` and ``status`` to a message that says what to do, so a notebook shows it instead
of a traceback. Observers registered with ``observe`` are called after every change.

``PickerWidget`` draws the three views with matplotlib (``figures.mpr_target``) and wires
sliders, coordinate boxes and a button to the state. Clicking in a view needs an interactive
canvas (``%matplotlib widget``, ipympl); without it the figure is re-drawn into an Output and
the sliders and typed coordinates still work.

>>> import numpy as np
>>> from sunram_lab.imaging import Volume
>>> vol = Volume(np.zeros((20, 30, 40), np.float32), [1.5, 1.5, 1.5], np.eye(4))
>>> p = TargetPicker(vol, rbf_from_dcs=np.eye(4), check_reach=False)
>>> p.click_pixel("xy", 4, 6)   # column 4 -> y_DCS, row 6 -> x_DCS, in slice j of the crosshair
True
>>> p.target_dcs.tolist(), p.index
([9.0, 6.0, 28.5], (6, 4, 19))
"""

from __future__ import annotations

import numpy as np

from .. import frames
from ..errors import PlanningError
from ..imaging.mpr import (
    PLANES,
    OrthogonalViews,
    anatomical_name,
    dcs_from_pixel,
    mpr_slices,
    pixel_from_dcs,
)
from ..imaging.volume import Volume
from ..robot.model import SUNRAM7, RobotModel

__all__ = ["TargetPicker", "PickerWidget", "interactive_backend"]

FRAMES = ("RBF", "DCS", "PCS")


def _fmt(p) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in np.asarray(p, float)) + ")"


class TargetPicker:
    """The state of the MPR target picker (no widgets, no drawing).

    Parameters
    ----------
    volume : the calibration scan (``Volume``).
    rbf_from_dcs : (4, 4) from the calibration (``Calibration.rbf_from_dcs``).
    mesh : breast surface in RBF (``planning.breast_mesh_from_scan``), optional: with it a
        target outside the breast is refused.
    n_directions, cone_half_angle_rad : the needle directions tried at the target (II-B.3).
    check_reach : evaluate reachability on every pick (off for pure-geometry use).
    model : RobotModel.

    Attributes
    ----------
    index : (k, i, j) crosshair voxel.
    target_dcs, target_pcs, target_rbf : (3,) mm, or None before a pick.
    reach : ``planning.TargetReach`` of the last accepted target, or None.
    error : message of the last refused pick, or None.
    """

    def __init__(
        self,
        volume: Volume,
        rbf_from_dcs,
        mesh=None,
        n_directions: int = 100,
        cone_half_angle_rad: float = np.pi / 4,
        check_reach: bool = True,
        model: RobotModel = SUNRAM7,
    ):
        self.volume = volume
        self.rbf_from_dcs = frames.check_transform(rbf_from_dcs, "rbf_from_dcs")
        self.dcs_from_rbf = frames.invert(self.rbf_from_dcs)
        self.mesh = mesh
        self.n_directions = int(n_directions)
        self.cone_half_angle_rad = float(cone_half_angle_rad)
        self.check_reach = check_reach
        self.model = model
        self.index = tuple(int(v) for v in (np.array(volume.shape) - 1) // 2)
        self.target_dcs = None
        self.target_pcs = None
        self.target_rbf = None
        self.reach = None
        self.error = None
        self._observers = []

    # ------------------------------------------------------------------ observers
    def observe(self, callback) -> None:
        """Call ``callback(picker)`` after every change (crosshair or target)."""
        self._observers.append(callback)

    def _changed(self) -> None:
        for cb in list(self._observers):
            cb(self)

    # ------------------------------------------------------------------ crosshair
    def views(self) -> OrthogonalViews:
        """The three orthogonal slices through the crosshair voxel."""
        return mpr_slices(self.volume, index=np.array(self.index))

    def set_index(self, k=None, i=None, j=None) -> None:
        """Move the crosshair (the sliders); values are clipped into the volume."""
        new = [v if n is None else int(n) for v, n in zip(self.index, (k, i, j), strict=True)]
        self.index = tuple(int(v) for v in np.clip(new, 0, np.array(self.volume.shape) - 1))
        self._changed()

    def pixel_of(self, plane: str, point, frame: str = "RBF"):
        """Where a point (mm, in ``frame``) shows in a view: ``(slice_index, pixel_xy)``,
        fractional (``mpr.pixel_from_dcs``); e.g. to click the pixel nearest a known lesion."""
        p = frames.check_points(point, "point").reshape(3)
        dcs = {
            "RBF": lambda: frames.apply(self.dcs_from_rbf, p),
            "PCS": lambda: frames.apply(self.volume.dcs_from_pcs, p),
            "DCS": lambda: p,
        }[frame]()
        s, px = pixel_from_dcs(self.volume, plane, dcs)
        return float(s), np.asarray(px, dtype=float)

    def show_slice_of(self, point, frame: str = "RBF") -> None:
        """Move the crosshair to the voxel holding a point (mm, in ``frame``)."""
        s = [self.pixel_of(plane, point, frame)[0] for plane in PLANES]
        self.set_index(*np.rint(s).astype(int))

    def plane_name(self, plane: str) -> str:
        """ "yz (axial)" etc.: the view's DCS plane and its anatomical name."""
        return f"{plane} ({anatomical_name(self.volume, plane)})"

    # ------------------------------------------------------------------ picks
    def click(self, plane: str, x_mm: float, y_mm: float) -> bool:
        """A click at plot coordinates (mm, as drawn with ``View.imshow_kwargs``) in a view."""
        view = self.views()[plane]
        x_px, y_px = view.pixel_from_mm([x_mm, y_mm])
        return self.click_pixel(plane, x_px, y_px)

    def click_pixel(self, plane: str, x_px: float, y_px: float) -> bool:
        """A pixel (x = column, y = row, fractional allowed) of a view: eq. 17-19 to DCS."""
        if plane not in PLANES:
            return self._refuse(f"plane {plane!r}: expected one of {PLANES}")
        fixed = {"yz": 0, "xz": 1, "xy": 2}[plane]
        try:
            dcs = dcs_from_pixel(self.volume, plane, self.index[fixed], [x_px, y_px])
        except ValueError as err:
            return self._refuse(str(err))
        return self._accept(dcs)

    def set_target(self, point, frame: str = "RBF") -> bool:
        """Typed coordinates (mm) in "RBF", "DCS" or "PCS"."""
        try:
            p = frames.check_points(point, "target").reshape(3)
        except ValueError as err:
            return self._refuse(f"{err}: type three coordinates in mm")
        if frame == "RBF":
            dcs = frames.apply(self.dcs_from_rbf, p)
        elif frame == "PCS":
            dcs = frames.apply(self.volume.dcs_from_pcs, p)
        elif frame == "DCS":
            dcs = p
        else:
            return self._refuse(f"frame {frame!r}: expected one of {FRAMES}")
        return self._accept(dcs, typed=(frame, p))

    def set_target_rbf(self, point) -> bool:
        return self.set_target(point, "RBF")

    def set_target_dcs(self, point) -> bool:
        return self.set_target(point, "DCS")

    def set_target_pcs(self, point) -> bool:
        return self.set_target(point, "PCS")

    def _refuse(self, message: str) -> bool:
        self.error = message
        self._changed()
        return False

    def _accept(self, dcs, typed=None) -> bool:
        from ..planning.entry import check_target, require_inside

        dcs = np.asarray(dcs, dtype=float).reshape(3)
        frac = self.volume.index_from_dcs(dcs)
        shape = np.array(self.volume.shape)
        if np.any(frac < -0.5) or np.any(frac > shape - 0.5):
            where = f"{typed[0]} {_fmt(typed[1])}" if typed else f"DCS {_fmt(dcs)}"
            return self._refuse(
                f"target {where} mm is outside the scanned volume (DCS extent "
                f"{_fmt(self.volume.extent_dcs_mm)} mm): pick a point inside the scan"
            )
        rbf = frames.apply(self.rbf_from_dcs, dcs)
        reach = None
        try:
            if self.check_reach:
                reach = check_target(
                    rbf,
                    self.mesh,
                    n_directions=self.n_directions,
                    cone_half_angle_rad=self.cone_half_angle_rad,
                    model=self.model,
                )
            elif self.mesh is not None:
                require_inside(self.mesh, rbf)
        except PlanningError as err:
            return self._refuse(str(err))
        self.target_dcs = dcs
        self.target_pcs = frames.apply(self.volume.pcs_from_dcs, dcs)
        self.target_rbf = rbf
        self.reach = reach
        self.error = None
        self.index = tuple(int(v) for v in np.clip(np.rint(frac), 0, shape - 1))
        self._changed()
        return True

    # ------------------------------------------------------------------ read-out
    @property
    def reachable(self) -> bool:
        """A target is set and at least one direction reaches it."""
        return self.reach is not None and self.reach.n_reachable > 0

    @property
    def status(self) -> str:
        """One line for the display: the error, or the target and its reachability."""
        if self.error:
            return f"refused: {self.error}"
        if self.target_rbf is None:
            return "no target: click a view, or type coordinates"
        text = f"target RBF {_fmt(self.target_rbf)} mm"
        if self.mesh is not None:
            text += ", inside the breast"
        if self.reach is not None:
            a = self.reach.angles_deg()
            text += (
                f", reachable from {self.reach.n_reachable} of {len(self.reach.directions)} "
                f"directions (yaw {a['yaw_deg'][0]:.0f}..{a['yaw_deg'][1]:.0f}°, pitch "
                f"{a['pitch_deg'][0]:.0f}..{a['pitch_deg'][1]:.0f}°)"
            )
        return text

    def table(self):
        """The target in DCS, PCS and RBF (mm, rounded to 0.01) as a DataFrame."""
        import pandas as pd

        rows = {}
        for name, p in (
            ("DCS", self.target_dcs),
            ("PCS", self.target_pcs),
            ("RBF", self.target_rbf),
        ):
            rows[name] = [np.nan] * 3 if p is None else [float(v) for v in p]
        return pd.DataFrame(rows, index=["x_mm", "y_mm", "z_mm"]).T.round(2)

    def reachable_directions(self) -> np.ndarray:
        """(n, 3) the needle directions that reach the target (empty before a pick)."""
        if self.reach is None:
            return np.zeros((0, 3))
        return self.reach.directions[self.reach.reachable]


# ---------------------------------------------------------------------------- the widget


def interactive_backend() -> bool:
    """True when matplotlib draws on an interactive ipympl canvas (clicks work)."""
    import matplotlib

    backend = matplotlib.get_backend().lower()
    return "ipympl" in backend or "widget" in backend


class PickerWidget:
    """The ipywidgets shell of a ``TargetPicker``: three views with a crosshair, a slider per
    axis, typed coordinates with a frame, a status line.

    The status (an HTML widget with the CSS class ``sunram-picker-status``) says in text what
    the views show: the target and its reachability, each view's slice and crosshair (mm, in
    the view's DCS axes) and the target in DCS, PCS and RBF.

    ``widget`` is the ipywidgets box (a notebook displays the object itself). The handlers
    (``_on_slider``, ``_on_set``, ``_on_press``) only call the picker's methods; tests drive
    them without a browser.
    """

    def __init__(self, picker: TargetPicker, figsize=(11, 3.8)):
        import ipywidgets as w
        import matplotlib.pyplot as plt

        self.picker = picker
        shape = picker.volume.shape
        self.sliders = [
            w.IntSlider(
                value=picker.index[a],
                min=0,
                max=shape[a] - 1,
                description=f"{'kij'[a]} ({plane})",
                continuous_update=False,
            )
            for a, plane in enumerate(("yz", "xz", "xy"))
        ]
        for s in self.sliders:
            s.observe(self._on_slider, names="value")
        self.coords = [w.FloatText(description=c, layout=w.Layout(width="150px")) for c in "xyz"]
        self.frame = w.Dropdown(options=list(FRAMES), value="RBF", layout=w.Layout(width="90px"))
        self.button = w.Button(description="Set target")
        self.button.on_click(self._on_set)
        self.status = w.HTML()
        self.status.add_class("sunram-picker-status")
        self.interactive = interactive_backend()
        if self.interactive:  # an ipympl canvas: a pyplot figure
            with plt.ioff():
                self.fig = plt.figure(figsize=figsize)
        else:  # a bare Figure, drawn only into the Output (inline would show it twice)
            from matplotlib.figure import Figure

            self.fig = Figure(figsize=figsize)
        axes = self.fig.subplots(1, 3)
        self.axes = dict(zip(PLANES, axes, strict=True))
        self.output = w.Output()
        if self.interactive:
            self.fig.canvas.mpl_connect("button_press_event", self._on_press)
            canvas = self.fig.canvas
        else:
            canvas = self.output
        self.widget = w.VBox(
            [
                canvas,
                w.HBox(self.sliders),
                w.HBox([*self.coords, self.frame, self.button]),
                self.status,
            ]
        )
        picker.observe(self._refresh)
        self._refresh(picker)

    def _ipython_display_(self):
        from IPython.display import display

        display(self.widget)

    # handlers
    def _on_slider(self, change) -> None:
        k, i, j = (s.value for s in self.sliders)
        if (k, i, j) != self.picker.index:
            self.picker.set_index(k, i, j)

    def _on_set(self, _button=None) -> None:
        self.picker.set_target([c.value for c in self.coords], self.frame.value)

    def _on_press(self, event) -> None:
        for plane, ax in self.axes.items():
            if event.inaxes is ax and event.xdata is not None:
                self.picker.click(plane, event.xdata, event.ydata)
                return

    # drawing
    def _refresh(self, picker: TargetPicker) -> None:
        from ..figures import mpr_target

        for s, v in zip(self.sliders, picker.index, strict=True):
            if s.value != v:
                s.unobserve(self._on_slider, names="value")
                s.value = v
                s.observe(self._on_slider, names="value")
        views = picker.views()
        mpr_target(
            views,
            picker.target_dcs,
            axes=list(self.axes.values()),
            titles={p: picker.plane_name(p) for p in PLANES},
        )
        colour = "#b00" if picker.error else ("#060" if picker.reachable else "#444")
        frames_html = picker.table().to_html() if picker.target_dcs is not None else ""
        crosshairs = "".join(
            f"<li>{picker.plane_name(p)}, slice {views[p].slice_index}: crosshair at "
            + ", ".join(
                f"{label.split()[0]} = {v:.2f}"
                for label, v in zip(views[p].axis_labels, views[p].crosshair_mm, strict=True)
            )
            + " mm</li>"
            for p in PLANES
        )
        self.status.value = (
            f"<span style='color:{colour}'>{picker.status}</span>"
            f"<div>crosshair voxel (k, i, j) = {picker.index}</div><ul>{crosshairs}</ul>"
            f"{frames_html}"
        )
        if picker.target_rbf is not None and picker.error is None:
            shown = {"RBF": picker.target_rbf, "DCS": picker.target_dcs, "PCS": picker.target_pcs}
            for c, v in zip(self.coords, shown[self.frame.value], strict=True):
                c.value = round(float(v), 2)
        if self.interactive:
            self.fig.canvas.draw_idle()
        else:
            from IPython.display import display

            self.output.clear_output(wait=True)
            with self.output:
                display(self.fig)
