"""The kinematics checked against the thesis's printed numbers (II-B, Table I and V, III-5).

Two checks of eq. 1-9 against what the thesis prints, each returning its table and its
``report.Comparison`` list (verdicts and reasons live here, the notebook only records them):

- ``table_v_forward_kinematics``: FK of Table V's 15 published step vectors beside the
  end-effector positions it prints, with the fitted step sizes and with Table I's two-digit ones.
  One row contradicts itself (trial 4, grid: its printed z = 28.39 mm, but its own printed error
  of 0.04 mm from z = 28.33 mm needs z ≈ 28.29 mm, which FK of its steps gives): it is flagged,
  not hidden in a wider tolerance.
- ``iii5_inverse_kinematics``: the geometric IK (eq. 8-9) of III-5's target and direction, and the
  optimal step vector (II-E) for it, beside the joints III-5 prints. Reading (b), the discretised
  pose, rounds to every printed value; the continuous IK matches them only truncated.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from .. import thesis
from ..report import Comparison
from ..robot.discretise import optimal_steps
from ..robot.kinematics import forward, inverse
from ..robot.model import SUNRAM7, SUNRAM7_TABLE_I, RobotModel

__all__ = [
    "KinematicsSettings",
    "table_i",
    "table_v_forward_kinematics",
    "InverseKinematicsCheck",
    "iii5_inverse_kinematics",
]

#: Table V's row whose printed z contradicts its own printed error (module docstring)
INCONSISTENT_ROW = (4, "grid")


@dataclasses.dataclass(frozen=True)
class KinematicsSettings:
    """The checks' settings (defaults: the thesis's).

    Attributes
    ----------
    discretise_angle_deg : orientation tolerance of III-5's discretised pose (II-E), deg.
    fitted_tolerance_mm : the fitted step sizes' FK miss bound on Table V's consistent rows, mm.
    """

    discretise_angle_deg: float = 2.0
    fitted_tolerance_mm: float = 0.01


def table_i(model: RobotModel = SUNRAM7, table_i_model: RobotModel = SUNRAM7_TABLE_I):
    """Table I beside the model: joint types, limits and step sizes (printed, fitted to
    Table V's positions, and Table I's own)."""
    ours = model.describe()
    published = thesis.load("table_i").set_index("joint")
    return pd.DataFrame(
        {
            "type": ours["type"],
            "limits (thesis)": [
                f"[{a:g}, {b:g}]"
                for a, b in zip(published["lower"], published["upper"], strict=True)
            ],
            "limits (ours)": [
                f"[{a:g}, {b:g}]"
                for a, b in zip(ours["lower"].round(6), ours["upper"].round(6), strict=True)
            ],
            "step (thesis)": published["step_size"],
            "step (ours, fitted)": ours["step_size"].round(6),
            "step (ours, Table I)": table_i_model.describe()["step_size"].round(6),
        }
    )


def table_v_forward_kinematics(
    model: RobotModel = SUNRAM7,
    table_i_model: RobotModel = SUNRAM7_TABLE_I,
    settings: KinematicsSettings = KinematicsSettings(),  # noqa: B008 (frozen)
):
    """FK of Table V's step counts beside its printed positions.

    Returns
    -------
    table : one row per Table V trial and method (steps, printed and our positions, the
        largest coordinate miss with the fitted and with Table I's step sizes, the error to the
        target printed and ours); column ``consistent`` is False on ``INCONSISTENT_ROW``.
    summary : pandas Series of the three largest misses (consistent rows, the inconsistent
        row, Table I's step sizes), mm.
    comparisons : list of ``report.Comparison``.
    """
    t5 = thesis.load("table_v")
    steps = t5[["s1", "s2", "s3", "s4", "s5"]].to_numpy()
    printed = t5[["ee_x_mm", "ee_y_mm", "ee_z_mm"]].to_numpy()
    target = t5[["target_x_mm", "target_y_mm", "target_z_mm"]].to_numpy()
    tip_fit, _ = forward(model.q_from_steps(steps), model)
    tip_t1, _ = forward(table_i_model.q_from_steps(steps), table_i_model)
    table = pd.DataFrame(
        {
            "trial": t5["trial"],
            "method": t5["method"],
            "steps": [tuple(s) for s in steps],
            "thesis x, y, z (mm)": [tuple(p) for p in printed],
            "ours x, y, z (mm)": [tuple(np.round(p, 2)) for p in tip_fit],
            "max |Δ| fitted (mm)": np.abs(tip_fit - printed).max(axis=1).round(3),
            "max |Δ| Table I (mm)": np.abs(tip_t1 - printed).max(axis=1).round(3),
            "error thesis (mm)": t5["error_mm"],
            "error ours (mm)": np.linalg.norm(tip_fit - target, axis=1).round(2),
        }
    )
    table["consistent"] = ~(
        (table["trial"] == INCONSISTENT_ROW[0]) & (table["method"] == INCONSISTENT_ROW[1])
    )
    ok = table["consistent"]
    summary = pd.Series(
        {
            "max miss, fitted step sizes, consistent rows (mm)": table.loc[
                ok, "max |Δ| fitted (mm)"
            ].max(),
            "miss of trial 4 grid (printed z inconsistent) (mm)": table.loc[
                ~ok, "max |Δ| fitted (mm)"
            ].max(),
            "max miss, Table I step sizes (mm)": table["max |Δ| Table I (mm)"].max(),
        }
    )
    comparisons = [
        Comparison(
            "Table V positions, max FK miss with fitted step sizes",
            None,
            summary.iloc[0],
            "mm",
            "Table V",
            f"{int(ok.sum())} consistent rows",
            verdict="consistent by construction",
            tolerance=(0.0, settings.fitted_tolerance_mm),
            reason=f"step sizes fitted to Table V's positions ({int(ok.sum())} consistent rows)",
        ),
        Comparison(
            "Table V positions, max FK miss with Table I step sizes",
            None,
            summary.iloc[2],
            "mm",
            "Table V / Table I",
            verdict="documented deviation",
            reason="Table I prints step sizes to two digits: the rounding alone misses Table V "
            f"by {summary.iloc[2]:.2f} mm",
        ),
    ]
    return table, summary, comparisons


@dataclasses.dataclass(frozen=True, eq=False)
class InverseKinematicsCheck:
    """III-5's joints through our IK (``iii5_inverse_kinematics``).

    Attributes
    ----------
    table : pandas DataFrame, one row per joint: the thesis's printed value, our IK, our IK
        truncated to the printed digits, the discretised pose and it rounded.
    tip, direction : (3,) III-5's printed target (RBF mm) and needle direction.
    q_ik : (5,) our continuous IK.
    discretised : the ``optimal_steps`` result.
    tip_error_mm, direction_error : FK of ``q_ik`` back to the target and direction (unit).
    comparisons : list of ``report.Comparison``.
    """

    table: pd.DataFrame
    tip: np.ndarray
    direction: np.ndarray
    q_ik: np.ndarray
    discretised: object
    tip_error_mm: float
    direction_error: float
    comparisons: list


def iii5_inverse_kinematics(
    model: RobotModel = SUNRAM7,
    settings: KinematicsSettings = KinematicsSettings(),  # noqa: B008 (frozen)
) -> InverseKinematicsCheck:
    """III-5's planned joints through the geometric IK and through the optimal step vector."""
    r = thesis.results()["value"]
    tip = np.array([r["path_target_x"], r["path_target_y"], r["path_target_z"]])
    direction = np.array([r["path_direction_x"], r["path_direction_y"], r["path_direction_z"]])
    q_published = np.array([r["path_q1"], r["path_q2"], r["path_q3"], r["path_q4"], r["path_d5"]])
    q_ik = inverse(tip, direction, model)
    tip_back, dir_back = forward(q_ik, model)
    discretised = optimal_steps(tip, direction, settings.discretise_angle_deg, model)
    table = pd.DataFrame(
        {
            "thesis": q_published,
            "ours, IK": q_ik.round(4),
            "ours, IK truncated": np.r_[np.trunc(q_ik[:4] * 100) / 100, np.round(q_ik[4], 2)],
            "ours, discretised": discretised.q.round(4),
            "ours, discretised rounded": discretised.q.round(2),
        },
        index=["J1 (rad)", "J2 (rad)", "J3 (rad)", "J4 (rad)", "J5 (mm)"],
    )
    comparisons = []
    for name, th, ou, od in zip(table.index, q_published, q_ik, discretised.q, strict=True):
        unit = name[4:-1]
        comparisons += [
            Comparison(
                f"III-5 IK {name[:2]}",
                th,
                ou,
                unit,
                "III-5",
                verdict="documented deviation",
                reason="the printed joints are the discretised pose: the continuous IK matches "
                "them only truncated",
            ),
            Comparison(
                f"III-5 discretised {name[:2]}",
                th,
                od,
                unit,
                "III-5",
                f"optimal steps, {settings.discretise_angle_deg:g}°",
                verdict="reproduced",
                tolerance=0.005 if unit == "rad" else 0.01,  # the printed precision
                reason="the optimal step vector for III-5's target rounds to the printed joints",
            ),
        ]
    return InverseKinematicsCheck(
        table,
        tip,
        direction,
        q_ik,
        discretised,
        float(np.linalg.norm(tip_back - tip)),
        float(np.linalg.norm(dir_back - direction / np.linalg.norm(direction))),
        comparisons,
    )
