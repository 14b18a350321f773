"""Experiment III-4 (Table V): the discretisation methods rerun on the thesis's targets.

The algorithms are in ``sunram_lab.robot.discretise``; this module reconstructs Table V's targets
(``direction_from_angles``, ``table_v_trials``, ``random_targets``, ``trial_targets``), runs every
method on them (``compare_methods``, ``pareto_fronts``) with the experiment's settings
(``DiscretisationSettings``) and tabulates the results against the thesis (``rerun_table_v``,
``ours_at_thesis_angles``, ``iteration_statistics``, ``ratios``, ``mean_error_against_tolerance``,
``tolerance_for_mean_error``). The ``*_comparisons`` functions hand notebook 04 its
``report.Comparison`` lists (verdicts and reasons live here, the notebook only records them).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from .. import thesis
from ..errors import UnreachableError
from ..frames import unit
from ..report import Comparison
from ..robot.discretise import (
    angle_deg,
    error_at_angle,
    evaluate_steps,
    grid_search,
    joint_effect_search,
    optimal_steps,
    pareto_front,
    round_steps,
    tips_from_steps,
    yaw_pitch,
)
from ..robot.kinematics import forward
from ..robot.model import SUNRAM7, RobotModel

__all__ = [
    "DiscretisationSettings",
    "direction_from_angles",
    "random_targets",
    "table_v_trials",
    "trial_targets",
    "compare_methods",
    "pareto_fronts",
    "rerun_table_v",
    "ours_at_thesis_angles",
    "iterations_to_reach",
    "iteration_statistics",
    "ratios",
    "mean_error_against_tolerance",
    "tolerance_for_mean_error",
    "summary_comparisons",
    "time_comparisons",
    "iteration_comparisons",
    "pareto_comparisons",
    "THESIS_METHOD_NAMES",
]

#: Our method names -> Table V's (``thesis.load("table_v")["method"]``)
THESIS_METHOD_NAMES = {"rounding": "rounded", "grid": "grid", "joint_effect": "joint_effect"}
#: Relative slack on a result's needle angle when ours is allowed "exactly that angle"
_AT_ANGLE_SLACK = 1e-9


@dataclasses.dataclass(frozen=True)
class DiscretisationSettings:
    """III-4's rerun of Table V (defaults: the thesis's, and notebook 04's seed).

    Attributes
    ----------
    seed : seed of the ``n_extra`` random targets (``trial_targets``): Table V's trials 6-10
        are not printed.
    n_extra : random targets beside Table V's five printed trials (Table V: ten trials,
        ``thesis.value("discretise_n_trials")``).
    max_angle_deg : ours' orientation tolerance in the ``optimal`` rows, deg (the toolkit's
        default, as for III-5's discretised pose).
    iterations : the joint-effect search's iterations (Algorithm 2); None: Table V's,
        ``thesis.value("discretise_joint_iterations")`` (1000).
    front_max_angle_deg : the Pareto fronts of tip error against needle angle
        (``pareto_fronts``) reach up to this needle angle, deg.
    """

    seed: int = 2024
    n_extra: int = 5
    max_angle_deg: float = 2.0
    iterations: int | None = None
    front_max_angle_deg: float = 10.0

    def __post_init__(self):
        if self.iterations is None:
            object.__setattr__(self, "iterations", int(thesis.value("discretise_joint_iterations")))
        if self.n_extra < 0 or self.iterations < 0:
            raise ValueError("n_extra and iterations must not be negative")
        if self.max_angle_deg <= 0 or self.front_max_angle_deg <= 0:
            raise ValueError("max_angle_deg and front_max_angle_deg must be positive")


def _optimal_within_angle_of(result, tip, direction, model: RobotModel):
    """Ours within the needle angle another method's ``result`` reached (equal orientation)."""
    return optimal_steps(tip, direction, result.angle_deg * (1 + _AT_ANGLE_SLACK), model)


