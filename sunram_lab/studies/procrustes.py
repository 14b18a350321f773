"""Experiment III-3 (Table IV): Procrustes residuals per marker and trial, ANOVA and Tukey HSD.

The markers table comes from ``marker_detection.evaluate_scans`` (one row per marker and scan,
with the fitted RBF position and the residual); ``table_iv`` lays it out as Table IV and
``residual_anova`` reruns III-3's one-way ANOVA and Tukey test.

What the numbers say beside the thesis (``report.Comparison`` lists, with their verdicts and
reasons): ``table_iv_comparisons`` (the clean residual), ``anova_comparisons`` (the clean
ANOVA) and ``printed_values_comparisons`` (III-3's tests and Table IV's SD row recomputed from
the thesis's own printed values). ``ProcrustesSettings`` is the experiment's settings: the
trials it runs, those Table IV prints and the significance level of the pair tests.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
from scipy import stats

from .. import thesis
from ..report import Comparison
from ..robot.model import SUNRAM7
from .marker_detection import CLEAN_TWIN_REASON, marker_names_or_default

__all__ = [
    "ProcrustesSettings",
    "table_iv",
    "residual_anova",
    "anova_from_summary",
    "printed_table_iv_checks",
    "tukey_p",
    "significant_pairs",
    "table_iv_comparisons",
    "anova_comparisons",
    "printed_values_comparisons",
]


@dataclasses.dataclass(frozen=True)
class ProcrustesSettings:
    """III-3's experiment (notebook 03; defaults: the thesis's).

    Attributes
    ----------
    trials : the trials whose residuals are analysed (``world.datasets.load_recipes`` name):
        Table IV's 15.
    printed_trials : the trials Table IV prints (1, 2, 3, 14 and 15), as ``table_iv``'s columns.
    alpha : the significance level of III-3's ANOVA and Tukey pairs.
    """

    trials: str = "table_iv_trials"
    printed_trials: tuple = ("trial_01", "trial_02", "trial_03", "trial_14", "trial_15")
    alpha: float = 0.05

    def __post_init__(self):
        object.__setattr__(self, "printed_trials", tuple(self.printed_trials))


def table_iv(
    markers,
    markers_rbf_mm=None,
    marker_names=None,
    settings: ProcrustesSettings = ProcrustesSettings(),  # noqa: B008 (frozen)
):
    """Table IV's layout: fitted RBF x, y, z per marker and trial, GT, AAT and AAM.

    Rows (marker, axis) in ``marker_names`` order, then ("AAM", "error (mm)") and ("AAM",
    "SD (mm)"); columns "GT (mm)", ``settings.printed_trials``, "AAT (mm)" and "SD AAT (mm)"
    (the residual per marker over all trials). AAM is the residual per trial over the markers;
    the AAM row's AAT cells hold the mean and SD over every marker and trial.
    """
    names = marker_names_or_default(marker_names)
    if markers_rbf_mm is None:
        markers_rbf_mm = SUNRAM7.markers_rbf_mm
    gt = pd.DataFrame(np.asarray(markers_rbf_mm), index=names, columns=["x", "y", "z"])
    printed = list(settings.printed_trials)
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


def significant_pairs(
    pairs: pd.DataFrame,
    settings: ProcrustesSettings = ProcrustesSettings(),  # noqa: B008 (frozen)
) -> pd.DataFrame:
    """The rows of a ``residual_anova`` / ``anova_from_summary`` pair table whose Tukey HSD p
    is below ``settings.alpha``."""
    return pairs[pairs["p (Tukey HSD)"] < settings.alpha]


# -- what the numbers say beside the thesis --------------------------------------------------


def table_iv_comparisons(markers) -> list:
    """The clean trials' Procrustes residual beside Table IV's overall mean.

    Parameters
    ----------
    markers : ``marker_detection.evaluate_scans``' marker table (column ``residual_mm``).

    Returns
    -------
    comparisons : list of ``report.Comparison`` (the thesis calls this residual "TRE"; it is
        an FRE over the fitted markers).
    """
    return [
        Comparison(
            "clean: Procrustes residual over all markers and trials ('TRE' in the thesis, an FRE)",
            thesis.value("calib_tre_mean"),
            markers.residual_mm.mean(),
            "mm",
            "Table IV, III-3",
            verdict="not reproducible",
            reason=CLEAN_TWIN_REASON,
        ),
    ]


def anova_comparisons(anova) -> list:
    """The clean trials' one-way ANOVA across markers beside III-3's p.

    Parameters
    ----------
    anova : the first result of ``residual_anova`` (``pvalue``).

    Returns
    -------
    comparisons : list of ``report.Comparison``.
    """
    return [
        Comparison(
            "clean: one-way ANOVA p across markers",
            thesis.value("calib_anova_p"),
            anova.pvalue,
            "p",
            "III-3",
            verdict="not reproducible",
            reason="the clean twin has no marker-specific bias; the printed per-marker values "
            "do not give the printed p either (below)",
        ),
    ]


def _per_marker(table: pd.DataFrame) -> pd.DataFrame:
    """Table III as printed (``thesis.load("table_iii")``, or indexed by marker), its markers
    only."""
    if "marker" in table.columns:
        table = table.set_index("marker")
    return table.drop("all", errors="ignore")


def printed_values_comparisons(table_iv_printed: pd.DataFrame, table_iii_printed) -> list:
    """III-3's ANOVA and Tukey test, and Table IV's SD row, recomputed from printed values.

    The ANOVA and Tukey p come from the per-marker means and SDs (``anova_from_summary``, n =
    the thesis's number of trials) of Table IV's AAT and of Table III; the SD row check is
    ``printed_table_iv_checks``' largest |printed − population SD of the signed axis errors|.

    Parameters
    ----------
    table_iv_printed : ``thesis.load("table_iv")``.
    table_iii_printed : ``thesis.load("table_iii")`` (or it indexed by marker, "all" dropped).

    Returns
    -------
    comparisons : list of ``report.Comparison``.
    """
    t4 = table_iv_printed
    aat = t4[t4.marker != "AAM"].groupby("marker", sort=False)[["aat_mean_mm", "aat_sd_mm"]].first()
    n_trials = int(thesis.value("calib_n_trials"))
    _, p_iv, pairs_iv = anova_from_summary(
        aat.aat_mean_mm, aat.aat_sd_mm, n_trials, list(aat.index)
    )
    t3 = _per_marker(table_iii_printed)
    _, p_iii, _ = anova_from_summary(t3.mean_mm, t3.sd_mm, n_trials, list(t3.index))
    checks = printed_table_iv_checks(t4)
    sd_miss = (checks["AAM SD, printed"] - checks["population SD of signed axis errors"]).abs()
    return [
        Comparison(
            "ANOVA p recomputed from Table IV's printed per-marker residuals",
            thesis.value("calib_anova_p"),
            p_iv,
            "p",
            "III-3, Table IV",
            verdict="not reproducible",
            reason="the printed per-marker means and SDs (n = 15) give this p, not the printed one",
        ),
        Comparison(
            "Tukey blue-red p recomputed from Table IV's printed per-marker residuals",
            thesis.value("calib_tukey_blue_red_p"),
            tukey_p(pairs_iv, "blue", "red"),
            "p",
            "III-3, Table IV",
            verdict="not reproducible",
            reason="blue (0.69 mm) and red (0.70 mm) hardly differ in the printed AAT",
        ),
        Comparison(
            "ANOVA p recomputed from Table III's printed per-marker errors",
            thesis.value("calib_anova_p"),
            p_iii,
            "p",
            "III-3, Table III",
            verdict="not reproducible",
            reason="nor do Table III's per-marker means and SDs give the printed p",
        ),
        Comparison(
            "Table IV SD row, max |printed - population SD of the signed axis errors|",
            None,
            sd_miss.max(),
            "mm",
            "Table IV",
            verdict="consistent by construction",
            tolerance=(0.0, 0.01),
            reason="the reading that gives the SD row; the SD of the six marker errors gives "
            "0.19-0.39 mm",
        ),
    ]
