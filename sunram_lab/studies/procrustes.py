"""Experiment III-3 (Table IV): Procrustes residuals per marker and trial, ANOVA and Tukey HSD.

The markers table comes from ``marker_detection.evaluate_scans`` (one row per marker and scan,
with the fitted RBF position and the residual); ``table_iv`` lays it out as Table IV and
``residual_anova`` reruns III-3's one-way ANOVA and Tukey test.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

from ..robot.model import SUNRAM7
from .marker_detection import marker_names_or_default

__all__ = [
    "table_iv",
    "residual_anova",
    "anova_from_summary",
    "printed_table_iv_checks",
    "tukey_p",
]


def table_iv(markers, printed_trials, markers_rbf_mm=None, marker_names=None):
    """Table IV's layout: fitted RBF x, y, z per marker and trial, GT, AAT and AAM.

    Rows (marker, axis) in ``marker_names`` order, then ("AAM", "error (mm)") and ("AAM",
    "SD (mm)"); columns "GT (mm)", the ``printed_trials``, "AAT (mm)" and "SD AAT (mm)" (the
    residual per marker over all trials). AAM is the residual per trial over the markers;
    the AAM row's AAT cells hold the mean and SD over every marker and trial.
    """
    names = marker_names_or_default(marker_names)
    if markers_rbf_mm is None:
        markers_rbf_mm = SUNRAM7.markers_rbf_mm
    gt = pd.DataFrame(np.asarray(markers_rbf_mm), index=names, columns=["x", "y", "z"])
    printed = list(printed_trials)
    index = pd.MultiIndex.from_product([names, ["x", "y", "z"]], names=["marker", "axis"])
    by = markers.set_index(["scan", "marker"])
    table = pd.DataFrame(index=index, columns=["GT (mm)", *printed], dtype=float)
    table.columns.name = "scan"
    for m, a in index:
        table.loc[(m, a), "GT (mm)"] = gt.loc[m, a]
        for trial in printed:
            table.loc[(m, a), trial] = by.loc[(trial, m), f"rbf_{a}_mm"]
    aat = markers.groupby("marker").residual_mm.agg(["mean", "std"])
    table["AAT (mm)"] = [aat.loc[m, "mean"] for m, _ in index]
    table["SD AAT (mm)"] = [aat.loc[m, "std"] for m, _ in index]
    aam = markers.groupby("scan").residual_mm.agg(["mean", "std"])
    table.loc[("AAM", "error (mm)"), printed] = aam.loc[printed, "mean"].values
    table.loc[("AAM", "SD (mm)"), printed] = aam.loc[printed, "std"].values
    table.loc[("AAM", "error (mm)"), ["AAT (mm)", "SD AAT (mm)"]] = [
        markers.residual_mm.mean(),
        markers.residual_mm.std(),
    ]
    return table


def residual_anova(markers, marker_names=None):
    """III-3's one-way ANOVA of the residuals across markers and Tukey's HSD (scipy.stats).

    The groups are taken in ``marker_names`` order (default SUNRAM7's), so the pair labels
    match the groups whatever order the rows come in; markers not found (NaN residuals)
    are left out of their group. Returns (anova, pairs): scipy's ``F_onewayResult`` and a
    DataFrame with columns "marker a", "marker b", "p (Tukey HSD)", one row per pair.
    """

    names = marker_names_or_default(marker_names)
    groups = [
        markers.residual_mm[(markers.marker == n) & markers.residual_mm.notna()].to_numpy()
        for n in names
    ]
    anova = stats.f_oneway(*groups)
    tukey = stats.tukey_hsd(*groups)
    k = len(names)
    pairs = pd.DataFrame(
        [(names[a], names[b], tukey.pvalue[a, b]) for a in range(k) for b in range(a + 1, k)],
        columns=["marker a", "marker b", "p (Tukey HSD)"],
    )
    return anova, pairs


def anova_from_summary(means, sds, n: int, names=None):
    """One-way ANOVA and Tukey HSD from per-group means, SDs and a common group size ``n``.

    What III-3's tests give when recomputed from the per-marker values the thesis prints
    (Table IV's AAT mean and SD per marker over 15 trials, or Table III's): F = MSB / MSW with
    MSB = n Σ (m_i − m̄)² / (k − 1), MSW = Σ (n − 1) s_i² / (N − k); Tukey's q for each pair
    |m_a − m_b| / sqrt(MSW / n) against the studentized range (k, N − k).

    Returns (F, p, pairs): pairs a DataFrame "marker a", "marker b", "p (Tukey HSD)".
    """
    m = np.asarray(means, float)
    s = np.asarray(sds, float)
    k = len(m)
    names = marker_names_or_default(names)
    msb = n * np.sum((m - m.mean()) ** 2) / (k - 1)
    msw = np.sum((n - 1) * s**2) / (n * k - k)
    f = msb / msw
    p = float(stats.f.sf(f, k - 1, n * k - k))
    rows = []
    for a in range(k):
        for b in range(a + 1, k):
            q = abs(m[a] - m[b]) / np.sqrt(msw / n)
            rows.append((names[a], names[b], float(stats.studentized_range.sf(q, k, n * k - k))))
    return float(f), p, pd.DataFrame(rows, columns=["marker a", "marker b", "p (Tukey HSD)"])


def printed_table_iv_checks(table_iv_printed: pd.DataFrame) -> pd.DataFrame:
    """Table IV's AAM rows recomputed from its own printed positions, per printed trial.

    Columns: the printed AAM mean and SD; the mean of the six markers' errors |fitted − GT|
    (matches the printed mean); their sample SD (does not match the printed SD); and the
    population SD of the 18 signed per-axis differences, the reading that gives the printed
    SD row within its rounding.
    """
    t = table_iv_printed
    markers = t[t["marker"] != "AAM"]
    aam = t[t["marker"] == "AAM"].set_index("axis")
    trials = [c for c in t.columns if c.startswith("trial_")]
    rows = []
    for trial in trials:
        signed = (markers[trial] - markers["gt_mm"]).to_numpy(float)
        per_marker = np.linalg.norm(signed.reshape(-1, 3), axis=1)
        rows.append(
            {
                "trial": trial,
                "AAM mean, printed": float(aam.loc["error_mean_mm", trial]),
                "mean of marker errors": per_marker.mean(),
                "AAM SD, printed": float(aam.loc["error_sd_mm", trial]),
                "SD of marker errors": per_marker.std(ddof=1),
                "population SD of signed axis errors": signed.std(ddof=0),
            }
        )
    return pd.DataFrame(rows).set_index("trial")


def tukey_p(pairs: pd.DataFrame, a: str, b: str) -> float:
    """Tukey HSD p of the pair (a, b) from a ``residual_anova`` / ``anova_from_summary`` table."""
    hit = pairs[
        ((pairs["marker a"] == a) & (pairs["marker b"] == b))
        | ((pairs["marker a"] == b) & (pairs["marker b"] == a))
    ]
    if len(hit) != 1:
        raise KeyError(
            f"no pair ({a}, {b}) in the table; markers: {sorted(set(pairs['marker a']))}"
        )
    return float(hit["p (Tukey HSD)"].iloc[0])