# --------------------------------------------------------------------------------------------
# Table V's targets


def direction_from_angles(steps, angles_deg, guess, model: RobotModel = SUNRAM7) -> np.ndarray:
    """The unit direction whose angles to the needles of ``steps`` (n, 5) are ``angles_deg`` (n,).

    Table V prints its directions to two decimals, too coarse to rerun its searches; the three
    needle angles it prints per trial pin the direction it used. Least squares in (yaw, pitch)
    from ``guess`` (3,), e.g. the printed direction.
    """
    from scipy.optimize import least_squares

    steps = np.asarray(steps)
    _, u = tips_from_steps(steps.astype(np.int64), model)
    target = np.asarray(angles_deg, float)
    y0, p0 = yaw_pitch(unit(guess))

    def d_of(x):
        return np.array([-np.sin(x[0]) * np.cos(x[1]), np.cos(x[0]) * np.cos(x[1]), np.sin(x[1])])

    def resid(x):
        return angle_deg(u, d_of(x)) - target

    best = None
    for dy, dp in itertools.product(np.radians([-1.0, 0.0, 1.0]), repeat=2):
        sol = least_squares(resid, [y0 + dy, p0 + dp], xtol=1e-14, ftol=1e-14)
        if best is None or sol.cost < best.cost:
            best = sol
    return d_of(best.x)


def random_targets(
    n: int, rng: np.random.Generator, model: RobotModel = SUNRAM7, decimals: int = 2
):
    """``n`` reachable targets like Table V's: FK of random configurations inside the limits.

    Joints drawn uniformly in the middle 60 % of each range (d5 in [−60, −20] mm, the breast
    depth of Table V's trials), tip and direction rounded to ``decimals`` as the thesis prints
    them, and kept only if the rounded pair is reachable and rounds within the limits.

    Returns
    -------
    tips : (n, 3) RBF mm; directions : (n, 3) (rounded, so not exactly unit).
    """
    tips, dirs = [], []
    lo, hi = model.lower.copy(), model.upper.copy()
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * 0.6
    lo4, hi4 = mid - half, mid + half
    lo4[4], hi4[4] = -60.0, -20.0
    while len(tips) < n:
        q = rng.uniform(lo4, hi4)
        t, u = forward(q, model, check=False)
        t, u = np.round(t, decimals), np.round(u, decimals)
        try:
            round_steps(t, u, model)
        except UnreachableError:
            continue
        tips.append(t)
        dirs.append(u)
    return np.array(tips), np.array(dirs)


def table_v_trials(table, model: RobotModel = SUNRAM7):
    """Table V's trials as targets to rerun: one row per trial.

    Parameters
    ----------
    table : the DataFrame of ``sunram_lab.thesis.load("table_v")`` (one row per trial and method).

    Returns
    -------
    pandas.DataFrame indexed by trial with ``tip`` (3,), ``direction_printed`` (3,),
    ``direction`` (3,) reconstructed from the three printed needle angles
    (``direction_from_angles``), ``angle_fit_deg`` (largest residual of that fit), and the
    printed ``steps_<method>`` (5,) and ``iteration_<method>`` for rounded, grid, joint_effect.
    """
    import pandas as pd

    rows = []
    for trial, g in table.groupby("trial"):
        first = g.iloc[0]
        tip = first[["target_x_mm", "target_y_mm", "target_z_mm"]].to_numpy(float)
        printed = first[["dir_x", "dir_y", "dir_z"]].to_numpy(float)
        steps = g[["s1", "s2", "s3", "s4", "s5"]].to_numpy(np.int64)
        d = direction_from_angles(steps, g["angle_deg"].to_numpy(float), printed, model)
        _, u = tips_from_steps(steps, model)
        row = {
            "trial": int(trial),
            "tip": tip,
            "direction_printed": printed,
            "direction": d,
            "angle_fit_deg": float(np.max(np.abs(angle_deg(u, d) - g["angle_deg"].to_numpy()))),
        }
        for (_, r), s in zip(g.iterrows(), steps, strict=True):
            row[f"steps_{r['method']}"] = s
            row[f"iteration_{r['method']}"] = r["iterations"]
        rows.append(row)
    return pd.DataFrame(rows).set_index("trial")


