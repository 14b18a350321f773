"""The Sunram 7 as data (Table I, eq. 7), loaded from the shipped ``data/robot/sunram7.json``.

``RobotModel`` is frozen: twists, joint limits, step sizes, ``p_EE`` and the home pose.
Joint configurations are ``q = (θ1, θ2, θ3, θ4, d5)`` in rad/mm; step vectors are integers.
``q_from_steps`` / ``steps_from_q`` are the one place that converts between them.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

__all__ = ["RobotModel", "load_model", "SUNRAM7", "SUNRAM7_TABLE_I", "MODEL_PATH"]

from ..data import data_file

#: the shipped model file (package data, so an installed wheel has it)
MODEL_PATH = data_file("robot", "sunram7.json")


def _readonly(values) -> np.ndarray:
    arr = np.array(values, dtype=float)
    arr.setflags(write=False)
    return arr


def _readonly_bool(values) -> np.ndarray:
    arr = np.array(values, dtype=bool)
    arr.setflags(write=False)
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class RobotModel:
    """Kinematic model of the Sunram 7.

    Attributes
    ----------
    axes : (5, 3) unit joint axes ω_i (revolute) or v_i (prismatic) in RBF (Table I).
    points_mm : (5, 3) a point on each revolute axis in RBF, mm (row 5 unused, zeros).
    revolute : (5,) bool, True for J1-J4.
    lower, upper : (5,) joint limits, rad for J1-J4 and mm for J5.
    step_size : (5,) one step of each joint, rad / mm.
    p_ee_mm : (3,) tip position at q = 0 (eq. 7), RBF mm.
    home_q : (5,) the known zero configuration Q = (0, 0, 0, 0, -100 mm) (II-D.3).
    marker_names : the six base-plate markers' colours (Table III order).
    markers_rbf_mm : (6, 3) their ground-truth centres in RBF, mm (Table IV, GT).
    marker_diameter_mm : marker diameter (II-C.1: Ø10 mm).
    step_size_source : provenance of the step sizes.
    """

    name: str
    axes: np.ndarray
    points_mm: np.ndarray
    revolute: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    step_size: np.ndarray
    p_ee_mm: np.ndarray
    home_q: np.ndarray
    marker_names: tuple = ()
    markers_rbf_mm: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    marker_diameter_mm: float = 10.0
    step_size_source: str = ""

    @property
    def n_joints(self) -> int:
        return len(self.lower)

    @property
    def twists(self) -> np.ndarray:
        """(5, 6) twists ξ_i = (v_i, ω_i): eq. 2 for revolute (v = −ω × q), eq. 3 for prismatic."""
        out = np.zeros((5, 6))
        for i in range(5):
            if self.revolute[i]:
                out[i, :3] = -np.cross(self.axes[i], self.points_mm[i])
                out[i, 3:] = self.axes[i]
            else:
                out[i, :3] = self.axes[i]
        return out

    def with_step_sizes(self, step_size, source: str) -> RobotModel:
        """A copy with other step sizes (rad/mm), e.g. Table I's rounded ones."""
        return dataclasses.replace(self, step_size=_readonly(step_size), step_size_source=source)

    def q_from_steps(self, steps) -> np.ndarray:
        """Joint configuration (..., 5) rad/mm of integer step vectors (..., 5)."""
        steps = np.asarray(steps)
        if steps.shape[-1:] != (5,):
            raise ValueError(f"steps: expected shape (..., 5), got {steps.shape}")
        if not np.all(np.equal(np.mod(steps, 1), 0)):
            raise ValueError("steps: expected integers (one step per pneumatic stepper pulse)")
        return steps.astype(float) * self.step_size

    def steps_from_q(self, q) -> np.ndarray:
        """Nearest integer step vector (..., 5) of q (..., 5) rad/mm (plain rounding)."""
        q = np.asarray(q, dtype=float)
        if q.shape[-1:] != (5,):
            raise ValueError(f"q: expected shape (..., 5), got {q.shape}")
        return np.rint(q / self.step_size).astype(np.int64)

    def exact_steps(self, q) -> np.ndarray:
        """Continuous (real-valued) step counts of q, before any discretisation."""
        return np.asarray(q, dtype=float) / self.step_size

    def within_limits(self, q, tol: float = 1e-9) -> np.ndarray:
        """Boolean (...) mask: every joint of q (..., 5) within [lower, upper] (+ tol)."""
        q = np.asarray(q, dtype=float)
        return np.all((q >= self.lower - tol) & (q <= self.upper + tol), axis=-1)

    def limit_violation(self, joint: int, value: float) -> str:
        """'J4 = 61.10° outside [0, 50]°': a joint value (rad/mm) beside its limits, in the
        units of Table I; the one wording of every joint-limit error."""
        lo, hi = self.lower[joint], self.upper[joint]
        if self.revolute[joint]:
            value, lo, hi = np.degrees([value, lo, hi])
            unit = "°"
        else:
            unit = " mm"
        return f"J{joint + 1} = {value:.2f}{unit} outside [{lo:g}, {hi:g}]{unit}"

    @property
    def step_lower(self) -> np.ndarray:
        """Smallest integer step count of each joint inside the limits."""
        return np.ceil(self.lower / self.step_size - 1e-9).astype(np.int64)

    @property
    def step_upper(self) -> np.ndarray:
        """Largest integer step count of each joint inside the limits."""
        return np.floor(self.upper / self.step_size + 1e-9).astype(np.int64)

    def describe(self):
        """Table I as a pandas DataFrame (degrees and mm, as printed in the thesis)."""
        import pandas as pd

        rows = []
        names = ["J1", "J2", "J3", "J4", "J5"]
        for i in range(5):
            scale = np.degrees(1.0) if self.revolute[i] else 1.0
            rows.append(
                {
                    "joint": names[i],
                    "type": "revolute (°)" if self.revolute[i] else "prismatic (mm)",
                    "lower": self.lower[i] * scale,
                    "upper": self.upper[i] * scale,
                    "axis": tuple(self.axes[i]),
                    "point_mm": tuple(self.points_mm[i]) if self.revolute[i] else None,
                    "step_size": self.step_size[i] * scale,
                }
            )
        return pd.DataFrame(rows).set_index("joint")


