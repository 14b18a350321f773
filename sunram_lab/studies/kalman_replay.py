"""Experiment III-6 (Table VI, Fig. 14): the needle filter replayed over a straight insertion.

The thesis inserted the needle straight in 10 mm stages (III-5's trial), segmented tip and base
at each stage, and ran the filter of eq. 25-31 two ways over the same measurements (II-G.6):

``"reorientation"`` (strategy a, Fig. 14a)
    every stage is a new re-insertion along the plan: ``x⁻ = x_planned``, ``P⁻ = C_w``.
``"insertion"`` (strategy b, Fig. 14b)
    the first stage as in a, then ``x⁻ = F x`` with a 10 mm advance (eq. 28-29).

Each estimate is scored against the needle seen in the 3-D evaluation scan: the orthogonal
distance of the estimated tip from that needle's line (mm) and the angle between the estimated
direction and the needle's (degrees). Table VI prints these per iteration.

The thesis does not publish its raw measurements. ``twin_measurements`` therefore builds a
measurement set with the published statistics (feed-forward 8.81 mm and 7.48°, segmentation
1.28 mm, a base jump at iteration 3; see its docstring for what is fitted and what is assumed),
and ``replay`` takes any measurement set as arrays, so a real or twin-rendered set drops in.

Findings (the tests pin them):

* **Direction reading of eq. 24.** Eq. 24 prints ``o = p_tip − p_base`` without normalising.
  With a unit measured direction the direction gain is ``0.0025 / 0.0525 = 0.048``, so the
  estimate keeps 95 % of the planned direction and its angle stays within a few tenths of a
  degree of the plan's 7.48° at every iteration (mean ≈ 7.1°), which cannot give Table VI's
  2.83-6.00°. Taken literally (``o`` in mm, as long as the inserted segment, the planned
  direction a unit vector) the measurement weighs 0.5-1.9 times the plan and the mean angles come
  out near Table VI's (see ``READINGS``). The literal reading (``"segment"``) is the default here;
  the filter's own ``measurement_from_segment`` normalises by default and takes
  ``normalise=False`` for this reading.
* **Table VI vs the text.** Table VI's insertion errors (1.46, 1.17, 0.76, 1.25 mm) average
  1.16 mm; the text says 1.15 mm. 1.15 is not a rounding of 1.16; all four of the text's means
  (1.11, 1.15 mm, 4.65°, 3.94°) are consistent with the unrounded per-iteration values averaged
  and then *truncated* to two decimals (``table_vi_means`` shows both).
* **Position error.** Over many seeded measurement sets the reorientation error averages
  ≈ 1.37 mm (the estimate keeps 1/11 of the plan's 8.81 mm offset plus 10/11 of the
  segmentation's 1.28 mm error); the thesis's 1.11 mm sits at about the 12th percentile of that
  distribution (``replay_ensemble``): a documented deviation of one measurement set, not a bias.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np
import pandas as pd
from scipy.optimize import brentq

from .. import frames, thesis
from ..errors import FeedbackError
from ..feedback.kalman import (
    GatingSettings,
    KalmanSettings,
    kalman_step,
    measurement_from_segment,
    normalised_direction,
)
from ..frames import angle_deg
from ..report import Comparison

__all__ = [
    "STRATEGIES",
    "READINGS",
    "ReplaySettings",
    "TwinMeasurementSettings",
    "MeasurementSet",
    "ReplayResult",
    "twin_measurements",
    "replay",
    "replay_set",
    "table_vi_means",
    "compare_table_vi",
    "measurement_set_comparisons",
    "table_vi_comparisons",
    "table_vi_text_comparisons",
    "GATING_BY_READING",
    "gating_comparison",
    "noise_sweep",
    "replay_ensemble",
    "orthogonal_distance_mm",
    "angle_deg",
]

STRATEGIES = ("reorientation", "insertion")
READINGS = ("segment", "unit")


@dataclasses.dataclass(frozen=True)
class ReplaySettings:
    """How the measurements are fed to the filter.

    Attributes
    ----------
    kalman : noise and gating (III-6's variances by default, gating off).
    direction_reading : ``"segment"`` (eq. 24 literally, ``o = tip − base`` in mm; default, the
        reading that reproduces Table VI's angles) or ``"unit"`` (``o`` normalised).
    advance_mm : the insertion strategy's advance per stage (II-G.6: 10 mm).
    renormalise : scale the estimate's direction to unit length before each insertion
        prediction (not in the thesis; off by default).
    """

    kalman: KalmanSettings = KalmanSettings()
    direction_reading: Literal["segment", "unit"] = "segment"
    advance_mm: float = 10.0
    renormalise: bool = False

    def __post_init__(self):
        if self.direction_reading not in READINGS:
            raise FeedbackError(
                f"direction_reading: expected one of {READINGS}, got {self.direction_reading!r}"
            )


@dataclasses.dataclass(frozen=True)
class TwinMeasurementSettings:
    """The statistical model of III-5/III-6's measurements (RBF, mm).

    Attributes
    ----------
    target_rbf_mm : III-5's target (33.47, 94.32, 23.93) mm; the last stage's planned tip.
    planned_direction : III-5's orientation (−0.20, 0.93, −0.32), normalised.
    stages : number of 10 mm stages (Table VI: 4 iterations).
    stage_mm : insertion per stage (II-G.6: 10 mm).
    feed_forward_distance_mm : mean orthogonal distance of the planned tips from the needle
        (III-5: 8.81 mm); the needle's offset is solved to give exactly this mean.
    feed_forward_angle_deg : angle between plan and needle (III-5: 7.48°).
    deviation_azimuth_deg : where the needle turns away from the plan, about the planned
        direction: 0 is straight down (−z), III-5/IV-E's "largely in the z-direction" (J4 sagging
        about three steps).
    segmentation_distance_mm : mean orthogonal distance of the segmented tips from the needle
        (III-5: 1.28 mm); the error across the needle is a 2-D Gaussian with this mean length.
    segmentation_along_mm : standard deviation of the tip and base errors along the needle
        (not published; 0.5 mm assumed). It does not change any orthogonal distance.
    base_jump_mm : the base's jump across the needle at ``base_jump_stage`` (III-6 shows a
        "significant change" at iteration 3 without a size; 4 mm makes the replay's mean
        angles come close to Table VI's, see ``replay_ensemble``).
    base_jump_stage : 1-based stage of the jump (3).
    exact_statistics : rescale the realised tip errors across the needle so their mean is
        exactly ``segmentation_distance_mm`` (a four-sample set otherwise scatters by about
        ±0.3 mm around it).
    """

    target_rbf_mm: tuple[float, float, float] = (33.47, 94.32, 23.93)
    planned_direction: tuple[float, float, float] = (-0.20, 0.93, -0.32)
    stages: int = 4
    stage_mm: float = 10.0
    feed_forward_distance_mm: float = 8.81
    feed_forward_angle_deg: float = 7.48
    deviation_azimuth_deg: float = 0.0
    segmentation_distance_mm: float = 1.28
    segmentation_along_mm: float = 0.5
    base_jump_mm: float = 4.0
    base_jump_stage: int = 3
    exact_statistics: bool = True

    def __post_init__(self):
        if not (isinstance(self.stages, int) and self.stages >= 2):
            raise FeedbackError(f"stages: expected an integer >= 2, got {self.stages!r}")
        if not 1 <= self.base_jump_stage <= self.stages:
            raise FeedbackError(
                f"base_jump_stage: expected 1..{self.stages}, got {self.base_jump_stage!r}"
            )
        for name in ("stage_mm", "feed_forward_distance_mm", "segmentation_distance_mm"):
            if not getattr(self, name) > 0:
                raise FeedbackError(f"{name}: expected a length > 0, got {getattr(self, name)!r}")
        if not 0 <= self.feed_forward_angle_deg < 90:
            raise FeedbackError(
                f"feed_forward_angle_deg: expected 0 <= angle < 90, got "
                f"{self.feed_forward_angle_deg!r}"
            )


@dataclasses.dataclass(frozen=True, eq=False)
class MeasurementSet:
    """Segmented needle measurements of one straight insertion, with the plan and the truth.

    Attributes
    ----------
    measurements : (n, 2, 3) segmented (tip, base) per stage, RBF mm.
    planned : (n, 6) planned state (tip RBF mm, unit direction) per stage.
    needle : (2, 3) the needle in the evaluation scan: a point on it (its entry, RBF mm) and its
        unit direction.
    true_tips_rbf_mm : (n, 3) where the tip really was (twin sets only; NaN otherwise).
    provenance : where the set comes from.
    """

    measurements: np.ndarray
    planned: np.ndarray
    needle: np.ndarray
    true_tips_rbf_mm: np.ndarray
    provenance: str

    def statistics(self) -> dict[str, float]:
        """The set's statistics beside III-5's (mm, degrees).

        Keys: ``feed_forward_distance_mm`` (mean orthogonal distance of the planned tips from
        the needle; III-5: 8.81), ``feed_forward_distance_sd_mm`` (III-5: 1.93 over its
        whole path, here over the stage tips only), ``feed_forward_angle_deg`` (7.48),
        ``segmentation_distance_mm`` (1.28), ``segmentation_distance_sd_mm`` (0.61),
        ``segmentation_angle_deg`` (angle of the line fitted through the segmented tips; 4.31),
        ``base_jump_max_mm`` (the largest distance of a base from the mean of the earlier
        ones) and ``base_jump_stage`` (1-based stage where it happens).
        """
        point, direction = self.needle
        d_plan = orthogonal_distance_mm(self.planned[:, :3], point, direction)
        tips = self.measurements[:, 0]
        d_seg = orthogonal_distance_mm(tips, point, direction)
        centred = tips - tips.mean(axis=0)
        fitted = np.linalg.svd(centred)[2][0]
        fitted = fitted if fitted @ direction >= 0 else -fitted
        bases = self.measurements[:, 1]
        jumps = [np.linalg.norm(bases[k] - bases[:k].mean(axis=0)) for k in range(1, len(bases))]
        return {
            "feed_forward_distance_mm": float(d_plan.mean()),
            "feed_forward_distance_sd_mm": float(d_plan.std(ddof=1)),
            "feed_forward_angle_deg": float(angle_deg(self.planned[0, 3:], direction)),
            "segmentation_distance_mm": float(d_seg.mean()),
            "segmentation_distance_sd_mm": float(d_seg.std(ddof=1)),
            "segmentation_angle_deg": float(angle_deg(fitted, direction)),
            "base_jump_max_mm": float(np.max(jumps)),
            "base_jump_stage": int(np.argmax(jumps)) + 2,
        }

    def statistics_table(self) -> pd.DataFrame:
        """``statistics()`` beside III-5/III-6's numbers (``thesis`` column; NaN unpublished)."""
        stats = self.statistics()
        published = {
            "feed_forward_distance_mm": thesis.value("path_planned_distance_mean"),
            "feed_forward_distance_sd_mm": thesis.value("path_planned_distance_sd"),
            "feed_forward_angle_deg": thesis.value("path_planned_angle"),
            "segmentation_distance_mm": thesis.value("path_segmented_distance_mean"),
            "segmentation_distance_sd_mm": thesis.value("path_segmented_distance_sd"),
            "segmentation_angle_deg": thesis.value("path_segmented_angle"),
            "base_jump_max_mm": math.nan,
            "base_jump_stage": 3,
        }
        return pd.DataFrame({"ours": pd.Series(stats), "thesis": pd.Series(published)}).rename_axis(
            "statistic"
        )


@dataclasses.dataclass(frozen=True, eq=False)
class ReplayResult:
    """Both strategies over one measurement set.

    Attributes
    ----------
    table : one row per strategy and iteration: ``strategy, iteration, error_mm, angle_deg,
        action, components, mahalanobis_sq``.
    estimates : strategy -> (n, 6) posterior states.
    predictions : strategy -> (n, 6) priors ``x⁻`` (Fig. 14's black points).
    measurements : (n, 6) the ``z`` fed to the filter.
    updates : strategy -> the ``KalmanUpdate`` of each iteration.
    """

    table: pd.DataFrame
    estimates: dict
    predictions: dict
    measurements: np.ndarray
    updates: dict

    def means(self) -> pd.DataFrame:
        """Mean error (mm) and angle (°) per strategy over the iterations."""
        return self.table.groupby("strategy", sort=False)[["error_mm", "angle_deg"]].mean()


def orthogonal_distance_mm(points_rbf_mm, line_point_rbf_mm, line_direction) -> np.ndarray:
    """Distance (...,) mm of points (..., 3) from the line through a point along a direction."""
    u = np.asarray(line_direction, float)
    u = u / np.linalg.norm(u)
    d = np.asarray(points_rbf_mm, float) - np.asarray(line_point_rbf_mm, float)
    return np.linalg.norm(d - (d @ u)[..., None] * u, axis=-1)


def _across(rng, n: int, direction: np.ndarray) -> np.ndarray:
    """(n, 3) standard-normal vectors with their component along ``direction`` removed."""
    e = rng.normal(size=(n, 3))
    return e - (e @ direction)[:, None] * direction


def twin_measurements(
    seed: int | np.random.Generator = 0,
    settings: TwinMeasurementSettings = TwinMeasurementSettings(),  # noqa: B008 (frozen)
) -> MeasurementSet:
    """A measurement set with III-5/III-6's statistics, from a documented statistical model.

    The set comes from a statistical model of the published statistics, not from the twin's
    robot error model (``world.robot_error``, whose ``thesis`` preset is fitted to the same
    8.81 mm / 7.48° through a whole simulated procedure, was not available when this study was
    written); a set rendered and segmented by the twin drops into ``replay`` as arrays.

    Model (RBF, mm):

    1. Plan: planned tips ``P_k = E_p + k·stage·u_p`` (k = 1..n) with the last at III-5's target.
    2. Needle: its direction ``u_t`` is ``u_p`` turned by ``feed_forward_angle_deg`` (7.48°)
       toward ``deviation_azimuth_deg`` (0 = down, the sagging J4); its entry ``E_t`` is
       ``E_p`` moved across ``u_t`` by the offset that makes the planned tips' mean orthogonal
       distance exactly ``feed_forward_distance_mm`` (8.81 mm: *consistent by construction*).
       The true tips are ``E_t + k·stage·u_t``.
    3. Segmentation: tip = true tip + an error across the needle (2-D Gaussian whose mean length
       is 1.28 mm; with ``exact_statistics`` rescaled to exactly 1.28 mm) + an along-needle
       error (``segmentation_along_mm``); base = ``E_t`` + an error of the same model.
    4. The base jumps ``base_jump_mm`` across the needle at ``base_jump_stage`` (iteration 3).

    The rest is *independent* of the fit and can be compared with the thesis: the planned tips'
    standard deviation (1.68 mm over four stage tips; III-5's 1.93 mm is over its whole path),
    the segmented distances' standard deviation (0.61 mm printed) and the fitted segmented
    line's angle (4.31° printed): ``MeasurementSet.statistics_table``.

    Parameters
    ----------
    seed : an integer seed or a ``np.random.Generator``.
    settings : the model's numbers (III-5's by default).

    Returns
    -------
    MeasurementSet
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    s = settings
    target = np.asarray(s.target_rbf_mm, float)
    u_p = frames.unit(s.planned_direction)
    k = np.arange(1, s.stages + 1)
    entry_planned = target - s.stages * s.stage_mm * u_p
    planned_tips = entry_planned + (k * s.stage_mm)[:, None] * u_p

    # the needle: u_p turned toward the azimuth (0 = −z across u_p)
    down = np.array([0.0, 0.0, -1.0])
    w0 = frames.unit(down - (down @ u_p) * u_p)
    w90 = np.cross(u_p, w0)
    az = math.radians(s.deviation_azimuth_deg)
    w = math.cos(az) * w0 + math.sin(az) * w90
    th = math.radians(s.feed_forward_angle_deg)
    u_t = math.cos(th) * u_p + math.sin(th) * w
    shift = frames.unit(w - (w @ u_t) * u_t)

    def mean_distance(c: float) -> float:
        return float(orthogonal_distance_mm(planned_tips, entry_planned + c * shift, u_t).mean())

    # move the needle's entry across u_t until the plan misses it by 8.81 mm on average
    c = brentq(lambda c: mean_distance(c) - s.feed_forward_distance_mm, 0.0, 1e3)
    entry_true = entry_planned + c * shift
    true_tips = entry_true + (k * s.stage_mm)[:, None] * u_t

    sigma = s.segmentation_distance_mm / math.sqrt(math.pi / 2)  # Rayleigh mean = σ√(π/2)
    tip_across = sigma * _across(rng, s.stages, u_t)
    if s.exact_statistics:
        tip_across *= s.segmentation_distance_mm / np.linalg.norm(tip_across, axis=1).mean()
    tips = true_tips + tip_across + rng.normal(0, s.segmentation_along_mm, s.stages)[:, None] * u_t
    bases = (
        entry_true
        + sigma * _across(rng, s.stages, u_t)
        + rng.normal(0, s.segmentation_along_mm, s.stages)[:, None] * u_t
    )
    jump_dir = frames.unit(_across(rng, 1, u_t)[0])
    bases[s.base_jump_stage - 1] += s.base_jump_mm * jump_dir  # III-6: the base at iteration 3

    planned = np.column_stack([planned_tips, np.tile(u_p, (s.stages, 1))])
    seed_text = "a Generator" if isinstance(seed, np.random.Generator) else f"seed {seed}"
    return MeasurementSet(
        measurements=np.stack([tips, bases], axis=1),
        planned=planned,
        needle=np.stack([entry_true, u_t]),
        true_tips_rbf_mm=true_tips,
        provenance=f"statistical model of III-5/III-6 (twin_measurements, {seed_text})",
    )


def _check_replay_inputs(measurements, planned, needle):
    m = np.asarray(measurements, float)
    p = np.asarray(planned, float)
    nd = np.asarray(needle, float)
    if m.ndim != 3 or m.shape[1:] != (2, 3) or m.shape[0] < 1:
        raise FeedbackError(
            f"measurements: expected shape (n, 2, 3) of (tip, base) in RBF mm, got {m.shape}"
        )
    if p.shape != (m.shape[0], 6):
        raise FeedbackError(
            f"planned: expected shape ({m.shape[0]}, 6), one (tip, direction) per measurement, "
            f"got {p.shape}"
        )
    if nd.shape != (2, 3):
        raise FeedbackError(f"needle: expected (2, 3) = (point, direction), got {nd.shape}")
    for name, a in (("measurements", m), ("planned", p), ("needle", nd)):
        if not np.all(np.isfinite(a)):
            raise FeedbackError(f"{name}: expected finite values, got NaN or inf")
    if np.linalg.norm(nd[1]) < 1e-12:
        raise FeedbackError("needle: its direction (needle[1]) has zero length")
    return m, p, nd


def replay(
    measurements,
    planned,
    needle,
    *,
    settings: ReplaySettings = ReplaySettings(),  # noqa: B008 (frozen)
) -> ReplayResult:
    """Run both strategies of II-G.6 over one measurement set and score every estimate.

    Parameters
    ----------
    measurements : (n, 2, 3) segmented (tip, base) per stage, RBF mm.
    planned : (n, 6) planned (tip RBF mm, unit direction) per stage.
    needle : (2, 3) the evaluation scan's needle: a point on it (RBF mm) and its direction.
    settings : filter noise, gating and the eq. 24 direction reading.

    Returns
    -------
    ReplayResult
        per-iteration orthogonal distance of the estimated tip from the needle line (mm) and
        angle of the estimated direction to the needle's (°), for both strategies.

    Raises
    ------
    FeedbackError
        on arrays of the wrong shape or with non-finite values.
    """
    m, p, nd = _check_replay_inputs(measurements, planned, needle)
    normalise = settings.direction_reading == "unit"
    z_all = np.array([measurement_from_segment(t, b, normalise=normalise) for t, b in m])
    rows, estimates, predictions, updates = [], {}, {}, {}
    for strategy in STRATEGIES:
        x = P = None
        bases_used: list[np.ndarray] = []
        xs, priors, ups = [], [], []
        for i, z in enumerate(z_all):
            mode = "reorientation" if strategy == "reorientation" or i == 0 else "insertion"
            if mode == "insertion" and settings.renormalise:
                x = normalised_direction(x)
            jump = (
                None if not bases_used else float(np.linalg.norm(m[i, 1] - np.mean(bases_used, 0)))
            )
            up = kalman_step(
                x,
                P,
                z,
                mode=mode,
                x_planned=p[i],
                advance_mm=settings.advance_mm,
                settings=settings.kalman,
                base_jump_mm=jump,
            )
            if up.decision.used and up.decision.components == "full":
                bases_used.append(m[i, 1])
            x, P = up.x, up.P
            xs.append(up.x)
            priors.append(up.x_prior)
            ups.append(up)
            rows.append(
                {
                    "strategy": strategy,
                    "iteration": i + 1,
                    "error_mm": float(orthogonal_distance_mm(up.x[:3], nd[0], nd[1])),
                    "angle_deg": float(angle_deg(up.x[3:], nd[1])),
                    "action": up.decision.action,
                    "components": up.decision.components,
                    "mahalanobis_sq": up.decision.mahalanobis_sq,
                }
            )
        estimates[strategy] = np.array(xs)
        predictions[strategy] = np.array(priors)
        updates[strategy] = ups
    return ReplayResult(pd.DataFrame(rows), estimates, predictions, z_all, updates)


def replay_set(
    mset: MeasurementSet,
    settings: ReplaySettings = ReplaySettings(),  # noqa: B008 (frozen)
) -> ReplayResult:
    """``replay`` over a ``MeasurementSet``."""
    return replay(mset.measurements, mset.planned, mset.needle, settings=settings)


def _overlaps(a0: float, a1: float, b0: float, b1: float, eps: float = 1e-9) -> bool:
    """True when the intervals [a0, a1) and [b0, b1] share more than a boundary point."""
    return a0 < b1 - eps and b0 < a1 - eps


def table_vi_means() -> pd.DataFrame:
    """Table VI's per-iteration means beside the means the text of III-6 prints.

    Columns ``table_mean`` (mean of the four printed values), ``text`` (III-6),
    ``consistent_rounded`` and ``consistent_truncated``: whether some unrounded mean within
    ±0.005 of ``table_mean`` (the printed values are each rounded to 0.01) gives the text's
    number when rounded, or when truncated, to two decimals. The insertion error averages
    1.16 mm where the text says 1.15 mm: rounding cannot give 1.15 (it needs a mean below
    1.155, the lowest the table allows), truncation can, and truncation fits all four means.
    """
    table = thesis.load("table_vi")
    its = [c for c in table.columns if c.startswith("it")]
    keys = {
        ("reorientation", "error"): "kalman_reorientation_error_mean",
        ("reorientation", "angle"): "kalman_reorientation_angle_mean",
        ("insertion", "error"): "kalman_insertion_error_mean",
        ("insertion", "angle"): "kalman_insertion_angle_mean",
    }
    rows = []
    for _, r in table.iterrows():
        mean = float(r[its].astype(float).mean())
        text = thesis.value(keys[(r["method"], r["quantity"])])
        lo, hi = mean - 0.005, mean + 0.005  # each printed value is within ±0.005 of its own
        rows.append(
            {
                "method": r["method"],
                "quantity": r["quantity"],
                "unit": r["unit"],
                "table_mean": mean,
                "text": text,
                "consistent_rounded": _overlaps(text - 0.005, text + 0.005, lo, hi),
                "consistent_truncated": _overlaps(text, text + 0.01, lo, hi),
            }
        )
    return pd.DataFrame(rows)


def compare_table_vi(result: ReplayResult) -> pd.DataFrame:
    """The replay beside Table VI: one row per strategy and quantity, iterations as columns.

    Columns: ``method, quantity, unit, source`` (``"ours"``/``"thesis"``), ``it1..itn``,
    ``mean``. The thesis's ``mean`` is the table's own mean (see ``table_vi_means`` for the
    text's slightly different numbers).
    """
    table = thesis.load("table_vi")
    its = [c for c in table.columns if c.startswith("it")]
    rows = []
    for _, r in table.iterrows():
        col = "error_mm" if r["quantity"] == "error" else "angle_deg"
        ours = result.table[result.table["strategy"] == r["method"]][col].to_numpy()
        printed = r[its].to_numpy(dtype=float)
        n = max(len(ours), len(printed))
        base = {"method": r["method"], "quantity": r["quantity"], "unit": r["unit"]}
        for source, values in (("thesis", printed), ("ours", ours)):
            row = dict(base, source=source)
            for i in range(n):
                row[f"it{i + 1}"] = float(values[i]) if i < len(values) else math.nan
            row["mean"] = float(np.mean(values))
            rows.append(row)
    return pd.DataFrame(rows)


def measurement_set_comparisons(stats: dict) -> list:
    """The twin measurement set's statistics beside III-5/III-6: consistent by construction.

    Parameters
    ----------
    stats : ``MeasurementSet.statistics()``.

    Returns
    -------
    list of ``report.Comparison``: the feed-forward and segmentation distances and the stage of
    the base jump, each built to the thesis's value (``twin_measurements``).
    """
    by_construction = "consistent by construction"
    return [
        Comparison(
            "feed-forward distance of the measurement set",
            thesis.value("path_planned_distance_mean"),
            stats["feed_forward_distance_mm"],
            "mm",
            "III-5",
            verdict=by_construction,
            tolerance=0.01,
        ),
        Comparison(
            "segmentation distance of the measurement set",
            thesis.value("path_segmented_distance_mean"),
            stats["segmentation_distance_mm"],
            "mm",
            "III-5",
            verdict=by_construction,
            tolerance=0.01,
        ),
        Comparison(
            "stage of the base jump",
            3,
            stats["base_jump_stage"],
            "",
            "III-6",
            verdict=by_construction,
            tolerance=0,
        ),
    ]


def table_vi_comparisons(result: ReplayResult) -> list:
    """The replay's mean error and angle per strategy beside III-6's: documented deviations.

    Parameters
    ----------
    result : ``replay_set``'s result (its ``means()``).

    Returns
    -------
    list of ``report.Comparison``: mean error and mean angle of the re-orientation and the
    insertion strategy (one measurement set with the thesis's statistics, not the thesis's own).
    """
    means = result.means()
    one_set = (
        "one measurement set with the thesis's statistics; the thesis's own set is not printed"
    )
    literal = "eq. 24 read literally (direction in mm); one measurement set"
    rows = [
        ("error", "re-orientation", "reorientation", "error_mm", "mm", one_set),
        ("error", "insertion", "insertion", "error_mm", "mm", one_set),
        ("angle", "re-orientation", "reorientation", "angle_deg", "deg", literal),
        ("angle", "insertion", "insertion", "angle_deg", "deg", literal),
    ]
    return [
        Comparison(
            f"mean {quantity}, {name}",
            thesis.value(f"kalman_{strategy}_{quantity}_mean"),
            means.loc[strategy, column],
            unit,
            "III-6, Table VI",
            verdict="documented deviation",
            reason=reason,
        )
        for quantity, name, strategy, column, unit, reason in rows
    ]


def table_vi_text_comparisons(vi: pd.DataFrame | None = None) -> list:
    """Table VI's insertion error, the mean of its printed iterations, beside the text's mean.

    Parameters
    ----------
    vi : ``table_vi_means()`` (computed when None).

    Returns
    -------
    list of ``report.Comparison``: one documented deviation (1.16 mm printed, 1.15 mm in the
    text: the truncated, not the rounded, mean).
    """
    vi = table_vi_means() if vi is None else vi
    ins = vi[(vi["method"] == "insertion") & (vi["quantity"] == "error")].iloc[0]
    return [
        Comparison(
            "Table VI insertion error, mean of the printed iterations",
            ins["text"],
            ins["table_mean"],
            "mm",
            "III-6, Table VI",
            verdict="documented deviation",
            reason="the text's 1.15 mm is the truncated, not the rounded, mean of Table VI's "
            "values",
        )
    ]


GATING_BY_READING = {
    # eq. 24 literally: the measured direction has the inserted length (10-40 mm) against a
    # variance of 0.05, so every measurement is "an outlier" for a chi-square test; only the
    # base-jump check applies.
    "segment": GatingSettings(enabled=True, mahalanobis_probability=None),
    "unit": GatingSettings(enabled=True),
}


def gating_comparison(
    mset: MeasurementSet,
    settings: ReplaySettings = ReplaySettings(),  # noqa: B008 (frozen)
    *,
    readings=READINGS,
    gating=None,
) -> pd.DataFrame:
    """Mean error and angle per strategy with gating off and on, for each eq. 24 reading.

    ``gating`` (a ``GatingSettings``) replaces ``GATING_BY_READING``'s choice: the base-jump
    check alone for the literal reading, base jump and Mahalanobis test for the unit reading.

    Columns: ``reading``, ``gating`` ("off"/"on"), ``strategy``, ``error_mm``, ``angle_deg``
    (means over the iterations), ``decisions`` (per iteration: "a" accepted, "p" accepted
    with the direction dropped after a base jump, "d" down-weighted, "r" rejected).
    """
    rows = []
    for reading in readings:
        on = GATING_BY_READING[reading] if gating is None else gating
        for label, g in (("off", GatingSettings()), ("on", on)):
            s = dataclasses.replace(
                settings,
                direction_reading=reading,
                kalman=dataclasses.replace(settings.kalman, gating=g),
            )
            res = replay_set(mset, s)
            for strategy, group in res.table.groupby("strategy", sort=False):
                codes = "".join(
                    "p" if c == "position" and a == "accepted" else a[0]
                    for a, c in zip(group["action"], group["components"], strict=True)
                )
                rows.append(
                    {
                        "reading": reading,
                        "gating": label,
                        "strategy": strategy,
                        "error_mm": float(group["error_mm"].mean()),
                        "angle_deg": float(group["angle_deg"].mean()),
                        "decisions": codes,
                    }
                )
    return pd.DataFrame(rows)


def noise_sweep(
    mset: MeasurementSet,
    *,
    process_position_variances_mm2=(1.0, 10.0, 100.0),
    process_direction_variances=(0.00025, 0.0025, 0.025),
    measurement_position_variances_mm2=(0.1, 1.0, 10.0),
    measurement_direction_variances=(0.005, 0.05, 0.5),
    settings: ReplaySettings = ReplaySettings(),  # noqa: B008 (frozen)
) -> pd.DataFrame:
    """Mean error and angle of both strategies over a grid of the four noise variances.

    The thesis's values (10 mm², 0.0025, 1 mm², 0.05) are the middle of the default grid; the
    ``thesis_settings`` column marks that row. One row per grid point and strategy.
    """
    rows = []
    default = KalmanSettings()
    for qp in process_position_variances_mm2:
        for qo in process_direction_variances:
            for rp in measurement_position_variances_mm2:
                for ro in measurement_direction_variances:
                    k = dataclasses.replace(
                        settings.kalman,
                        process_position_variance_mm2=float(qp),
                        process_direction_variance=float(qo),
                        measurement_position_variance_mm2=float(rp),
                        measurement_direction_variance=float(ro),
                    )
                    means = replay_set(mset, dataclasses.replace(settings, kalman=k)).means()
                    is_thesis = (qp, qo, rp, ro) == (
                        default.process_position_variance_mm2,
                        default.process_direction_variance,
                        default.measurement_position_variance_mm2,
                        default.measurement_direction_variance,
                    )
                    for strategy, r in means.iterrows():
                        rows.append(
                            {
                                "process_position_variance_mm2": qp,
                                "process_direction_variance": qo,
                                "measurement_position_variance_mm2": rp,
                                "measurement_direction_variance": ro,
                                "strategy": strategy,
                                "error_mm": float(r["error_mm"]),
                                "angle_deg": float(r["angle_deg"]),
                                "thesis_settings": is_thesis,
                            }
                        )
    return pd.DataFrame(rows)


def replay_ensemble(
    seeds,
    *,
    twin: TwinMeasurementSettings = TwinMeasurementSettings(),  # noqa: B008 (frozen)
    settings: ReplaySettings = ReplaySettings(),  # noqa: B008 (frozen)
) -> pd.DataFrame:
    """Mean error and angle per strategy over many seeded twin measurement sets.

    One row per seed and strategy (``seed, strategy, error_mm, angle_deg``); the spread shows
    where one published measurement set (Table VI) can fall.
    """
    rows = []
    for seed in seeds:
        means = replay_set(twin_measurements(int(seed), twin), settings).means()
        for strategy, r in means.iterrows():
            rows.append(
                {
                    "seed": int(seed),
                    "strategy": strategy,
                    "error_mm": float(r["error_mm"]),
                    "angle_deg": float(r["angle_deg"]),
                }
            )
    return pd.DataFrame(rows)