def trial_targets(
    trials,
    settings: DiscretisationSettings = DiscretisationSettings(),  # noqa: B008 (frozen)
    extra_tips=None,
    extra_directions=None,
    model: RobotModel = SUNRAM7,
):
    """Table V's ten targets: its printed trials, then ``settings.n_extra`` more.

    Parameters
    ----------
    trials : ``table_v_trials`` (the printed trials, their directions reconstructed).
    extra_tips, extra_directions : (m, 3) the targets beside them (RBF mm, unit), e.g. a live
        session's; default ``random_targets(settings.n_extra, default_rng(settings.seed))``.

    Returns
    -------
    tips, directions : (n, 3) arrays, the printed trials first.
    starts : list of n: the printed rounded steps the thesis's searches start from for the
        printed trials, None for the others (``compare_methods``' ``starts``).
    """
    if (extra_tips is None) != (extra_directions is None):
        raise ValueError("extra_tips and extra_directions: give both or neither")
    if extra_tips is None:
        rng = np.random.default_rng(settings.seed)
        extra_tips, extra_directions = random_targets(settings.n_extra, rng, model)
    extra_tips = np.asarray(extra_tips, float).reshape(-1, 3)
    extra_directions = np.asarray(extra_directions, float).reshape(-1, 3)
    if len(extra_tips) != len(extra_directions):
        raise ValueError(
            f"{len(extra_tips)} extra tips but {len(extra_directions)} extra directions"
        )
    tips = np.vstack([np.stack(trials["tip"]), extra_tips])
    directions = np.vstack([np.stack(trials["direction"]), extra_directions])
    starts = list(trials["steps_rounded"]) + [None] * len(extra_tips)
    return tips, directions, starts


# --------------------------------------------------------------------------------------------
# benchmark tables (notebook 04, benchmarks/bench_discretise.py)


def iterations_to_reach(history_mm, threshold_mm: float) -> int | None:
    """First iteration of a joint-effect ``history_mm`` with an error below ``threshold_mm``."""
    below = np.nonzero(np.asarray(history_mm) < threshold_mm)[0]
    return int(below[0]) if len(below) else None


def compare_methods(
    tips,
    directions,
    starts=None,
    model: RobotModel = SUNRAM7,
    settings: DiscretisationSettings = DiscretisationSettings(),  # noqa: B008 (frozen)
):
    """Rounding, grid, joint effect and ours for each target: Table V's columns, and ours again
    at the needle angle of each thesis result.

    Parameters
    ----------
    tips, directions : (n, 3) targets, RBF mm.
    starts : optional (n, 5) int or None per trial: the rounded steps the thesis's searches
        start from (e.g. Table V's printed ones); default ours.
    settings : ours' tolerance in the "optimal" rows (``max_angle_deg``) and the joint-effect
        search's iterations (``iterations``).

    Returns
    -------
    (table, histories): a DataFrame with one row per trial and method (``rounding``, ``grid``,
    ``joint_effect``, ``optimal``, and ``optimal@<method>`` = ours within that result's angle)
    and columns ``steps``, ``tip_error_mm``, ``angle_deg``, ``iteration``, ``seconds``,
    ``evaluations``; and the joint-effect error histories, one (iterations + 1,) array each.
    """
    import pandas as pd

    max_angle_deg, iterations = settings.max_angle_deg, settings.iterations
    tips, directions = np.asarray(tips, float), np.asarray(directions, float)
    rows, histories = [], []
    for n, (tip, d) in enumerate(zip(tips, directions, strict=True)):
        start = None if starts is None else starts[n]
        results = {
            "rounding": round_steps(tip, d, model),
            "grid": grid_search(tip, d, model, start=start),
            "joint_effect": joint_effect_search(tip, d, model, iterations, start=start),
            "optimal": optimal_steps(tip, d, max_angle_deg, model),
        }
        histories.append(results["joint_effect"].history_mm)
        for name in ("rounding", "grid", "joint_effect"):
            results[f"optimal@{name}"] = _optimal_within_angle_of(results[name], tip, d, model)
        for name, r in results.items():
            rows.append(
                {
                    "trial": n + 1,
                    "method": name,
                    "steps": tuple(int(s) for s in r.steps),
                    "tip_error_mm": r.tip_error_mm,
                    "angle_deg": r.angle_deg,
                    "iteration": r.iteration,
                    "seconds": r.seconds,
                    "evaluations": r.evaluations,
                }
            )
    return pd.DataFrame(rows), histories


