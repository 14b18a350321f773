"""Experiment III-5, execution half (Fig. 12-13): the planned path run open loop on the twin.

The thesis planned a path to (33.47, 94.32, 23.93) mm along (−0.20, 0.93, −0.32), ran it without
feedback, segmented the needle tip in the real-time slice at each stage, and compared both the
planned path and the segmented tips with the needle found by hand in a 3D evaluation scan
(II-G.5): the planned path was 8.81 ± 1.93 mm (mean orthogonal distance) and 7.48° off the
needle, the segmented tips 1.28 ± 0.61 mm and 4.31° (III-5).

Here, on the twin:

1. **Plan** (``plan_iii5``, ``procedure.plan`` with a given entry): IK at III-5's target and
   direction, the entry where that line enters the phantom's tissue, the Table II pose sequence
   (10 mm stages), its integer steps (the exact optimiser within 2°).
2. **Run** (``run_path_execution``, ``world.open_loop``): the robot error model
   (``world.robot_error``, ``thesis`` preset) turns the commanded steps into the reached poses
   and the physical needle; the
   system's calibration is the truth perturbed by term (f).
3. **Image** every pose with the tip ≥ 10 mm in tissue (II-F: feedback starts there): the slice
   is commanded from the *planned* pose through the *estimated* calibration (``feedback.
   scan_plane``), rendered by the twin from the *physical* needle (``world.realtime``), and
   segmented (``feedback.segment_needle``) with the planned tip and entry as the hint; the
   tip goes back to RBF through the estimated calibration (``NeedleSegment.to_rbf``).
4. **Evaluate** as II-G.5 does (``procedure.evaluate``), in the robot frame the system
   believes in: the "evaluation scan" needle is the physical needle's part in tissue at the
   last pose, seen through the estimated calibration, as a least-squares line. Distances are orthogonal distances of the
   planned tips (entry to target, one per pose) and of the segmented tips to that line: mean and
   SD (population SD, ``ddof=0``); angles are between the planned needle direction (FK) or the
   least-squares line through the segmented tips and the evaluation line.

What is reproduced how: the planned path's 8.81 mm and 7.48° are **consistent by construction**
(the two free terms of the error model, J3's shortfall and the deflection, are fitted to them by
``fit_thesis_preset``). Its SD (1.93 mm) is not fitted and comes out at about 1.57 mm: a
**documented deviation** (the SD grows with the insertion depth, 32 mm in the twin's phantom,
which the thesis does not print). The segmentation's 1.28 ± 0.61 mm and 4.31° are shown beside
ours (about 0.7 mm and 1-2°), a documented deviation: the twin's artefact is ideal and its
needle known.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
from scipy import optimize

from .. import frames, thesis
from ..feedback.needle import NeedleSegment, segment_needle
from ..feedback.scanplane import ScanPlane, SliceSettings, scan_plane
from ..planning.path import DiscretePath, PlannedPath
from ..procedure.evaluate import angle_deg, evaluation_line, fit_line, orthogonal_distances_mm
from ..procedure.preop import Plan, PreopSettings, plan
from ..report import Comparison
from ..robot.kinematics import forward, inverse
from ..robot.model import SUNRAM7, RobotModel
from ..world.realtime import (
    REALTIME_SNR,
    Needle,
    RealtimeFrame,
    RealtimeSettings,
    render_frame,
    tissue_entry_rbf,
)
from ..world.robot_error import (
    TERMS,
    ErrorDraw,
    RobotErrorModel,
    draw_errors,
    error_budget,
    estimated_calibration,
    reached_q,
    true_needle,
)
from ..world.execution import open_loop
from ..world.scans import nominal_pcs_from_rbf
from ..world.scene import Scene, default_scene

__all__ = [
    "ExecutionSettings",
    "ExecutionRun",
    "fit_line",
    "orthogonal_distances_mm",
    "angle_deg",
    "plan_execution",
    "plan_iii5",
    "run_path_execution",
    "path_metrics",
    "comparison_table",
    "execution_comparisons",
    "error_budget_table",
    "seed_spread",
    "fit_thesis_preset",
    "segmentation_accuracy",
    "accuracy_summary",
    "segmentation_comparisons",
    "fig12_data",
    "fig13_data",
]


def _thesis_vector(prefix: str) -> tuple:
    return tuple(thesis.value(f"{prefix}_{a}") for a in "xyz")


@dataclasses.dataclass(frozen=True)
class ExecutionSettings:
    """III-5's run (defaults: the thesis's target and direction, II-D.3's stages).

    Attributes
    ----------
    target_rbf_mm : (3,) III-5's target, RBF mm.
    direction_rbf : (3,) III-5's needle direction (normalised).
    max_angle_deg : orientation tolerance of the discretised target pose (II-E).
    feedback_depth_mm : ticks with the tip at least this deep in tissue are imaged (II-F: 10).
    stepper_hz : the controller's set-point rate (II-D.3: 10 Hz); one frame per tick.
    slice : the real-time slice (``feedback.SliceSettings``: the scanner plane it is turned
        towards, FOV, matrix, thickness).
    realtime : the twin's ``RealtimeSettings`` (SNR ``REALTIME_SNR``).
    """

    target_rbf_mm: tuple = dataclasses.field(default_factory=lambda: _thesis_vector("path_target"))
    direction_rbf: tuple = dataclasses.field(
        default_factory=lambda: _thesis_vector("path_direction")
    )
    max_angle_deg: float = 2.0
    feedback_depth_mm: float = 10.0
    stepper_hz: float = 10.0
    slice: SliceSettings = SliceSettings()
    realtime: RealtimeSettings = RealtimeSettings()


# ------------------------------------------------------------------------------ plan


def plan_execution(
    settings: ExecutionSettings = ExecutionSettings(),
    scene: Scene | None = None,
    model: RobotModel = SUNRAM7,
) -> tuple[PlannedPath, DiscretePath]:
    """III-5's path on the twin's phantom (``procedure.plan`` with the entry where the needle
    line enters the phantom's tissue): the ``(PlannedPath, DiscretePath)``."""
    p = plan_iii5(settings, scene, model)
    return p.path, p.discrete


def plan_iii5(
    settings: ExecutionSettings = ExecutionSettings(),
    scene: Scene | None = None,
    model: RobotModel = SUNRAM7,
) -> Plan:
    """III-5's ``procedure.Plan`` on the twin's phantom: IK at the target, the entry where the
    needle line enters tissue (no scan: ``procedure.plan``'s given-entry rule), the Table II
    sequence and its integer steps."""
    scene = default_scene() if scene is None else scene
    target = np.asarray(settings.target_rbf_mm, float)
    d = frames.unit(settings.direction_rbf, "direction_rbf")
    entry = tissue_entry_rbf(scene, Needle.straight(target, d, 200.0))
    if entry is None:
        raise ValueError(f"the target {target.tolist()} is not inside the phantom's tissue")
    return plan(
        target,
        direction=d,
        entry_rbf_mm=entry,
        settings=PreopSettings(max_angle_deg=settings.max_angle_deg),
        model=model,
    )


# ------------------------------------------------------------------------------ run


@dataclasses.dataclass(frozen=True, eq=False)
class ExecutionRun:
    """One open-loop run of the planned path on the twin.

    Attributes
    ----------
    path, steps : the ``PlannedPath`` and its ``DiscretePath``.
    insertion : (k,) indices of the poses from the entry to the target.
    imaged : (m,) indices of the 10 Hz ticks imaged (``planning.schedule`` rows; the tip
        ≥ ``feedback_depth_mm`` in tissue): the thesis imaged continuously during insertion.
    q_true : (P, 5) reached configurations of the poses, rad/mm.
    needles : the physical ``Needle`` at each imaged tick (RBF, true frame).
    final_needle : the physical ``Needle`` at the last pose (the evaluation scan's).
    imaged_planned_tips_rbf_mm : (m, 3) planned tips of the imaged ticks.
    rbf_from_pcs_true, rbf_from_pcs_estimated : (4, 4) the twin's truth and the calibration.
    planned_tips_rbf_mm : (k, 3) planned tips of the insertion poses (FK of the steps).
    planned_direction_rbf : (3,) planned needle direction.
    observed_line : (point (3,), direction (3,)) the evaluation-scan needle, system's RBF.
    frames : the ``RealtimeFrame`` of each imaged pose.
    planes : the commanded ``ScanPlane`` of each imaged pose.
    segments : the ``NeedleSegment`` (or None) of each frame.
    true_tips_rbf_mm : (m, 3) physical tips of the imaged poses, system's RBF.
    errors : the ``RobotErrorModel``; draw : its ``ErrorDraw``.
    """

    path: PlannedPath
    steps: DiscretePath
    insertion: np.ndarray
    imaged: np.ndarray
    q_true: np.ndarray
    needles: list
    final_needle: Needle
    imaged_planned_tips_rbf_mm: np.ndarray
    rbf_from_pcs_true: np.ndarray
    rbf_from_pcs_estimated: np.ndarray
    planned_tips_rbf_mm: np.ndarray
    planned_direction_rbf: np.ndarray
    observed_line: tuple
    frames: list
    planes: list
    segments: list
    true_tips_rbf_mm: np.ndarray
    errors: RobotErrorModel
    draw: ErrorDraw

    @property
    def segmented_tips_rbf_mm(self) -> np.ndarray:
        """(n, 3) segmented tips in the system's RBF (frames where a needle was found)."""
        tips = [
            s.to_rbf(p, self.rbf_from_pcs_estimated)[0]
            for s, p in zip(self.segments, self.planes, strict=True)
            if s is not None
        ]
        return np.array(tips).reshape(-1, 3)

    @property
    def segmented_mask(self) -> np.ndarray:
        return np.array([s is not None for s in self.segments], dtype=bool)


def run_path_execution(
    rng: np.random.Generator,
    errors: RobotErrorModel | None = None,
    settings: ExecutionSettings = ExecutionSettings(),
    *,
    scene: Scene | None = None,
    draw: ErrorDraw | None = None,
    rbf_from_pcs_true=None,
    render: bool = True,
    model: RobotModel = SUNRAM7,
    planned: tuple | None = None,
) -> ExecutionRun:
    """Run III-5's planned path open loop on the twin (module docstring, steps 1-4).

    Parameters
    ----------
    rng : the run's only source of randomness (error draw, image noise, timestamps); may be
        None when ``draw`` is given and ``render`` is False.
    errors : the robot error model (default ``RobotErrorModel.thesis()``).
    settings : ``ExecutionSettings``.
    scene : the phantom (default ``default_scene()``).
    draw : the random error terms (default: drawn from ``rng``; ``ErrorDraw.nominal()`` for the
        centre).
    rbf_from_pcs_true : the twin's true scanner pose of the robot (default: nominal).
    render : image and segment the imaged poses (False: geometry only, for budgets and fits).
    planned : ``(PlannedPath, DiscretePath)`` to reuse (default: ``plan_execution``).
    """
    errors = RobotErrorModel.thesis() if errors is None else errors
    scene = default_scene() if scene is None else scene
    path, steps = plan_execution(settings, scene, model) if planned is None else planned
    draw = draw_errors(rng) if draw is None else draw
    t_true = (
        frames.invert(nominal_pcs_from_rbf())
        if rbf_from_pcs_true is None
        else frames.check_transform(rbf_from_pcs_true)
    )
    target = np.asarray(settings.target_rbf_mm, float)
    t_est = estimated_calibration(t_true, errors, draw, target)
    to_system = t_est @ frames.invert(t_true)  # true RBF -> the system's RBF
    planned_tips, planned_dirs = forward(steps.q, model)
    insertion = np.arange(path.entry_pose, len(path.q))
    entry_rbf = planned_tips[path.entry_pose]
    # the plan as ``procedure.plan`` gives it (no calibration: the twin's RBF)
    p = Plan(
        rbf_from_pcs=None,
        target_rbf_mm=target,
        entry_rbf_mm=entry_rbf,
        direction=planned_dirs[-1],
        path_steps=steps.steps,
        entry_pose=path.entry_pose,
        q_target=path.q_target,
        calibration_residual_mm=float("nan"),
        path=path,
        discrete=steps,
    )
    # the 10 Hz set-points (II-D.3) from the plan's first pose; the robot error acts tick by
    # tick, J5 loaded in tissue past the planned entry (the rule the preset is fitted with)
    run = open_loop(
        p, scene, errors, draw, model=model, stepper_hz=settings.stepper_hz, tissue="plan"
    )
    sched, tick_q_true, q_true = run.schedule, run.q_reached, run.q_poses
    tick_q = model.q_from_steps(sched.setpoints)
    tick_tips = forward(tick_q, model)[0]
    tick_depth = (tick_tips - entry_rbf) @ planned_dirs[-1]
    inserting = sched.pose > path.entry_pose
    final_needle = run.needle
    observed_line = evaluation_line(
        final_needle.sample(0.5), tissue_entry_rbf(scene, final_needle), to_system
    )
    # continuous imaging (III-5, Fig. 13): one frame per tick once the tip is 10 mm in tissue
    imaged = np.flatnonzero(inserting & (tick_depth >= settings.feedback_depth_mm - 1e-6))
    needles = [true_needle(tick_q_true[i], scene, errors, model) for i in imaged]
    frames_, planes, segments = [], [], []
    if render:
        latency = settings.realtime.sequence
        for n, i in enumerate(imaged):
            plane = scan_plane(
                tick_q[i],
                t_est,
                model=model,
                **settings.slice.keywords(),
            )
            acquired = float(sched.times_s[i])
            frame = render_frame(
                scene,
                plane,
                t_true,
                needles[n],
                rng,
                settings.realtime,
                acquired_s=acquired,
                delivered_s=acquired + rng.uniform(latency.latency_min_s, latency.latency_max_s),
            )
            hint_tip, _ = plane.pixel_from_rbf(tick_tips[i], t_est)
            hint_base, _ = plane.pixel_from_rbf(entry_rbf, t_est)
            segments.append(
                segment_needle(frame.pixels, plane.pixel_spacing_mm, hint=(hint_tip, hint_base))
            )
            frames_.append(frame)
            planes.append(plane)
    true_tips = frames.apply(to_system, np.array([n.tip_rbf_mm for n in needles]))
    return ExecutionRun(
        path=path,
        steps=steps,
        insertion=insertion,
        imaged=imaged,
        q_true=q_true,
        needles=needles,
        final_needle=final_needle,
        imaged_planned_tips_rbf_mm=tick_tips[imaged],
        rbf_from_pcs_true=t_true,
        rbf_from_pcs_estimated=t_est,
        planned_tips_rbf_mm=planned_tips[insertion],
        planned_direction_rbf=planned_dirs[-1],
        observed_line=observed_line,
        frames=frames_,
        planes=planes,
        segments=segments,
        true_tips_rbf_mm=true_tips.reshape(-1, 3),
        errors=errors,
        draw=draw,
    )


def path_metrics(run: ExecutionRun) -> dict:
    """II-G.5's numbers of one run: planned and segmented distances (mm) and angles (deg)."""
    point, direction = run.observed_line
    dist = orthogonal_distances_mm(run.planned_tips_rbf_mm, point, direction)
    out = {
        "planned_distance_mean_mm": float(dist.mean()),
        "planned_distance_sd_mm": float(dist.std()),
        "planned_angle_deg": float(angle_deg(run.planned_direction_rbf, direction)),
        "planned_tip_error_mm": float(
            np.linalg.norm(run.planned_tips_rbf_mm[-1] - run.true_tips_rbf_mm[-1])
        )
        if len(run.true_tips_rbf_mm)
        else float("nan"),
    }
    seg = run.segmented_tips_rbf_mm
    if len(seg):
        sd = orthogonal_distances_mm(seg, point, direction)
        truth = run.true_tips_rbf_mm[run.segmented_mask]
        out.update(
            segmented_distance_mean_mm=float(sd.mean()),
            segmented_distance_sd_mm=float(sd.std()),
            segmented_angle_deg=float(angle_deg(fit_line(seg)[1], direction))
            if len(seg) >= 2
            else np.nan,
            segmented_tip_error_median_mm=float(np.median(np.linalg.norm(seg - truth, axis=1))),
            frames_segmented=int(len(seg)),
            frames_imaged=int(len(run.segments)),
        )
    return out


def comparison_table(run: ExecutionRun) -> pd.DataFrame:
    """III-5's published numbers (with the SDs) beside this run's, each with its verdict
    (the ``report`` vocabulary) and the reason."""
    m = path_metrics(run)
    fitted = "the J3 shortfall and deflection terms are fitted to this number"
    seg = (
        "the twin's artefact is ideal (no distortion) and the physical needle is known; the "
        "thesis's 1.28 mm / 4.31° are a YOLOv8 model on a real phantom against a hand-picked "
        "needle"
    )
    rows = [
        (
            "planned path: mean orthogonal distance",
            "path_planned_distance_mean",
            "planned_distance_mean_mm",
            "mm",
            "consistent by construction",
            fitted,
        ),
        (
            "planned path: SD of the distance",
            "path_planned_distance_sd",
            "planned_distance_sd_mm",
            "mm",
            "documented deviation",
            "not fitted: it grows with the insertion depth, 32 mm in our phantom; the thesis's "
            "depth is not printed",
        ),
        (
            "planned path: angle",
            "path_planned_angle",
            "planned_angle_deg",
            "deg",
            "consistent by construction",
            fitted,
        ),
        (
            "segmented tips: mean orthogonal distance",
            "path_segmented_distance_mean",
            "segmented_distance_mean_mm",
            "mm",
            "documented deviation",
            seg,
        ),
        (
            "segmented tips: SD of the distance",
            "path_segmented_distance_sd",
            "segmented_distance_sd_mm",
            "mm",
            "documented deviation",
            seg,
        ),
        (
            "segmented tips: angle of their line",
            "path_segmented_angle",
            "segmented_angle_deg",
            "deg",
            "documented deviation",
            seg,
        ),
    ]
    return pd.DataFrame(
        [
            {
                "quantity": q,
                "thesis": thesis.value(k),
                "ours": m.get(ours, np.nan),
                "unit": u,
                "verdict": v,
                "reason": r,
            }
            for q, k, ours, u, v, r in rows
        ]
    )


#: the tolerance of the two fitted numbers (mm and deg): the fit's own precision
FITTED_TOLERANCE = 0.02


def execution_comparisons(table: pd.DataFrame) -> list[Comparison]:
    """III-5's numbers beside this run's, one per row of ``comparison_table``.

    Parameters
    ----------
    table : ``comparison_table`` of a run (columns ``quantity``, ``thesis``, ``ours``,
        ``unit``, ``verdict``, ``reason``).

    Returns
    -------
    list of ``report.Comparison`` with the table's verdicts and reasons, source III-5; the
    consistent-by-construction rows within ``FITTED_TOLERANCE``.
    """
    return [
        Comparison(
            row.quantity,
            row.thesis,
            row.ours,
            row.unit,
            "III-5",
            verdict=row.verdict,
            tolerance=FITTED_TOLERANCE if row.verdict == "consistent by construction" else None,
            reason=row.reason,
        )
        for row in table.itertuples()
    ]


# ------------------------------------------------------------------------------ budget, spread


def _geometry_metrics(errors, settings, scene, planned, draws) -> dict:
    vals = [
        path_metrics(
            run_path_execution(
                None, errors, settings, scene=scene, draw=d, render=False, planned=planned
            )
        )
        for d in draws
    ]
    return {
        "distance_mean_mm": float(np.mean([v["planned_distance_mean_mm"] for v in vals])),
        "angle_deg": float(np.mean([v["planned_angle_deg"] for v in vals])),
        "tip_error_mm": float(np.mean([v["planned_tip_error_mm"] for v in vals])),
    }


def error_budget_table(
    rng: np.random.Generator,
    errors: RobotErrorModel | None = None,
    settings: ExecutionSettings = ExecutionSettings(),
    n_draws: int = 40,
    scene: Scene | None = None,
) -> pd.DataFrame:
    """Each error term's contribution to the planned path's distance, angle and tip error.

    Every model (each term alone, all but each term, all, none) is run on the same
    ``n_draws`` random draws (geometry only) and averaged: "only" is what the term does by
    itself, "without" what is left when it is removed. The row ``all`` holds the full model
    under "only" and a perfect robot under "without".
    """
    errors = RobotErrorModel.thesis() if errors is None else errors
    scene = default_scene() if scene is None else scene
    planned = plan_execution(settings, scene)
    draws = [draw_errors(rng) for _ in range(n_draws)]
    rows = error_budget(
        lambda e: _geometry_metrics(e, settings, scene, planned, draws), errors, TERMS
    )
    return pd.DataFrame(rows).set_index("term").round(3)


def seed_spread(
    rng: np.random.Generator,
    n_runs: int = 100,
    errors: RobotErrorModel | None = None,
    settings: ExecutionSettings = ExecutionSettings(),
    scene: Scene | None = None,
) -> pd.DataFrame:
    """The planned path's metrics over ``n_runs`` random draws of the error model (geometry
    only): how much one run (the thesis's single trial) can vary."""
    errors = RobotErrorModel.thesis() if errors is None else errors
    scene = default_scene() if scene is None else scene
    planned = plan_execution(settings, scene)
    rows = [
        path_metrics(
            run_path_execution(
                None,
                errors,
                settings,
                scene=scene,
                draw=draw_errors(rng),
                render=False,
                planned=planned,
            )
        )
        for _ in range(n_runs)
    ]
    return pd.DataFrame(rows)


def fit_thesis_preset(
    settings: ExecutionSettings = ExecutionSettings(), scene: Scene | None = None
) -> dict:
    """Refit the ``thesis`` preset's two free terms to III-5 (nominal draw, geometry only).

    J3's shortfall (c) and the deflection (e) are chosen by least squares so that the planned
    path's mean orthogonal distance and angle are the thesis's 8.81 mm and 7.48°.

    Returns
    -------
    dict with ``j3_shortfall_steps``, ``deflection_mm_at_50mm`` and the metrics they give.
    """
    scene = default_scene() if scene is None else scene
    planned = plan_execution(settings, scene)
    goal = np.array(
        [thesis.value("path_planned_distance_mean"), thesis.value("path_planned_angle")]
    )
    base = RobotErrorModel.thesis()

    def metrics(x):
        e = dataclasses.replace(
            base, j3_shortfall_steps=float(x[0]), deflection_mm_at_50mm=float(x[1])
        )
        m = path_metrics(
            run_path_execution(
                None,
                e,
                settings,
                scene=scene,
                draw=ErrorDraw.nominal(),
                render=False,
                planned=planned,
            )
        )
        return m

    def residual(x):
        m = metrics(x)
        return np.array([m["planned_distance_mean_mm"], m["planned_angle_deg"]]) - goal

    # the metrics are piecewise smooth (the entry is found by sampling the needle line every
    # 0.1 mm): finite differences over 2 % of each value, not machine epsilon
    sol = optimize.least_squares(
        residual,
        x0=[max(base.j3_shortfall_steps, 1.0), max(base.deflection_mm_at_50mm, 1.0)],
        bounds=([0, 0], [30, 20]),
        diff_step=0.02,
        xtol=1e-10,
        ftol=1e-10,
    )
    m = metrics(sol.x)
    return {"j3_shortfall_steps": float(sol.x[0]), "deflection_mm_at_50mm": float(sol.x[1]), **m}


# ------------------------------------------------------------------------------ segmentation


def segmentation_accuracy(
    rng: np.random.Generator,
    n_frames: int = 200,
    snr: float = REALTIME_SNR,
    errors: RobotErrorModel | None = None,
    settings: ExecutionSettings = ExecutionSettings(),
    scene: Scene | None = None,
    with_empty: bool = True,
) -> pd.DataFrame:
    """The segmenter on the twin at ``snr``, against the *physical* needle.

    Each frame: a random target in the phantom's tissue (10-45 mm deep), a random reachable
    needle direction within 25° of +y, its steps, the reached pose and needle under ``errors``
    (a fresh draw per frame), the slice commanded from the planned pose through the estimated
    calibration, and the segmentation with the plan as hint. With ``with_empty`` each frame has
    a twin without the needle (which must give None).

    Returns
    -------
    one row per frame: ``found``, ``tip_error_mm`` (3D, segmented tip in PCS vs the physical
    tip), ``tip_error_in_plane_mm`` (vs the tip's projection), ``tip_offset_mm`` (the
    physical tip's distance from the slice), ``base_error_mm`` (in-plane, vs the entry's
    projection), ``empty_found`` (a needle reported on the frame without one).
    """
    errors = RobotErrorModel.thesis() if errors is None else errors
    scene = default_scene() if scene is None else scene
    rt = dataclasses.replace(settings.realtime, snr=snr)
    t_true = frames.invert(nominal_pcs_from_rbf())
    rows = []
    attempts = 0
    while len(rows) < n_frames and attempts < 50 * n_frames:
        attempts += 1
        d = np.array([0.0, 1.0, 0.0]) + rng.normal(0.0, 0.2, 3)
        d /= np.linalg.norm(d)
        if np.degrees(np.arccos(d[1])) > 25:
            continue
        br = scene.breast
        target = br.centre_rbf_mm + rng.uniform(-0.6, 0.6, 3) * br.semi_axes_mm
        entry = tissue_entry_rbf(scene, Needle.straight(target, d, 200.0))
        if entry is None:
            continue
        depth = float((target - entry) @ d)
        if not 10.0 <= depth <= 45.0:
            continue
        try:
            q = inverse(target, d)
        except ValueError:
            continue
        steps = SUNRAM7.steps_from_q(q)
        if not SUNRAM7.within_limits(SUNRAM7.q_from_steps(steps)):
            continue
        draw = draw_errors(rng)
        home = SUNRAM7.steps_from_q(SUNRAM7.home_q)
        seq = np.stack([home, steps])
        q_true = reached_q(seq, errors, draw, [False, True])[-1]
        needle = true_needle(q_true, scene, errors)
        t_est = estimated_calibration(t_true, errors, draw, target)
        q_cmd = SUNRAM7.q_from_steps(steps)
        plane = scan_plane(q_cmd, t_est, **settings.slice.keywords())
        frame = render_frame(scene, plane, t_true, needle, rng, rt)
        if not frame.truth.needle_in_tissue:
            continue
        tip_plan = forward(q_cmd)[0]
        hint = (plane.pixel_from_rbf(tip_plan, t_est)[0], plane.pixel_from_rbf(entry, t_est)[0])
        seg = segment_needle(frame.pixels, plane.pixel_spacing_mm, hint=hint)
        row = {"found": seg is not None, "tip_offset_mm": abs(frame.truth.tip_offset_mm)}
        tip_pcs_true = frames.apply(frames.invert(t_true), needle.tip_rbf_mm)
        if seg is not None:
            sp = plane.pixel_spacing_mm
            tip_pcs, _ = seg.to_pcs(plane)
            row["tip_error_mm"] = float(np.linalg.norm(tip_pcs - tip_pcs_true))
            row["tip_error_in_plane_mm"] = float(
                np.linalg.norm((seg.tip_px - frame.truth.tip_px) * sp)
            )
            row["base_error_mm"] = float(np.linalg.norm((seg.base_px - frame.truth.entry_px) * sp))
            row["confidence"] = seg.confidence
        if with_empty:
            empty = render_frame(scene, plane, t_true, None, rng, rt, with_truth=False)
            row["empty_found"] = (
                segment_needle(empty.pixels, plane.pixel_spacing_mm, hint=hint) is not None
            )
        rows.append(row)
    return pd.DataFrame(rows)


def accuracy_summary(table: pd.DataFrame) -> pd.Series:
    """Median and 95th percentile of the tip errors, detection and false-positive rates."""
    found = table[table["found"]]
    out = {
        "frames": len(table),
        "found (%)": 100.0 * table["found"].mean(),
        "tip error median (mm)": found["tip_error_mm"].median(),
        "tip error 95 % (mm)": found["tip_error_mm"].quantile(0.95),
        "in-plane tip error median (mm)": found["tip_error_in_plane_mm"].median(),
        "in-plane tip error 95 % (mm)": found["tip_error_in_plane_mm"].quantile(0.95),
        "tip distance from the slice median (mm)": table["tip_offset_mm"].median(),
        "base error median (mm)": found["base_error_mm"].median(),
    }
    if "empty_found" in table:
        out["needle reported without one (%)"] = 100.0 * table["empty_found"].mean()
    return pd.Series(out).round(3)


def segmentation_comparisons(summary: pd.Series) -> list[Comparison]:
    """The segmenter's tip error on the twin (median and 95th percentile): beyond the thesis.

    Parameters
    ----------
    summary : ``accuracy_summary`` of ``segmentation_accuracy``.

    Returns
    -------
    list of ``report.Comparison``, mm.
    """
    return [
        Comparison(
            "segmentation tip error, median (twin, SNR 10, vs the physical needle)",
            None,
            float(summary["tip error median (mm)"]),
            "mm",
            "II-F",
            verdict="beyond the thesis",
        ),
        Comparison(
            "segmentation tip error, 95th percentile",
            None,
            float(summary["tip error 95 % (mm)"]),
            "mm",
            "II-F",
            verdict="beyond the thesis",
        ),
    ]


# ------------------------------------------------------------------------------ figures' data


def fig13_data(run: ExecutionRun) -> dict:
    """Fig. 13's lines in the system's RBF: the planned path (green), the segmented tips and
    their least-squares line (red), the evaluation-scan needle (purple), mm."""
    point, direction = run.observed_line
    seg = run.segmented_tips_rbf_mm
    span = run.planned_tips_rbf_mm
    s = (span - point) @ direction
    observed = point + np.outer(np.linspace(s.min(), s.max(), 2), direction)
    out = {
        "planned_tips_rbf_mm": run.planned_tips_rbf_mm,
        "observed_rbf_mm": observed,
        "segmented_tips_rbf_mm": seg,
        "true_tips_rbf_mm": run.true_tips_rbf_mm,
    }
    if len(seg) >= 2:
        c, d = fit_line(seg)
        t = (seg - c) @ d
        out["segmented_line_rbf_mm"] = c + np.outer([t.min(), t.max()], d)
    return out


def fig12_data(run: ExecutionRun, index: int = -1) -> tuple[RealtimeFrame, ScanPlane, dict]:
    """One imaged frame, its plane, and the planned path and segmentation in its pixels."""
    frame = run.frames[index]
    plane = run.planes[index]
    rc, _ = plane.pixel_from_rbf(run.planned_tips_rbf_mm, run.rbf_from_pcs_estimated)
    seg: NeedleSegment | None = run.segments[index]
    return (
        frame,
        plane,
        {
            "planned_px": rc,
            "segment": seg,
            "true_tip_px": frame.truth.tip_px,
            "true_entry_px": frame.truth.entry_px,
        },
    )
