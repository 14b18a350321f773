"""One function per thesis figure; notebooks call these and nothing else draws.

Every function takes an optional matplotlib ``ax`` (3D where the figure is 3D) and returns
the figure, so a notebook can save it through ``Report.figure``.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from .robot.kinematics import joint_points
from .robot.model import SUNRAM7, RobotModel
from .robot.workspace import VoxelGrid

__all__ = ["workspace_scatter", "fig9_monte_carlo_workspace", "fig10_ik_workspace", "robot_chain"]

#: Display colours of the six markers (Table III, Fig. 6).
MARKER_COLOURS = {
    "red": "tab:red",
    "green": "tab:green",
    "blue": "tab:blue",
    "yellow": "gold",
    "purple": "tab:purple",
    "cyan": "tab:cyan",
}


def _axes3d(ax):
    if ax is None:
        fig = plt.figure(figsize=(7.5, 6))
        ax = fig.add_subplot(projection="3d")
    return ax.figure, ax


def workspace_scatter(
    grid: VoxelGrid,
    threshold: float = 0.4,
    ax=None,
    title: str = "",
    transparent_alpha: float = 0.04,
    markers: bool = True,
    model: RobotModel = SUNRAM7,
):
    """Voxel centres in RBF coloured by quality; opaque at or above ``threshold`` (III-1)."""
    fig, ax = _axes3d(ax)
    c = grid.centres_mm
    opaque = grid.quality >= threshold
    norm = plt.Normalize(0.0, 1.0)
    ax.scatter(
        *c[~opaque].T,
        c=grid.quality[~opaque],
        cmap="viridis",
        norm=norm,
        s=6,
        alpha=transparent_alpha,
        linewidths=0,
    )
    sc = ax.scatter(
        *c[opaque].T,
        c=grid.quality[opaque],
        cmap="viridis",
        norm=norm,
        s=10,
        alpha=0.9,
        linewidths=0,
    )
    if markers:
        for name, p in zip(model.marker_names, model.markers_rbf_mm, strict=True):
            ax.scatter(*p, color=MARKER_COLOURS.get(name, "k"), s=60, edgecolors="k")
    fig.colorbar(sc, ax=ax, shrink=0.6, label="normalised quality")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(title or grid.name)
    ax.set_box_aspect(np.ptp(c, axis=0) + 1e-9)
    return fig


def fig9_monte_carlo_workspace(grid: VoxelGrid, threshold: float = 0.4, ax=None):
    """Fig. 9: the Monte Carlo workspace, colour = normalised std of the insertion angles."""
    return workspace_scatter(
        grid, threshold, ax, title=f"Fig. 9: Monte Carlo workspace ({len(grid)} voxels)"
    )


def fig10_ik_workspace(grid: VoxelGrid, threshold: float = 0.4, ax=None):
    """Fig. 10: the IK workspace, colour = normalised count of reachable directions."""
    return workspace_scatter(
        grid, threshold, ax, title=f"Fig. 10: IK workspace ({len(grid)} voxels)"
    )


def robot_chain(
    q, model: RobotModel = SUNRAM7, ax=None, markers: bool = True, label: str = "", color: str = "k"
):
    """A 3D view of the kinematic chain at ``q`` (a surrogate of Fig. 1/5) with the markers."""
    fig, ax = _axes3d(ax)
    pts = joint_points(q, model)
    chain = np.vstack([[0.0, 0.0, 0.0], pts])
    ax.plot(*chain.T, "-o", color=color, label=label or "kinematic chain", ms=4)
    ax.scatter(*pts[-1], color="red", s=40, label="needle tip")
    for n, p in enumerate(pts[:4]):
        ax.text(*p, f" J{n + 1}", fontsize=8)
    if markers:
        for name, p in zip(model.marker_names, model.markers_rbf_mm, strict=True):
            ax.scatter(*p, color=MARKER_COLOURS.get(name, "k"), s=60, edgecolors="k")
            ax.text(*p, f" {name}", fontsize=7)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    allp = np.vstack([chain, model.markers_rbf_mm]) if markers else chain
    ax.set_box_aspect(np.ptp(allp, axis=0) + 1.0)
    ax.legend(loc="upper left", fontsize=8)
    return fig