def pareto_fronts(
    tips,
    directions,
    settings: DiscretisationSettings = DiscretisationSettings(),  # noqa: B008 (frozen)
    model: RobotModel = SUNRAM7,
):
    """Each target's Pareto front of tip error against needle angle (``robot.discretise.
    pareto_front``) up to ``settings.front_max_angle_deg``: a list of DataFrames."""
    return [
        pareto_front(t, d, settings.front_max_angle_deg, model)
        for t, d in zip(np.asarray(tips, float), np.asarray(directions, float), strict=True)
    ]


def mean_error_against_tolerance(fronts, angles_deg) -> np.ndarray:
    """Mean over targets of the least tip error within each tolerance (``pareto_front`` tables)."""
    return np.array([np.mean([error_at_angle(f, a) for f in fronts]) for a in angles_deg])


def tolerance_for_mean_error(fronts, target_mm: float) -> float:
    """Smallest tolerance (°) at which the mean optimal tip error over ``fronts`` ≤ ``target_mm``.

    Exact: the mean only changes at the fronts' own angles, so those are the candidates.
    Returns ``inf`` if the fronts never reach it.
    """
    angles = np.unique(np.concatenate([f["angle_deg"].to_numpy() for f in fronts]))
    means = mean_error_against_tolerance(fronts, angles)
    ok = np.nonzero(means <= target_mm)[0]
    return float(angles[ok[0]]) if len(ok) else float("inf")


# --------------------------------------------------------------------------------------------
# tables against the thesis (notebook 04, benchmarks/bench_discretise.py)


def rerun_table_v(table_v, ours):
    """Our rerun beside Table V's printed results: one row per trial and method.

    Parameters
    ----------
    table_v : the DataFrame of ``sunram_lab.thesis.load("table_v")``.
    ours : the table of ``compare_methods`` run on Table V's trials (its ``trial`` = Table V's).

    Returns
    -------
    pandas.DataFrame indexed by (trial, method) with ``thesis_steps`` and ``our_steps`` (5-tuples),
    ``reproduced`` (equal steps), ``thesis_iter``/``our_iter``, ``thesis_error_mm``/
    ``our_error_mm`` and ``thesis_angle_deg``/``our_angle_deg``, rounded to 0.001.
    """
    import pandas as pd

    rows = []
    for trial in sorted(table_v["trial"].unique()):
        for method, thesis_name in THESIS_METHOD_NAMES.items():
            th = table_v[(table_v.trial == trial) & (table_v.method == thesis_name)].iloc[0]
            us = ours[(ours.trial == trial) & (ours.method == method)].iloc[0]
            thesis_steps = tuple(int(s) for s in th[["s1", "s2", "s3", "s4", "s5"]])
            rows.append(
                {
                    "trial": trial,
                    "method": method,
                    "thesis_steps": thesis_steps,
                    "our_steps": us.steps,
                    "reproduced": thesis_steps == us.steps,
                    "thesis_iter": th.iterations,
                    "our_iter": us.iteration,
                    "thesis_error_mm": th.error_mm,
                    "our_error_mm": us.tip_error_mm,
                    "thesis_angle_deg": th.angle_deg,
                    "our_angle_deg": us.angle_deg,
                }
            )
    return pd.DataFrame(rows).set_index(["trial", "method"]).round(3)