def load_model(path: str | Path | None = None, step_sizes: str | None = None) -> RobotModel:
    """Load a ``RobotModel`` from JSON (default: the Sunram 7 of Table I).

    ``step_sizes`` picks a named set from the file ("fitted", "table_i"); default: the file's
    ``default``.
    """
    path = MODEL_PATH if path is None else Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"robot model {path} not found; pass the path of a model JSON file "
            "(the shipped one is sunram_lab/data/robot/sunram7.json)"
        )
    data = json.loads(path.read_text())
    joints = data["joints"]
    if len(joints) != 5:
        raise ValueError(f"{path}: expected 5 joints, found {len(joints)}")
    revolute = np.array([j["type"] == "revolute" for j in joints])
    to_internal = np.where(revolute, np.pi / 180.0, 1.0)
    limits = np.array([j["limits"] for j in joints], dtype=float)
    name = step_sizes or data["step_sizes"]["default"]
    if name not in data["step_sizes"] or name == "default":
        choices = [k for k in data["step_sizes"] if k != "default"]
        raise ValueError(f"step_sizes: unknown set {name!r}; choose one of {choices}")
    steps = data["step_sizes"][name]
    axes = np.array([j["axis"] for j in joints], dtype=float)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    points = np.array([j["point_mm"] or [0, 0, 0] for j in joints], dtype=float)
    return RobotModel(
        name=data["name"],
        axes=_readonly(axes),
        points_mm=_readonly(points),
        revolute=_readonly_bool(revolute),
        lower=_readonly(limits[:, 0] * to_internal),
        upper=_readonly(limits[:, 1] * to_internal),
        step_size=_readonly(np.array(steps["values_deg_mm"]) * to_internal),
        p_ee_mm=_readonly(data["p_ee_mm"]),
        home_q=_readonly(np.array(data["home"]["q_deg_mm"], dtype=float) * to_internal),
        marker_names=tuple(data["markers"]["rbf_mm"]),
        markers_rbf_mm=_readonly(list(data["markers"]["rbf_mm"].values())),
        marker_diameter_mm=float(data["markers"]["diameter_mm"]),
        step_size_source=f"{name}: {steps['source']}",
    )


#: The Sunram 7 with the fitted step sizes (default everywhere).
SUNRAM7 = load_model()
#: The Sunram 7 with Table I's rounded step sizes, for comparison.
SUNRAM7_TABLE_I = load_model(step_sizes="table_i")
