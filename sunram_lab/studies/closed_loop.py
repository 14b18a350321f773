"""Whole simulated biopsy procedures, open loop and with the loop closed (II-F, IV-F).

The thesis ran its path open loop and replayed the filter afterwards (III-5, III-6); it proposes
closing the loop and does not (II-F, last paragraph; IV-F). Here each procedure runs on the twin
from start to end, seeded by one integer:

1. **Calibration scan** (``world.scans.render_calibration_scan``, a random scanner pose, the
   thesis's 1.5 mm voxels) and **automatic calibration** (``calibration.calibrate``).
2. **Target**: one of the phantom's lesions (drawn by the seed), picked at its centre in the scan
   (PCS) and taken to RBF through the calibration.
3. **Plan** (``procedure.plan``): the breast surface from the scan, the entry by Algorithm 1
   inside the IK workspace mask (``procedure.workspace_map``, once per process), the Table II
   pose sequence, **discretised** (exact optimiser).
4. **Execute** on the twin's robot (``twin.devices.SimulatedRobot``, error model preset
   ``thesis`` by default): open loop (``world.open_loop``: every pose of the plan as
   commanded, from home) or closed
   (``procedure.intraop.run_loop`` with the twin's scanner: late frames, dropped frames, the
   classical segmenter).

The system's calibration is the automatic one, perturbed by the error model's term (f): the
twin's scans are cleaner than the thesis's (the calibration's own error here is about 0.1 mm
against III-5's 0.47 mm), so (f) puts the thesis's calibration error back.

Per procedure: ``final_tip_error_mm`` (the physical tip to the lesion centre, true frame),
``target_error_mm`` (the physical tip, seen through the system's calibration, to the planned
target), ``path_error_mm`` (the feed-forward path error: mean orthogonal distance of the planned
insertion tips from the needle of the open-loop run, ``procedure.evaluation_line``, II-G.5's
measure; the same for both loops
of one seed), ``reinsertions``, ``seconds`` (simulated procedure time: the robot's 10 Hz moves
and the frames' latency, so it does not depend on the machine) and ``compute_s`` (wall time, not
part of the reproducible numbers).

What is shared: steps 1 depend on the seed, the voxel and the lesions only (``prepare_scan``),
not on the world; 2-3 and the feed-forward run not on the loop. ``run_seed`` runs one seed's
loops on one preparation, ``run_variants`` one seed's policies, ``run_shared`` one seed's worlds
(or any settings with the same ``scan_key``) on one scan and calibration: the rows are those of
separate runs, bit for bit (tests/studies), and notebook 06's three worlds calibrate each seed's
scan once instead of three times (its CI run's world sweep 53 → 30 s).

Never a claim without a measurement (issue 19): every row also carries the loop's ``outcome``
(``feedback.policy.OUTCOMES``), ``verified``, ``measured_stages``, ``estimated_error_mm`` (the
estimated tip's distance from the target) and ``estimate_bound_mm`` (its 95 % bound). The open
loop measures nothing: its outcome is ``"unverified"``, ``verified`` False, no stage measured and
no estimate (NaN). A procedure counts as a success (``summary``, ``paired_table``) only when it is
verified *and* its true tip error is within the threshold; ``false_verified`` counts the
verified ones whose true error is over 2 mm (issue 19's targets: none).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pandas as pd

from .. import frames
from ..errors import FeedbackError
from ..feedback.lesion import LesionSpec
from ..feedback.needle import classical_segmenter
from ..feedback.needle_finder import NeedleFinder
from ..feedback.policy import LOOP_KALMAN, LoopPolicy
from ..feedback.scanplane import SliceSettings
from ..procedure.evaluate import evaluation_line, path_error_mm, tip_error_mm
from ..procedure.intraop import run_loop
from ..procedure.needle_calibration import calibrate_segmenter, calibration_pose
from ..procedure.preop import PreopSettings, calibrate_scan, plan, workspace_map
from ..robot.kinematics import forward
from ..robot.model import SUNRAM7
from ..twin.devices import SimClock, SimulatedRobot, SimulatedScanner
from ..world.execution import open_loop
from ..world.needle_phantom import needle_in_phantom
from ..world.realtime import RealtimeSettings, tissue_entry_rbf
from ..world.robot_error import RobotErrorModel, draw_errors, estimated_calibration
from ..world.scans import ScanRecipe, render_calibration_scan
from ..world.scene import default_scene, drawn_lesions
from ..world.spec import World

__all__ = [
    "PRESETS",
    "LOOPS",
    "ProcedureSettings",
    "run_procedure",
    "run_seed",
    "run_procedures",
    "run_variants",
    "summary",
    "paired_table",
    "share_below",
    "FALSE_VERIFIED_MM",
    "calibrate_finder",
]

#: a verified procedure whose true tip error is larger than this is a false verification, mm
#: (issue 19's targets table)
FALSE_VERIFIED_MM = 2.0

#: the robot error presets by name (``sunram-lab simulate --preset``)
PRESETS = {
    "thesis": RobotErrorModel.thesis,
    "ideal": RobotErrorModel,
}
LOOPS = ("open", "closed")
SEGMENTERS = ("classical", "finder")


@dataclasses.dataclass(frozen=True)
class ProcedureSettings:
    """One simulated procedure's settings (defaults: the thesis's set-up).

    Attributes
    ----------
    preset : robot error preset (``PRESETS``).
    voxel_mm : calibration scan voxels, mm (thesis: 1.5 mm isotropic).
    workspace_threshold : IK quality mask of Algorithm 1 (IV-A: 0.4).
    max_angle_deg : orientation tolerance of the discretised target pose (II-E).
    policy : the closed loop's ``LoopPolicy``.
    drop_rate : probability that a real-time frame is lost.
    slice : the real-time slice (``feedback.SliceSettings``).
    segmenter : "classical" (``feedback.classical_segmenter``: one frame at a time, the tip at
        the bloom) or "finder" (``feedback.needle_finder.NeedleFinder``, one per procedure: the
        tip from where the shaft's void ends with the bloom as evidence, bubbles and tracks
        told apart by the hint, by what changed since the last frame through the same plane
        and by continuity along the shaft; a frame it cannot tell is "ambiguous", never
        guessed; its counts are the row's ``segmentation``).
    artefact_calibration : with the finder, this needle's artefact offset is measured before
        the procedure (issue 19.4, ``calibrate_finder``: the needle held at a known depth in
        air-free tissue, ``ARTEFACT_FRAMES`` frames through it) and undone in every frame;
        False: the finder takes the tip where the artefact shows it.
    track_lesion : the loop follows the lesion in its frames and aims (and verifies) at where
        it is now (``feedback.lesion.LesionWatch``; the lesion's radius and polarity from the
        phantom, as a planning scan gives them); the row's ``lesion_sightings`` and
        ``lesion_displacement_mm`` say what it measured.
    lesions : "phantom" (the default phantom's three lesions, the seed picks one) or "drawn"
        (each procedure's lesions moved up to 10 mm and their radii drawn from 3.5-6 mm,
        ``world.scene.drawn_lesions``, from the procedure's own seed: an evaluation then meets
        a new lesion in every procedure).
    realtime : the twin's ``RealtimeSettings`` (SNR, artefact, 30 Hz, 150-350 ms latency).
    stepper_hz : the controller's set-point rate (II-D.3: 10 Hz).
    world : the twin's ``world.spec.World`` (or a preset name / world file): None is the
        world of ``preset`` ("thesis": today's twin, "ideal": a perfect robot) with
        ``drop_rate`` and ``realtime`` as given; a world sets the robot's errors, the frames
        (SNR, artefact, latency on top of ``realtime``), the drop rate, the reported plane,
        the table shift and the target pick. The calibration term (f) stays ``preset``'s.
    """

    preset: str = "thesis"
    voxel_mm: tuple = (1.5, 1.5, 1.5)
    workspace_threshold: float = 0.4
    max_angle_deg: float = 2.0
    policy: LoopPolicy = LoopPolicy()
    drop_rate: float = 0.1
    slice: SliceSettings = SliceSettings()
    segmenter: str = "classical"
    artefact_calibration: bool = False
    track_lesion: bool = False
    lesions: str = "phantom"
    realtime: RealtimeSettings = RealtimeSettings()
    stepper_hz: float = 10.0
    world: World | str | None = None

    def __post_init__(self):
        if self.segmenter not in SEGMENTERS:
            raise ValueError(
                f"segmenter: expected one of {SEGMENTERS}, got {self.segmenter!r}"
            )
        if self.lesions not in ("phantom", "drawn"):
            raise ValueError(f"lesions: expected 'phantom' or 'drawn', got {self.lesions!r}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {self.preset!r}")
        if not 0.0 <= self.drop_rate < 1.0:
            raise ValueError(f"drop_rate: expected a probability in [0, 1), got {self.drop_rate}")
        if self.world is not None:
            object.__setattr__(self, "world", World.named(self.world).require_modelled())

    @property
    def the_world(self) -> World:
        """The world the procedures run in (``world``, else ``preset``'s)."""
        return World.preset(self.preset) if self.world is None else self.world


def run_procedure(
    seed: int,
    loop: str = "closed",
    settings: ProcedureSettings = ProcedureSettings(),  # noqa: B008 (frozen)
    *,
    frame_drop=None,
    keep: bool = False,
) -> dict:
    """One whole simulated procedure (module docstring), seeded by ``seed``.

    Parameters
    ----------
    seed : the procedure's only source of randomness (scan, lesion, robot errors, images).
    loop : "open" or "closed".
    settings : ``ProcedureSettings``.
    frame_drop : overrides ``settings.drop_rate``: a probability or a callable ``index -> bool``.
    keep : also return the twin's objects (``"run"``: robot, scanner, loop result, plan, ...).

    Returns
    -------
    dict with ``seed, loop, lesion, final_tip_error_mm, lesion_moved_mm, target_error_mm,
    path_error_mm, reinsertions, seconds, compute_s, outcome, verified, measured_stages,
    estimated_error_mm, estimate_bound_mm, drawn`` (``final_tip_error_mm`` to the lesion where
    it is at the end, ``lesion_moved_mm`` how far the needle moved it there, ``world.tissue``;
    ``drawn``: the world's values this procedure drew, ``world.spec.Drawn.to_dict``; and
    ``run`` with ``keep``). The open loop measures nothing: ``outcome`` "unverified",
    ``verified`` False, ``measured_stages`` 0, the estimate's error and bound NaN.
    """
    if loop not in LOOPS:
        raise ValueError(f"loop: expected one of {LOOPS}, got {loop!r}")
    return _execute(_prepare(seed, settings), loop, frame_drop=frame_drop, keep=keep)


def run_seed(
    seed: int,
    loops=LOOPS,
    settings: ProcedureSettings = ProcedureSettings(),  # noqa: B008 (frozen)
) -> list:
    """``run_procedure`` of one seed for each of ``loops``, the scan, calibration, plan and
    feed-forward run made once and shared (they do not depend on the loop): the rows are
    those ``run_procedure`` gives loop by loop."""
    loops = (loops,) if isinstance(loops, str) else tuple(loops)
    bad = [lp for lp in loops if lp not in LOOPS]
    if bad:
        raise ValueError(f"loops: expected some of {LOOPS}, got {bad}")
    prep = _prepare(seed, settings)
    return [_execute(prep, lp) for lp in loops]


def scan_key(settings: ProcedureSettings) -> tuple:
    """What a seed's scan and calibration depend on besides the seed (``prepare_scan``):
    settings with the same key share them."""
    return (tuple(settings.voxel_mm), settings.lesions)


def prepare_scan(seed: int, settings: ProcedureSettings) -> dict:
    """A seed's phantom, its planning scan and the scan's calibration (module docstring, 1-2):
    ``{"key", "scene", "volume", "truth", "cal"}``. They depend on the seed and ``scan_key``
    only, not on the world (its fields act on the robot, the live frames and the pick), so
    one seed's worlds share them (``run_shared``); the draws are those ``_prepare`` makes."""
    ss = np.random.SeedSequence(int(seed))
    s_scan = ss.spawn(5)[0]  # the streams _prepare spawns, in its order
    scene = default_scene()
    if settings.lesions == "drawn":  # a sixth stream: the first five draw as before
        scene = drawn_lesions(scene, np.random.default_rng(ss.spawn(1)[0]))
    recipe = ScanRecipe(
        name=f"procedure-{seed}",
        seed=int(s_scan.generate_state(1)[0]),
        voxel_mm=settings.voxel_mm,
    )
    volume, truth = render_calibration_scan(recipe, scene)
    _, cal = calibrate_scan(volume)
    return dict(key=scan_key(settings), scene=scene, volume=volume, truth=truth, cal=cal)


def _prepare(seed: int, settings: ProcedureSettings, scan: dict | None = None) -> dict:
    """Everything of one seed's procedure before the robot moves (module docstring, 1-3, and
    the feed-forward run that II-G.5's path error is measured on); ``scan`` a
    ``prepare_scan`` of this seed with the same ``scan_key`` (None: made here)."""
    wall = time.perf_counter()
    model = SUNRAM7
    ss = np.random.SeedSequence(int(seed))
    _, s_lesion, s_err, s_image, s_world = ss.spawn(5)  # the first (the scan's): prepare_scan
    drawn = settings.the_world.draw(np.random.default_rng(s_world))
    if scan is None:
        scan = prepare_scan(seed, settings)
    elif scan["key"] != scan_key(settings):
        raise ValueError(
            f"scan: made for {scan['key']} (voxel, lesions), these settings need "
            f"{scan_key(settings)}: prepare_scan(seed, settings)"
        )
    scene, volume, truth, cal = scan["scene"], scan["volume"], scan["truth"], scan["cal"]
    errors = drawn.robot_errors(calibration_from=PRESETS[settings.preset]())
    draw = draw_errors(np.random.default_rng(s_err))
    lesion = int(np.random.default_rng(s_lesion).integers(len(truth.lesion_radii_mm)))
    t_true = truth.rbf_from_pcs
    # the system's calibration: the automatic one, perturbed by term (f) about the target
    target_cal = frames.apply(cal.rbf_from_pcs, truth.lesions_pcs_mm[lesion])
    t_sys = estimated_calibration(cal.rbf_from_pcs, errors, draw, target_cal)
    to_system = t_sys @ frames.invert(t_true)
    # the target the system aims at: the lesion picked in the scan, through its calibration
    target_sys = frames.apply(t_sys, drawn.picked_target_pcs(truth.lesions_pcs_mm[lesion]))
    p = plan(
        target_sys,
        scan=volume,
        calibration=cal,
        rbf_from_pcs=t_sys,
        workspace=workspace_map(),
        settings=PreopSettings(
            workspace_threshold=settings.workspace_threshold, max_angle_deg=settings.max_angle_deg
        ),
        model=model,
    )
    path, discrete, entry = p.path, p.discrete, p.entry

    # the feed-forward run (open loop) from home: its path error is II-G.5's measure
    home = model.steps_from_q(model.home_q)
    ff = open_loop(
        p, scene, errors, draw, model=model, stepper_hz=settings.stepper_hz, start_steps=home
    )
    line = evaluation_line(ff.needle.sample(0.5), tissue_entry_rbf(scene, ff.needle), to_system)
    path_error = path_error_mm(forward(discrete.q[path.entry_pose :], model)[0], line)

    return dict(
        seed=int(seed), settings=settings, wall=wall, model=model, s_image=s_image,
        drawn=drawn, scene=scene, volume=volume, truth=truth, cal=cal, errors=errors,
        draw=draw, lesion=lesion, t_true=t_true, t_sys=t_sys, to_system=to_system,
        target_sys=target_sys, p=p, path=path, discrete=discrete, entry=entry, ff=ff,
        path_error=path_error, prep_s=time.perf_counter() - wall,
    )  # fmt: skip


def _execute(prep: dict, loop: str, *, frame_drop=None, keep: bool = False) -> dict:
    """One loop of a prepared procedure (module docstring, 4): its row."""
    wall = time.perf_counter()
    settings, model, seed = prep["settings"], prep["model"], prep["seed"]
    drawn, scene, truth, lesion = prep["drawn"], prep["scene"], prep["truth"], prep["lesion"]
    errors, draw, t_true, t_sys = prep["errors"], prep["draw"], prep["t_true"], prep["t_sys"]
    to_system, target_sys, p, ff = prep["to_system"], prep["target_sys"], prep["p"], prep["ff"]
    path, discrete, entry, cal = prep["path"], prep["discrete"], prep["entry"], prep["cal"]
    path_error, s_image = prep["path_error"], prep["s_image"]
    # world.tissue (None: today's twin), made anew for each loop: it holds the insertions' tracks
    tissue = drawn.tissue(scene, seed, (p.entry_rbf_mm, p.target_rbf_mm))

    result = None
    if loop == "open":
        robot, seconds, needle = ff, ff.seconds, ff.needle
        reinsertions = 0
    else:
        clock = SimClock()
        robot = SimulatedRobot(scene, errors, draw, clock, model, stepper_hz=settings.stepper_hz,
                               tissue=tissue)
        drop = settings.drop_rate if settings.world is None else drawn.drop_rate
        drop = drop if frame_drop is None else frame_drop
        scanner = SimulatedScanner(
            scene,
            drawn.live_rbf_from_pcs(t_true),
            robot,
            clock,
            np.random.default_rng(s_image),
            drawn.realtime_settings(settings.realtime),
            drop,
            reported_plane_decimals=drawn.reported_plane_decimals,
        )
        segmenter = classical_segmenter
        if settings.segmenter == "finder":
            segmenter = NeedleFinder()
            if settings.artefact_calibration:  # issue 19.4: before the procedure
                calibrate_finder(segmenter, prep)
        result = run_loop(
            robot,
            scanner,
            segmenter,
            discrete.steps,
            path.entry_pose,
            path.q_target,
            t_sys,
            clock=clock,
            policy=settings.policy,
            kalman=LOOP_KALMAN,
            model=model,
            plane_settings=settings.slice.keywords(),
            lesion=LesionSpec(
                float(scene.lesions.radii_mm[lesion]),
                "bright" if scene.lesions.signals[lesion] > 1.0 else "dark",
            )
            if settings.track_lesion
            else None,
        )
        needle = robot.needle_at(clock())
        seconds = clock()
        reinsertions = result.reinsertions
    tip_true = needle.tip_rbf_mm
    lesion_rbf = truth.lesions_rbf_mm[lesion]
    if tissue is not None:  # world.tissue: the lesion where it is at that moment
        moved = (tissue.lesion_centres(scene, needle) if loop == "open"
                 else tissue.lesions_at(robot, clock(), needle))
        lesion_rbf = lesion_rbf + moved[lesion] - scene.lesions.centres_rbf_mm[lesion]
    out = {
        "seed": int(seed),
        "loop": loop,
        "lesion": lesion,
        "lesion_radius_mm": float(scene.lesions.radii_mm[lesion]),
        "lesion_centre_rbf_mm": [float(v) for v in truth.lesions_rbf_mm[lesion]],
        "final_tip_error_mm": tip_error_mm(tip_true, lesion_rbf),
        "lesion_moved_mm": float(np.linalg.norm(lesion_rbf - truth.lesions_rbf_mm[lesion])),
        "target_error_mm": tip_error_mm(frames.apply(to_system, tip_true), target_sys),
        "path_error_mm": path_error,
        "reinsertions": int(reinsertions),
        "seconds": float(seconds),
        "compute_s": prep["prep_s"] + time.perf_counter() - wall,
        **(OPEN_LOOP_OUTCOME if result is None else result.outcome_fields()),
        "lesion_sightings": int((result.lesion if result else {}).get("lesion_sightings", 0)),
        "lesion_displacement_mm": float(
            (result.lesion if result else {}).get("lesion_displacement_mm", float("nan"))
        ),
        "segmentation": (
            {**segmenter.counts, "artefact_calibrated": segmenter.artefact is not None}
            if result is not None and settings.segmenter == "finder"
            else {}
        ),
        "drawn": drawn.to_dict(),
    }
    if keep:
        out["run"] = {
            "robot": robot,
            "plan": p,
            "loop_result": result,
            "path": path,
            "discrete": discrete,
            "entry": entry,
            "calibration": cal,
            "truth": truth,
            "rbf_from_pcs_system": t_sys,
            "target_system_rbf_mm": target_sys,
            "tissue": tissue,
        }
    return out


#: the open loop's outcome: it measures nothing, so it claims nothing
OPEN_LOOP_OUTCOME = {
    "outcome": "unverified",
    "verified": False,
    "measured_stages": 0,
    "estimated_error_mm": float("nan"),
    "estimate_bound_mm": float("nan"),
    "reason": "open loop: nothing was measured",
}


def calibrate_finder(finder: NeedleFinder, prep: dict):
    """Issue 19.4's artefact calibration, before the procedure
    (``procedure.needle_calibration``): the needle held still in a calibration phantom along
    the planned line (``calibration_pose``), ``ARTEFACT_FRAMES`` frames through the slice along
    it in the world's imaging (``world.needle_phantom``), and ``NeedleFinder.calibrate`` on them
    with the true tip: the finder then undoes this needle's offset. A frame it cannot read is
    left out; with none read the finder stays uncalibrated (the row's ``artefact_calibrated``
    says so). Returns the ``ArtefactCalibration`` or None; the frames come from their own
    stream of the seed (every other draw of the procedure is unchanged).

    A session refuses to go on when no frame can be read (``session.Session``: a
    ``SessionError``, nothing moved); a study runs the loop uncalibrated instead, so that its
    row says what that loop does. Measured 2026-12-18: the calibration read none of its frames
    in 9 of 40 ``harsh`` tuning seeds (4000-4039) and in every ``needle unseen`` procedure
    (``across_worlds.unseen_needle_world``), where the uncalibrated finder took a dark lesion at
    the hinted tip for the bloom in one slice in 3 of 100 tuning seeds (1000-1099; e.g. 1003,
    "found in the cross slice only", truly 14.9 mm off) and 2 of the 200 reported ones: never
    verified (both slices are needed); one more (1034) re-inserted once before it held "not
    found", and the 200 reported procedures re-inserted 0.03 times each on average."""
    settings, drawn, p = prep["settings"], prep["drawn"], prep["p"]
    tip, d = calibration_pose(p.entry_rbf_mm, p.target_rbf_mm)
    acquisition = needle_in_phantom(
        prep["scene"],
        drawn.live_rbf_from_pcs(prep["t_true"]),
        drawn.realtime_settings(settings.realtime),
        tip,
        d,
        np.random.default_rng(np.random.SeedSequence([prep["seed"], 194])),
        settings.slice,
    )
    try:  # a frame the finder cannot read is left out (``NeedleFinder.calibrate``)
        return calibrate_segmenter(finder, acquisition)
    except FeedbackError:  # none could be read: the finder stays uncalibrated
        finder.artefact = None
        return None


def _task(args):
    seed, loops, settings = args
    return run_seed(seed, loops, settings)


def _same_preparation(a: ProcedureSettings, b: ProcedureSettings) -> bool:
    """Whether ``a`` and ``b`` prepare a seed alike: they differ at most in the loop's policy,
    which ``_prepare`` does not read."""
    return dataclasses.replace(a, policy=b.policy) == b


def _variants_task(args):
    seed, variants = args
    prep = _prepare(seed, variants[0][1])
    rows = []
    for loop, settings in variants:
        rows.append(_execute({**prep, "settings": settings}, loop))
    return rows


def run_variants(
    seeds,
    variants: dict,
    loop: str = "closed",
    *,
    executor=None,
) -> pd.DataFrame:
    """``run_procedures`` of every seed for each of ``variants`` (name -> ``ProcedureSettings``
    that differ only in their ``policy``), each seed's scan, calibration, plan and feed-forward
    run made once and shared by the variants (they do not depend on the policy). The rows are
    those ``run_procedures(seeds, loop, settings)`` gives variant by variant, in that order,
    with a ``variant`` column."""
    from .sweep import LocalExecutor

    names = list(variants)
    if not names:
        raise ValueError("variants: expected at least one name -> ProcedureSettings")
    if loop not in LOOPS:
        raise ValueError(f"loop: expected one of {LOOPS}, got {loop!r}")
    first = variants[names[0]]
    apart = [n for n in names[1:] if not _same_preparation(variants[n], first)]
    if apart:
        raise ValueError(
            f"variants {apart} differ from {names[0]!r} in more than the policy, so they do not "
            "share a preparation: run them with run_procedures"
        )
    executor = LocalExecutor(workers=1) if executor is None else executor
    jobs = tuple((loop, variants[n]) for n in names)
    per_seed = executor.map(_variants_task, [(int(s), jobs) for s in seeds])
    tables = [
        pd.DataFrame([rows[i] for rows in per_seed]).assign(variant=name)
        for i, name in enumerate(names)
    ]
    return pd.concat(tables, ignore_index=True)


def _shared_task(args) -> list:
    seed, runs = args
    scans, out = {}, []
    for loops, settings in runs:
        key = scan_key(settings)
        if key not in scans:
            scans[key] = prepare_scan(seed, settings)
        prep = _prepare(seed, settings, scans[key])
        out.append([_execute(prep, lp) for lp in loops])
    return out


def run_shared(
    seeds,
    runs: dict,
    loop=LOOPS,
    *,
    column: str = "run",
    executor=None,
) -> pd.DataFrame:
    """``run_procedures(seeds, loop, settings)`` for each of ``runs`` (label ->
    ``ProcedureSettings``: one per world, say), one task a seed: its scan and calibration
    (``prepare_scan``) made once and shared by the runs with the same ``scan_key``, each run's
    own preparation and loops after it. ``loop``: the loops of every run, or a dict label ->
    loops (a run not in it: every loop). The rows are those ``run_procedures`` gives, run by run
    in the order of ``runs``, with the label in ``column``; only ``compute_s`` differs (a run
    after the first does not spend the shared scan's time again)."""
    from .sweep import LocalExecutor

    labels = list(runs)
    if not labels:
        raise ValueError("runs: expected at least one label -> ProcedureSettings")
    per_run = loop if isinstance(loop, dict) else dict.fromkeys(labels, loop)
    unknown = sorted(set(per_run) - set(labels))
    if unknown:
        raise ValueError(f"loop: loops for runs that are not in runs: {unknown}")
    jobs = []
    for name in labels:
        lp = per_run.get(name, LOOPS)
        loops = (lp,) if isinstance(lp, str) else tuple(lp)
        bad = [x for x in loops if x not in LOOPS]
        if bad or not loops:
            raise ValueError(f"loop: expected some of {LOOPS}, got {lp!r} for {name!r}")
        jobs.append((loops, runs[name]))
    jobs = tuple(jobs)
    executor = LocalExecutor(workers=1) if executor is None else executor
    per_seed = executor.map(_shared_task, [(int(s), jobs) for s in seeds])
    tables = [
        pd.DataFrame([r for rows in per_seed for r in rows[i]]).assign(**{column: name})
        for i, name in enumerate(labels)
    ]
    return pd.concat(tables, ignore_index=True)


def run_procedures(
    seeds,
    loop: str = "closed",
    settings: ProcedureSettings = ProcedureSettings(),  # noqa: B008 (frozen)
    *,
    executor=None,
) -> pd.DataFrame:
    """``run_procedure`` for every seed, through an executor (``studies.sweep``; default: in
    this process). One row per seed, in the order of ``seeds``; ``loop`` may be a tuple of
    loops (``("open", "closed")``): then one row per seed and loop, seed by seed, each seed's
    preparation shared by its loops (``run_seed``)."""
    from .sweep import LocalExecutor

    executor = LocalExecutor(workers=1) if executor is None else executor
    rows = executor.map(_task, [(int(s), loop, settings) for s in seeds])
    return pd.DataFrame([r for seed_rows in rows for r in seed_rows])


def share_below(errors_mm, threshold_mm: float, verified=None) -> float:
    """Share (0-1) of the errors below ``threshold_mm``; with ``verified`` (bools, one per
    error) the share of procedures that are verified *and* below it (a success: an unverified
    procedure never counts, whatever its true error)."""
    e = np.asarray(errors_mm, float)
    below = e < threshold_mm
    if verified is not None:
        v = np.asarray(verified, bool)
        if v.shape != e.shape:
            raise ValueError(f"verified: expected {e.shape} flags, one per error, got {v.shape}")
        below &= v
    return float(np.mean(below)) if len(e) else float("nan")


def _verified(table: pd.DataFrame) -> np.ndarray:
    if "verified" not in table:
        raise ValueError(
            "the table has no 'verified' column (a table from before issue 19's outcomes): "
            "run the procedures again with run_procedures"
        )
    return table["verified"].to_numpy(bool)


def summary(table: pd.DataFrame, column: str = "final_tip_error_mm") -> dict:
    """``{"median_mm", "p95_mm", "max_mm"}`` of a column of ``run_procedures``' table (all
    procedures), with ``"verified_share"`` (0-1), ``"success_share"`` (verified and under
    1.5 mm, 0-1) and ``"false_verified"`` (verified with a true tip error over
    ``FALSE_VERIFIED_MM``, a count)."""
    e = table[column].to_numpy(float)
    verified = _verified(table)
    true_error = table["final_tip_error_mm"].to_numpy(float)
    return {
        "median_mm": float(np.median(e)),
        "p95_mm": float(np.percentile(e, 95)),
        "max_mm": float(np.max(e)),
        "verified_share": float(np.mean(verified)) if len(verified) else float("nan"),
        "success_share": share_below(true_error, 1.5, verified),
        "false_verified": int(np.sum(verified & (true_error > FALSE_VERIFIED_MM))),
    }


def paired_table(open_table: pd.DataFrame, closed_table: pd.DataFrame) -> pd.DataFrame:
    """Open and closed loop side by side: per loop the median, 95th percentile and largest
    final tip error (all procedures), the verified share, the success shares under 1.5 mm and
    3 mm (verified *and* under: ``share_below`` with ``verified``; the open loop, which
    measures nothing, has none), the false verifications, the mean feed-forward path error and
    the re-insertions per procedure (mean, max)."""
    rows = []
    for name, t in (("open", open_table), ("closed", closed_table)):
        s = summary(t)
        verified = _verified(t)
        rows.append(
            {
                "loop": name,
                "procedures": len(t),
                "median_mm": s["median_mm"],
                "p95_mm": s["p95_mm"],
                "max_mm": s["max_mm"],
                "verified_share": s["verified_share"],
                "share_below_1.5mm": share_below(t["final_tip_error_mm"], 1.5, verified),
                "share_below_3mm": share_below(t["final_tip_error_mm"], 3.0, verified),
                "false_verified": s["false_verified"],
                "path_error_mm": float(t["path_error_mm"].mean()),
                "reinsertions_mean": float(t["reinsertions"].mean()),
                "reinsertions_max": int(t["reinsertions"].max()),
                "seconds_mean": float(t["seconds"].mean()),
            }
        )
    return pd.DataFrame(rows).set_index("loop")