def ours_at_thesis_angles(trials, model: RobotModel = SUNRAM7):
    """Ours beside each printed Table V result, within exactly that result's needle angle.

    Unlike the ``optimal@<method>`` rows of ``compare_methods`` (ours at the angle of *our*
    rerun of a method), this evaluates the thesis's printed step vectors.

    Parameters
    ----------
    trials : ``table_v_trials`` (reconstructed directions and printed steps).

    Returns
    -------
    pandas.DataFrame indexed by (trial, thesis_result) with ``angle_deg`` (the printed result's
    needle angle at the reconstructed direction), ``thesis_error_mm``, ``ours_error_mm`` and
    ``ours_steps``, rounded to 0.0001.
    """
    import pandas as pd

    rows = []
    for trial in trials.index:
        row = trials.loc[trial]
        for method in THESIS_METHOD_NAMES.values():
            theirs = evaluate_steps(row[f"steps_{method}"], row.tip, row.direction, model)
            ours = _optimal_within_angle_of(theirs, row.tip, row.direction, model)
            rows.append(
                {
                    "trial": trial,
                    "thesis_result": method,
                    "angle_deg": theirs.angle_deg,
                    "thesis_error_mm": theirs.tip_error_mm,
                    "ours_error_mm": ours.tip_error_mm,
                    "ours_steps": tuple(int(s) for s in ours.steps),
                }
            )
    return pd.DataFrame(rows).set_index(["trial", "thesis_result"]).round(4)


def iteration_statistics(histories, table):
    """The joint-effect search's iterations to 0.2 and 0.3 mm beside III-4's statistics.

    Parameters
    ----------
    histories : the joint-effect error histories of ``compare_methods`` (one per trial).
    table : its table (for the iteration of each best joint-effect result).

    Returns
    -------
    (reach, stats): ``reach`` indexed by trial (from 1) with ``below_0.2_mm``, ``below_0.3_mm``
    (``iterations_to_reach``) and ``best_iteration``; ``stats`` with columns ``thesis`` and
    ``ours``, one row per statistic of III-4 (mean and SD below 0.2 mm, the outlier = the
    largest, mean and SD without it, mean and SD below 0.3 mm), rounded to 0.1.
    """
    import pandas as pd

    reach = pd.DataFrame(
        {
            "below_0.2_mm": [iterations_to_reach(h, 0.2) for h in histories],
            "below_0.3_mm": [iterations_to_reach(h, 0.3) for h in histories],
            "best_iteration": table[table.method == "joint_effect"]["iteration"].to_numpy(),
        },
        index=pd.RangeIndex(1, len(histories) + 1, name="trial"),
    )
    b2, b3 = reach["below_0.2_mm"], reach["below_0.3_mm"]
    no_outlier = b2.drop(b2.idxmax())
    rows = {  # statistic: (thesis.value key, ours)
        "below 0.2 mm: mean": ("iters_below_0p2mm_mean", b2.mean()),
        "below 0.2 mm: SD": ("iters_below_0p2mm_sd", b2.std()),
        "outlier iteration": ("outlier_iteration", b2.max()),
        "below 0.2 mm w/o outlier: mean": ("iters_below_0p2mm_no_outlier_mean", no_outlier.mean()),
        "w/o outlier: SD": ("iters_below_0p2mm_no_outlier_sd", no_outlier.std()),
        "below 0.3 mm: mean": ("iters_below_0p3mm_mean", b3.mean()),
        "below 0.3 mm: SD": ("iters_below_0p3mm_sd", b3.std()),
    }
    stats = pd.DataFrame(
        {
            "thesis": [thesis.value(f"discretise_joint_{k}") for k, _ in rows.values()],
            "ours": [v for _, v in rows.values()],
        },
        index=list(rows),
    ).round(1)
    return reach, stats


def ratios(
    table,
    methods=("grid", "joint_effect"),
    settings: DiscretisationSettings = DiscretisationSettings(),  # noqa: B008 (frozen)
):
    """Time (theirs / ours) and tip error (ours / theirs) against other methods, mean over trials.

    Parameters
    ----------
    table : the table of ``compare_methods``.
    methods : the methods to compare ours with.
    settings : the run's (``max_angle_deg``, the tolerance of its ``optimal`` rows, names the
        columns).

    Returns
    -------
    pandas.DataFrame indexed by method with ``time theirs/ours (<a>°)``, ``error ours(<a>°)/theirs``
    (ours within ``max_angle_deg``), ``error ours(their angle)/theirs`` and ``time theirs/ours
    (their angle)`` (ours within the needle angle of that method's result, ``optimal@<method>``).
    """
    import pandas as pd

    by = table.set_index(["trial", "method"])

    def col(method, name):
        return by.xs(method, level="method")[name]

    a = f"{settings.max_angle_deg:g}°"
    rows = {
        m: {
            f"time theirs/ours ({a})": (col(m, "seconds") / col("optimal", "seconds")).mean(),
            f"error ours({a})/theirs": (
                col("optimal", "tip_error_mm") / col(m, "tip_error_mm")
            ).mean(),
            "error ours(their angle)/theirs": (
                col(f"optimal@{m}", "tip_error_mm") / col(m, "tip_error_mm")
            ).mean(),
            "time theirs/ours (their angle)": (
                col(m, "seconds") / col(f"optimal@{m}", "seconds")
            ).mean(),
        }
        for m in methods
    }
    return pd.DataFrame.from_dict(rows, orient="index")


# --------------------------------------------------------------------------------------------
# comparisons with the thesis (notebook 04: ``report.record``)

_TRIALS_REASON = (
    "trials 6-10 are not printed: ours are five seeded random targets; rounding of trials 1 "
    "and 4 cannot come from their printed inputs"
)
_TIMES_REASON = (
    "the thesis's implementation and machine are not printed; ours is vectorised numpy on 2 cores"
)
_ALGORITHM_2_REASON = (
    "Algorithm 2 as printed reproduces none of Table V's joint-effect rows (notebook 04, the "
    "strict xfail)"
)
#: our method names -> the key part of their ``thesis.value`` names (``discretise_<key>_...``)
_THESIS_VALUE_KEYS = {"rounding": "rounding", "grid": "grid", "joint_effect": "joint"}


def summary_comparisons(
    table,
    settings: DiscretisationSettings = DiscretisationSettings(),  # noqa: B008 (frozen)
) -> list[Comparison]:
    """Table V's summary row: each method's tip error, mean and SD over the trials.

    Parameters
    ----------
    table : the table of ``compare_methods`` (the ten trials: five published, five seeded).
    settings : the run's (``max_angle_deg`` names ours' rows).

    Returns
    -------
    list of ``report.Comparison``: mean and SD for rounding, grid and joint effect beside
    Table V's (documented deviations: trials 6-10 are not printed), then ours within
    ``settings.max_angle_deg`` and ours within each joint-effect result's needle angle (beyond
    the thesis).
    """
    err = table.groupby("method")["tip_error_mm"]
    mean, sd = err.mean(), err.std()
    out = []
    for method, key in _THESIS_VALUE_KEYS.items():
        for stat, ours in (("mean", mean), ("SD", sd)):
            out.append(
                Comparison(
                    f"{method} tip error, {stat} of 10",
                    thesis.value(f"discretise_{key}_error_{stat.lower()}_mm"),
                    float(ours[method]),
                    "mm",
                    "Table V",
                    verdict="documented deviation",
                    reason=_TRIALS_REASON,
                )
            )
    out.append(
        Comparison(
            f"ours ({settings.max_angle_deg:g}°) tip error, mean of 10",
            None,
            float(mean["optimal"]),
            "mm",
            verdict="beyond the thesis",
        )
    )
    out.append(
        Comparison(
            "ours at joint effect's angles, mean of 10",
            thesis.value("discretise_joint_error_mean_mm"),
            float(mean["optimal@joint_effect"]),
            "mm",
            "Table V",
            verdict="beyond the thesis",
            reason="ours within each joint-effect result's own needle angle; never worse",
        )
    )
    return out


def time_comparisons(
    table,
    settings: DiscretisationSettings = DiscretisationSettings(),  # noqa: B008 (frozen)
) -> list[Comparison]:
    """Table V's mean run times of the grid and joint-effect searches beside ours.

    Parameters
    ----------
    table : the table of ``compare_methods``.
    settings : the run's (``max_angle_deg`` names ours' row).

    Returns
    -------
    list of ``report.Comparison``: grid and joint effect (not reproducible: the thesis's
    implementation and machine are not printed), then ours within ``settings.max_angle_deg``
    (beyond the thesis), s.
    """
    seconds = table.groupby("method")["seconds"].mean()
    return [
        Comparison(
            "grid time, mean of 10",
            thesis.value("discretise_grid_time_mean_s"),
            float(seconds["grid"]),
            "s",
            "Table V",
            verdict="not reproducible",
            reason=_TIMES_REASON,
        ),
        Comparison(
            "joint effect time, mean of 10",
            thesis.value("discretise_joint_time_mean_s"),
            float(seconds["joint_effect"]),
            "s",
            "Table V",
            verdict="not reproducible",
            reason=_TIMES_REASON,
        ),
        Comparison(
            f"ours ({settings.max_angle_deg:g}°) time, mean of 10",
            None,
            float(seconds["optimal"]),
            "s",
            verdict="beyond the thesis",
        ),
    ]


def iteration_comparisons(stats) -> list[Comparison]:
    """III-4's joint-effect iteration statistics beside ours, one per row of ``stats``.

    Parameters
    ----------
    stats : the ``stats`` table of ``iteration_statistics`` (columns ``thesis``, ``ours``).

    Returns
    -------
    list of ``report.Comparison`` (not reproducible: Algorithm 2 as printed reproduces none of
    Table V's joint-effect rows).
    """
    return [
        Comparison(
            f"joint effect iterations, {q}",
            float(r.thesis),
            float(r.ours),
            source="III-4",
            verdict="not reproducible",
            reason=_ALGORITHM_2_REASON,
        )
        for q, r in stats.iterrows()
    ]


def pareto_comparisons(match_deg: float, table) -> list[Comparison]:
    """The needle angle ours needs to match the joint effect's mean error, and the largest
    needle angle the joint effect reached, beside Table V's.

    Parameters
    ----------
    match_deg : ``tolerance_for_mean_error`` of the trials' Pareto fronts at Table V's
        joint-effect mean error, deg.
    table : the table of ``compare_methods``.

    Returns
    -------
    list of ``report.Comparison``: the matching angle (beyond the thesis) and our run's largest
    joint-effect needle angle (documented deviation), deg.
    """
    mean_mm = thesis.value("discretise_joint_error_mean_mm")
    max_angle = thesis.value("discretise_joint_max_angle_deg_printed")
    return [
        Comparison(
            "needle angle for ours to match the joint effect's mean error",
            None,
            float(match_deg),
            "deg",
            note=f"the joint effect reached its {mean_mm} mm mean with the needle "
            f"up to {max_angle}° off",
            verdict="beyond the thesis",
        ),
        Comparison(
            "joint effect's largest needle angle, Table V",
            max_angle,
            float(table[table.method == "joint_effect"]["angle_deg"].max()),
            "deg",
            "Table V",
            verdict="documented deviation",
            reason=f"{_ALGORITHM_2_REASON}; our run of it on the same targets",
        ),
    ]
