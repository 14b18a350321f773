"""The closed loop's rules and decisions (thesis II-F last paragraph, IV-F), as pure functions.

``procedure.intraop.run_loop`` drives the robot, the scanner and the filter; everything it
decides is here, a function of what it has seen, with no device, no I/O and no filter object
changed: the set-points of a stage, a re-orientation and a retraction (``stage_setpoint``,
``reorient_setpoints``, ``retract_setpoint``, all through ``clip_setpoint``), the slice a frame
is asked at and whether a frame may be used (``frame_request``, ``cross_plane``,
``frame_usable``), the expected tip offset (``expected_offset``), the control input between
estimates (``control_input``), the still needle's estimate (``still_plane``,
``still_estimate``), the decision table (``decide``) with the in-tissue correction and its bound
computed once (``correction_plan``), and the re-aim of a re-insertion (``aim_steps``,
``reaim``). ``LoopPolicy`` holds the rules' numbers; ``LoopCommand``, ``LoopStage`` and
``LoopResult`` are the loop's record.

Never a claim without a measurement (issue 19): a procedure ends in one of ``OUTCOMES``.
``"at_target_verified"``: at the target depth the needle was measured in the first slice *and*
in the cross slice (at right angles to it: a slice measures the needle only in itself), and the
95 % bound on the tip's distance from the target (``tip_bound_mm``, from the tracker's P) is
under ``verify_tolerance_mm``. ``"unverified"``: it could not be measured well enough; the loop
re-imaged (``max_reimages`` rounds of ``final_frames`` frames), widened its search (slices
shifted by ``widen_offsets_mm``, ``look_plane``) and then held (decision ``"hold"``; a tip
found in both slices whose bound the error itself holds up is re-inserted first while
re-insertions are left, ``reinsert_unverified``): it never stops "at the target" on a
prediction. ``"aborted"``: a device fault (the session records it;
the loop itself raises). The evidence of one pose is ``Evidence``; ``decide`` stops only on it.

The scanner's reported plane (``frame_check``): within ``plane_tolerance_mm`` and
``plane_tolerance_deg`` of the slice asked for it is used *as reported* (the segmented points go
to RBF through the frame's own plane); beyond it the frame is a ``"plane_mismatch"``, counted in
``LoopStage.plane_mismatch``, not used.

The in-tissue bound (documented rule): a change of J1-J4 with the needle inserted pushes the
shaft sideways through tissue it has already passed, and the deeper the needle the more tissue
it drags and the more it bends instead of turning. The bound on each joint's change per command
therefore falls linearly with the commanded depth past the entry, from
``max_correction_deg_at_entry`` at the skin to zero at ``no_correction_depth_mm``:
``bound(d) = max_correction · max(0, 1 − d / no_correction_depth)``; beyond that depth only
J5 moves, and a larger error needs a re-insertion.

Every command is checked against the robot's joint limits before it is sent
(``RobotModel.step_lower/step_upper``): a set-point outside them is clipped into the range and
the clip is recorded; nothing outside the limits is ever sent.
"""

from __future__ import annotations

import dataclasses
import inspect
import math

import numpy as np

from .. import frames
from ..errors import FeedbackError, UnreachableError
from ..robot.discretise import optimal_steps
from ..robot.kinematics import forward
from ..robot.model import RobotModel
from .aim import aim_by_jacobian, in_tissue_correction, lateral_part, tip_jacobian
from .kalman import GatingSettings, KalmanSettings, normalised_direction
from .scanplane import ScanPlane, plane_through_needle

__all__ = [
    "LOOP_KALMAN",
    "OUTCOMES",
    "CHI2_3D_95",
    "LoopPolicy",
    "LoopCommand",
    "LoopStage",
    "LoopResult",
    "LoopSetup",
    "Decision",
    "loop_setup",
    "nominal",
    "clip_setpoint",
    "CommandLog",
    "filter_inputs",
    "stage_setpoint",
    "reorient_setpoints",
    "retract_setpoint",
    "expected_offset",
    "frame_request",
    "cross_plane",
    "frame_usable",
    "frame_check",
    "LOST_COUNTS",
    "plane_mismatch",
    "Evidence",
    "tip_bound_mm",
    "look_frames",
    "look_plane",
    "outcome_of",
    "unverified_reason",
    "UNVERIFIED_CAUSES",
    "unverified_cause",
    "control_input",
    "measurement_settings",
    "still_plane",
    "still_estimate",
    "correction_plan",
    "look_further",
    "decide",
    "aim_steps",
    "reaim",
]

#: The filter the loop uses: III-6's variances, unit directions, gating on (base jumps drop the
#: direction, a Mahalanobis outlier at 0.999 is rejected).
LOOP_KALMAN = KalmanSettings(gating=GatingSettings(enabled=True))

#: how a procedure ends (module docstring)
OUTCOMES = ("at_target_verified", "unverified", "aborted")

#: the chi-square quantile of 3 degrees of freedom at 0.95 (scipy.stats.chi2.ppf(0.95, 3))
CHI2_3D_95 = 7.814727903251178


@dataclasses.dataclass(frozen=True)
class LoopPolicy:
    """How the closed loop inserts, corrects and re-inserts (``procedure.intraop``, steps 2-8).

    Attributes
    ----------
    stage_mm : J5 advance per stage, mm (II-D.3: 10 mm).
    first_feedback_depth_mm : depth of the first stage past the entry, mm (II-F: 10 mm).
    max_correction_deg_at_entry : in-tissue bound on each of J1-J4 per command at the skin, deg.
    no_correction_depth_mm : depth past the entry where the bound reaches zero, mm.
    reinsert_tolerance_mm : at the target depth, the needle is retracted, re-aimed and
        re-inserted when the bounded in-tissue corrections left cannot bring the estimated tip
        within this distance of the target across the needle, mm.
    early_reinsert_tolerance_mm : before the target depth, a re-insertion's tip offset across
        the needle differing from the last insertion's at the same stage by more than this
        re-inserts at once (something changed), mm. Wide on purpose: the offset is learnt at the
        target depth, and a re-aim that turns the needle changes the offset 10-20 mm into
        tissue by several millimetres (at 3 mm, 6 of the first 20 thesis-preset procedures
        re-inserted a second time for that alone, and ended no better).
    target_tolerance_mm : the estimated tip this close to the target ends the loop, mm, once it
        is verified (``verify_tolerance_mm``); a prediction alone never ends it.
    max_reinsertions : re-insertions allowed per procedure. Measured 2026-12-18 on tuning seeds
        (lab 4000-4099, thesis 1000-1199): in the lab, where every re-insertion leaves a track the
        finder can take for the needle, 1 instead of 3 lowers the median true error from 5.32 to
        4.63 mm (p95 19.8 -> 13.9 mm; paired Wilcoxon p = 0.033) but verifies 3 instead of 6 of
        100; 0 gives 8.35 mm, 2 gives 5.24 mm. In the thesis world 1 costs 32 verified procedures
        (188 -> 156 of 200, p95 1.16 -> 4.58 mm). The loop does not know its world, so 3 is kept.
        Nor does a re-insertion only when the tip is farther off than earlier re-aims landed
        (the median of their first measured errors at the target depth; in the lab a re-aim
        that turns J3 or J4 can land 20 mm off, seed 4056): lab 5.32 -> 4.28 mm (paired
        Wilcoxon p = 0.36, 4 instead of 6 verified), thesis 190 -> 169 of 200 verified.
    max_final_adjustments : in-tissue corrections (J1-J5) at the target depth per insertion.
    max_final_adjustment_mm : largest J5 change of one such correction, mm.
    retract_clearance_mm : J5 retracts this far behind the entry for a re-orientation, mm.
    max_frame_age_s : staleness bound: a frame acquired longer ago than this when it is used is
        discarded, s.
    max_frame_attempts : frames requested per stage before the stage goes on without one.
    orientation_tolerance_deg : needle-direction tolerance of the discretised corrected pose
        (``robot.discretise.optimal_steps``), deg.
    segmentation_sd_mm : one-σ error of a segmented point (tip or base) across the needle, mm.
        The measured direction of a chord of L mm then has the variance ``2 σ² / L²`` per
        component, which the loop gives the filter in place of III-6's fixed 0.05 (a value set
        for its replay; IV-F asks for the variances to be tuned): a 10 mm chord is a poor
        direction, a 40 mm one a good one. None keeps the filter's own setting.
    approach_overshoot_steps : a re-orientation that would move a joint against the direction the
        plan approached it from first overshoots by this many steps and comes back (a joint
        that stops short of its set-point on the side it came from, as J3 did in III-5, then
        stops short the same way as when the offset was measured); 0 turns it off.
    joint_offset_prior_steps : prior SD of the reported joint calibration δ of J1-J4, steps
        (``joint_offset_from_estimate``): offsets of a few steps are expected (zero offsets of
        half a step, J4's sag of three, a joint short of its set-point by several).
    j5_offset_prior_mm : prior SD of δ for J5, mm.
    one_sided_joints : joints (0-3 for J1-J4) that move in tissue only the way the plan
        approached them (they cannot overshoot there; default J3, short of its set-point on the
        side it came from in III-5). Ignored when ``approach_overshoot_steps`` is 0.
    final_frames : frames taken of the still needle at the target depth (alternately in the
        cross slice and the first one), >= 1.
    static_process_variance_mm2 : the filter's process noise between frames of the still
        needle, mm² (the needle does not move; a little for the tissue relaxing).
    first_insertion_abort_mm : the first insertion goes to the target depth (the offset there
        is what the re-insertion needs) unless the tip leaves the planned line by more than
        this, mm.
    learning_gain : share of the measured target-depth offset the re-insertion compensates.
    cross_plane : take the cross slice (``procedure.intraop``'s docstring, 3-4).
    plane_orientation : "pitch" (the slice holds the needle and the direction J3 moves the
        tip) or "scanner" (the slice nearest ``plane_settings``' preferred scanner plane).
    aim_tip_tolerance_mm : the re-aimed nominal tip this close to its aim point is good enough:
        the orientation tolerance is widened until it is, mm.
    max_aim_angle_deg : the widest orientation tolerance a re-aimed insertion may use, deg.
        16° instead of 8° (thesis tuning seeds 1000-1199, with ``aim_j5_reserve_mm``): 191
        instead of 190 of 200 verified; not kept (a re-aim turned that far takes another path
        through the breast than the one planned).
    aim_j5_reserve_mm : a re-aimed insertion's pose at the target depth leaves J5 this much
        travel before its limit when a pose within ``max_aim_angle_deg`` does (the tip falls
        short by the steps J5 misses in tissue, a different number each insertion, and an
        in-tissue correction can only deepen it with travel left), mm; 0: no reserve. Measured
        on thesis tuning seeds 1000-1199: without it 8 of the 12 unverified procedures ended
        with J5 at its limit (24 of 24 steps) and the tip 1.4-3 mm short; 3 mm: 188 -> 190 of
        200 verified (p95 1.16 -> 0.93 mm), no procedure worse verified; 5 mm: 190 as well. For
        the rest no pose within ``max_aim_angle_deg`` reaches the tip with travel to spare.
        A reserve at planning as well (Algorithm 1 taking only entries whose target pose has J5
        6 mm below its limit; tried 2026-12-18, not kept: Algorithm 1 is the thesis's): 190 ->
        191 of 200. Of the four procedures still J5-limited with the 3 mm re-aim reserve, two
        verified and two stayed limited, and one more became so (seed 1010). Each of those
        limited procedures followed a first insertion 11-14 mm off the target (the thesis
        world's path error, median 10.5 mm on these seeds): the re-aim moves J1, which the plan
        had at or near its limit, by ~30 steps, and the new pose's J5 takes the travel the plan
        left.
    verify_tolerance_mm : the 95 % bound on the tip's distance from the target
        (``tip_bound_mm``) under which a tip measured in both slices is verified at the target,
        mm. 1.5 mm: the radius of the smallest lesion the thesis names (IV-E: "average lesion
        size ranging from 3 mm to 70 mm"), and the studies' success threshold.
    max_reimages : at the target depth, rounds of ``final_frames`` more frames of the still
        needle (alternately across and in the first slice) before the search is widened, when
        the tip is not verified. 4 instead of 2, on tuning seeds (2026-12-18): thesis 190 ->
        192 of 200 verified (four procedures changed either way), lab median 5.32 -> 5.55 mm,
        6 verified either way; not kept.
    reinsert_unverified : a tip measured in both slices whose bound stays over the tolerance
        after the re-imaging, with no in-tissue correction left that moves a joint, is
        re-inserted (while re-insertions are left) rather than held, when it is the measured
        error that holds the bound up (the bound's spread from P alone is under the tolerance:
        a re-aim can undo the error, not the spread). False: it holds. Measured on tuning seeds
        (2026-12-18): re-inserting only a tip estimated 1.5 mm or more from the target verifies
        174 instead of 190 of 200 thesis procedures, and changes 5 of 100 lab ones (median the
        same, 5.32 mm); not kept.
    widen_offsets_mm : the widened search: the first slice shifted along its normal and the
        cross slice along its own by each of these, mm (a needle off both slices by more than
        half their 5 mm thickness); empty: no widened search.
    plane_tolerance_mm, plane_tolerance_deg : a frame whose reported slice centre is farther
        than this from the one asked for, or whose axes (read, phase, normal) turn by more, is a
        plane mismatch (not used); within them it is used as reported, mm and deg (a scanner
        that reports its position rounded to 0.01 mm is within them).
    final_look_mm : the stage that would reach the target depth stops this far before it
        first (when the stage is more than 1 mm longer than that), mm; 0: no such stage. Its
        frames see the lesion a few millimetres ahead of the tip, where the bloom does not yet
        cover it (at the target it does, for most lesions), so less of a push goes unseen.
        Measured with 5 mm (tuning seeds; ``feedback.lesion.LesionSpec``'s ``significance``
        has the table): thesis 183 -> 186 of 200 verified, the pushed lesions' false
        verifications 1 -> 0 of 200, but the lab world's median 4.50 -> 6.56 mm and 8 -> 3 of
        100 verified (the extra stage's frames, under the lab's artefact, move the needle
        estimate). Not kept: 0.
    """

    stage_mm: float = 10.0
    first_feedback_depth_mm: float = 10.0
    max_correction_deg_at_entry: float = 1.5
    no_correction_depth_mm: float = 120.0
    reinsert_tolerance_mm: float = 1.0
    early_reinsert_tolerance_mm: float = 10.0
    target_tolerance_mm: float = 0.6
    max_reinsertions: int = 3
    max_final_adjustments: int = 3
    max_final_adjustment_mm: float = 5.0
    retract_clearance_mm: float = 10.0
    max_frame_age_s: float = 1.0
    max_frame_attempts: int = 8
    orientation_tolerance_deg: float = 1.0
    segmentation_sd_mm: float | None = 0.5
    approach_overshoot_steps: int = 8
    joint_offset_prior_steps: float = 6.0
    j5_offset_prior_mm: float = 5.0
    one_sided_joints: tuple = (2,)
    final_frames: int = 4
    static_process_variance_mm2: float = 0.01
    first_insertion_abort_mm: float = 20.0
    learning_gain: float = 1.0
    cross_plane: bool = True
    plane_orientation: str = "pitch"
    aim_tip_tolerance_mm: float = 0.25
    max_aim_angle_deg: float = 8.0
    aim_j5_reserve_mm: float = 3.0
    verify_tolerance_mm: float = 1.5
    max_reimages: int = 2
    reinsert_unverified: bool = True
    widen_offsets_mm: tuple = (-5.0, 5.0, -10.0, 10.0)
    plane_tolerance_mm: float = 0.5
    plane_tolerance_deg: float = 0.5
    final_look_mm: float = 0.0

    def __post_init__(self):
        positive = (
            "stage_mm",
            "first_feedback_depth_mm",
            "no_correction_depth_mm",
            "reinsert_tolerance_mm",
            "early_reinsert_tolerance_mm",
            "target_tolerance_mm",
            "max_final_adjustment_mm",
            "retract_clearance_mm",
            "max_frame_age_s",
            "orientation_tolerance_deg",
            "joint_offset_prior_steps",
            "j5_offset_prior_mm",
            "static_process_variance_mm2",
            "first_insertion_abort_mm",
            "learning_gain",
            "max_aim_angle_deg",
            "aim_tip_tolerance_mm",
            "verify_tolerance_mm",
            "plane_tolerance_mm",
            "plane_tolerance_deg",
        )
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise FeedbackError(f"LoopPolicy.{name}: expected a finite value > 0, got {v!r}")
        v = self.max_correction_deg_at_entry
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise FeedbackError(
                f"LoopPolicy.max_correction_deg_at_entry: expected a finite angle >= 0, got {v!r}"
            )
        v = self.final_look_mm
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise FeedbackError(
                f"LoopPolicy.final_look_mm: expected a finite length >= 0, got {v!r}"
            )
        v = self.aim_j5_reserve_mm
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise FeedbackError(
                f"LoopPolicy.aim_j5_reserve_mm: expected a finite length >= 0, got {v!r}"
            )
        v = self.segmentation_sd_mm
        if v is not None and not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise FeedbackError(
                f"LoopPolicy.segmentation_sd_mm: expected a length > 0 or None, got {v!r}"
            )
        for name in (
            "max_reinsertions",
            "max_final_adjustments",
            "max_frame_attempts",
            "approach_overshoot_steps",
            "final_frames",
            "max_reimages",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise FeedbackError(f"LoopPolicy.{name}: expected an integer >= 0, got {v!r}")

        if self.plane_orientation not in ("pitch", "scanner"):
            raise FeedbackError(
                "LoopPolicy.plane_orientation: expected 'pitch' or 'scanner', "
                f"got {self.plane_orientation!r}"
            )
        if self.final_frames < 1:
            raise FeedbackError(f"LoopPolicy.final_frames: expected >= 1, got {self.final_frames}")
        w = self.widen_offsets_mm
        if not (
            isinstance(w, tuple)
            and all(isinstance(v, int | float) and math.isfinite(v) and v != 0 for v in w)
        ):
            raise FeedbackError(
                "LoopPolicy.widen_offsets_mm: expected a tuple of finite non-zero offsets in mm "
                f"(e.g. (-5.0, 5.0)), or () for no widened search; got {w!r}"
            )
        joints = self.one_sided_joints
        if not (
            isinstance(joints, tuple) and all(isinstance(j, int) and 0 <= j <= 3 for j in joints)
        ):
            raise FeedbackError(
                f"LoopPolicy.one_sided_joints: expected a tuple of joint indices 0-3 (J1-J4), "
                f"got {joints!r}"
            )

    def direction_variance(self, chord_mm: float, default: float) -> float:
        """The measured direction's variance for a chord of ``chord_mm`` (see
        ``segmentation_sd_mm``), never below 1e-6; ``default`` when that is None."""
        if self.segmentation_sd_mm is None:
            return default
        return max(2.0 * self.segmentation_sd_mm**2 / max(chord_mm, 1e-3) ** 2, 1e-6)

    def correction_bound_rad(self, depth_mm: float) -> float:
        """The largest change of each of J1-J4 per command at ``depth_mm`` past the entry, rad
        (the module docstring's rule; the full bound in air, ``depth_mm <= 0``)."""
        full = math.radians(self.max_correction_deg_at_entry)
        if depth_mm <= 0:
            return full
        return full * max(0.0, 1.0 - depth_mm / self.no_correction_depth_mm)

    def correction_bound_steps(self, depth_mm: float, model: RobotModel) -> np.ndarray:
        """(4,) int: ``correction_bound_rad(depth_mm)`` in whole steps of J1-J4."""
        bound = self.correction_bound_rad(depth_mm)
        return np.floor(bound / model.step_size[:4] + 1e-9).astype(np.int64)



@dataclasses.dataclass(frozen=True)
class LoopCommand:
    """One set-point the loop sent.

    Attributes
    ----------
    steps : (5,) int, as acknowledged.
    requested : (5,) int, before clipping into the joint limits.
    depth_mm : commanded depth of the tip past the entry of the current insertion, mm (<= 0 in
        air).
    in_tissue : the needle was inserted (depth > 0) before or after this command.
    bound_rad : the in-tissue bound that applied to J1-J4 (inf in air).
    kind : "plan", "stage", "retract", "reorient", "final" (an in-tissue correction at the
        target depth).
    time_s : the clock when the command was acknowledged, s.
    """

    steps: np.ndarray
    requested: np.ndarray
    depth_mm: float
    in_tissue: bool
    bound_rad: float
    kind: str
    time_s: float


@dataclasses.dataclass(frozen=True)
class LoopStage:
    """What the loop saw and decided at one stage.

    Attributes
    ----------
    insertion : 0 for the first insertion, 1 after the first re-insertion, ...
    depth_mm : commanded depth past the entry, mm.
    frames_discarded : frames discarded: acquired before the last command, at another plane
        (``plane_mismatch`` of them) or too old.
    frames_missing : requests that returned no frame.
    plane_mismatch : frames whose reported plane was beyond ``plane_tolerance_mm`` /
        ``plane_tolerance_deg`` of the one asked for (``frame_check``), not used.
    measured : a needle was segmented and filtered.
    action : the filter gate's action ("accepted", ...) or "no measurement".
    estimate : (6,) the needle estimate after this stage (tip RBF mm, unit direction).
    lateral_error_mm : distance of the estimated tip from the planned needle line, mm.
    tip_error_mm : distance of the estimated tip from the target, mm.
    decision : ``decide``'s action: "advance", "reinsert", "adjust" (one in-tissue
        correction), "reimage", "widen", "stop" (verified at the target), "hold" (ends
        unverified).
    estimate_bound_mm : at the target depth, the 95 % bound on the tip's distance from the
        target (``tip_bound_mm``), mm; NaN before it.
    """

    insertion: int
    depth_mm: float
    frames_discarded: int
    frames_missing: int
    plane_mismatch: int
    measured: bool
    action: str
    estimate: np.ndarray
    lateral_error_mm: float
    tip_error_mm: float
    decision: str
    estimate_bound_mm: float = math.nan


@dataclasses.dataclass(frozen=True, eq=False)
class LoopResult:
    """The loop's record.

    Attributes
    ----------
    commands : every ``LoopCommand`` in order.
    stages : every ``LoopStage`` in order.
    reinsertions : how many times the needle was retracted and re-inserted.
    estimate : (6,) the last needle estimate (tip RBF mm, unit direction).
    joint_offset : (5,) the joint calibration δ fitted to the last estimate (true ≈ commanded +
        δ), rad/mm: reported; the loop steers by the offset it learns at the target depth.
    trackers : one ``NeedleTracker`` per insertion (its history for notebooks).
    seconds : clock time from the first to the last command, s.
    outcome : ``"at_target_verified"`` or ``"unverified"`` (``OUTCOMES``; a loop that raised
        has no result: the session records ``"aborted"``).
    lesion : what the loop measured of the lesion (``feedback.lesion.LesionWatch.fields``:
        sightings, displacement), empty when it did not follow it.
    reason : why an unverified loop held, in words (``unverified_reason``); "" when verified.
    """

    commands: list
    stages: list
    reinsertions: int
    estimate: np.ndarray
    joint_offset: np.ndarray
    trackers: list
    seconds: float
    outcome: str = "unverified"
    lesion: dict = dataclasses.field(default_factory=dict)
    reason: str = ""

    @property
    def verified(self) -> bool:
        """The tip was verified at the target (module docstring)."""
        return self.outcome == "at_target_verified"

    @property
    def measured_stages(self) -> int:
        """Stages at which a needle was segmented and filtered."""
        return sum(bool(s.measured) for s in self.stages)

    @property
    def estimated_error_mm(self) -> float:
        """The last estimated tip's distance from the target, mm (NaN without a stage)."""
        return float(self.stages[-1].tip_error_mm) if self.stages else math.nan

    @property
    def estimate_bound_mm(self) -> float:
        """The last stage's 95 % bound on the tip's distance from the target, mm."""
        return float(self.stages[-1].estimate_bound_mm) if self.stages else math.nan

    def outcome_fields(self) -> dict:
        """``{"outcome", "verified", "measured_stages", "estimated_error_mm",
        "estimate_bound_mm", "reason"}`` (for tables, JSON and the session's log)."""
        return {
            "outcome": self.outcome,
            "verified": self.verified,
            "measured_stages": self.measured_stages,
            "estimated_error_mm": self.estimated_error_mm,
            "estimate_bound_mm": self.estimate_bound_mm,
            "reason": self.reason,
        }

    @property
    def steps(self) -> np.ndarray:
        """(n, 5) int: every acknowledged set-point."""
        return np.array([c.steps for c in self.commands], dtype=np.int64).reshape(-1, 5)



#: the keywords ``plane_settings`` may hold: those of ``feedback.plane_through_needle``
PLANE_SETTINGS = tuple(
    name
    for name, p in inspect.signature(plane_through_needle).parameters.items()
    if p.kind is inspect.Parameter.KEYWORD_ONLY
)


@dataclasses.dataclass(frozen=True, eq=False)
class LoopSetup:
    """What one procedure's loop derives once from its inputs (``loop_setup``).

    Attributes
    ----------
    steps : (P, 5) int64, the discretised planned path; ``entry_pose`` its entry.
    entry_pose : index of the entry pose.
    model : the robot.
    rbf_from_pcs, pcs_from_rbf : (4, 4) the calibration and its inverse.
    plane_kw : keywords of ``plane_through_needle`` (checked, ``PLANE_SETTINGS``).
    target_tip, target_dir : (3,) the planned needle's tip at the target (RBF mm) and its unit
        direction: the line the loop steers onto.
    j5_step : mm per J5 step.
    depth_steps : J5 steps from the entry to the target depth (>= 1).
    approach : (4,) the side (-1, 0, +1) each of J1-J4 approaches its set-point from in the plan
        (the side of its last move up to the entry).
    tissue_sign : (4,) the side a joint may move in tissue (NaN: both; ``one_sided_joints`` only
        the way they approached, when ``approach_overshoot_steps`` > 0).
    prior_sd : (5,) prior SD of the reported joint calibration δ, rad/mm.
    kalman : the filter's noise and gating while the needle advances.
    still_kalman : the same with ``static_process_variance_mm2`` as process noise (the still
        needle at the target depth).
    """

    steps: np.ndarray
    entry_pose: int
    model: RobotModel
    rbf_from_pcs: np.ndarray
    pcs_from_rbf: np.ndarray
    plane_kw: dict
    target_tip: np.ndarray
    target_dir: np.ndarray
    j5_step: float
    depth_steps: int
    approach: np.ndarray
    tissue_sign: np.ndarray
    prior_sd: np.ndarray
    kalman: KalmanSettings
    still_kalman: KalmanSettings


def loop_setup(
    path_steps,
    entry_pose: int,
    q_target,
    rbf_from_pcs,
    *,
    policy: LoopPolicy,
    kalman: KalmanSettings,
    model: RobotModel,
    plane_settings: dict | None,
) -> LoopSetup:
    """Check the loop's inputs and derive its ``LoopSetup`` (``run_loop``'s parameters).

    Raises
    ------
    FeedbackError
        on a path that is not (P, 5) integer steps, an entry pose outside it, or a
        ``plane_settings`` key that ``plane_through_needle`` does not take.
    """
    steps = np.asarray(path_steps)
    if steps.ndim != 2 or steps.shape[1] != 5 or not np.issubdtype(steps.dtype, np.integer):
        raise FeedbackError(f"path_steps: expected (P, 5) integer steps, got {steps.shape}")
    if not 0 <= entry_pose < len(steps) - 1:
        raise FeedbackError(f"entry_pose: expected 0..{len(steps) - 2}, got {entry_pose}")
    q_target = np.asarray(q_target, float).reshape(5)
    t_cal = frames.check_transform(rbf_from_pcs, "rbf_from_pcs")
    plane_kw = dict(plane_settings or {})
    unknown = sorted(set(plane_kw) - set(PLANE_SETTINGS))
    if unknown:
        raise FeedbackError(
            f"plane_settings: unknown keys {unknown}; the slice takes only {list(PLANE_SETTINGS)} "
            "(the robot model is run_loop's own model= argument)"
        )
    target_tip, target_dir = forward(q_target, model)
    j5_step = float(model.step_size[4])
    entry_j5_plan = float(model.q_from_steps(steps[entry_pose])[4])
    depth_steps = max(int(round(float(q_target[4] - entry_j5_plan) / j5_step)), 1)
    steps = steps.astype(np.int64)
    approach = np.zeros(4)
    moved = np.sign(np.diff(steps[: entry_pose + 1, :4], axis=0))
    for j in range(4):
        nz = moved[:, j][moved[:, j] != 0]
        approach[j] = nz[-1] if len(nz) else 0
    # in tissue a one-sided joint only moves the way it approached (it cannot overshoot there)
    one_sided = set(policy.one_sided_joints) if policy.approach_overshoot_steps > 0 else set()
    tissue_sign = np.array([approach[j] if j in one_sided else np.nan for j in range(4)])
    prior_sd = np.r_[
        policy.joint_offset_prior_steps * model.step_size[:4], policy.j5_offset_prior_mm
    ]
    still = dataclasses.replace(
        kalman,
        process_position_variance_mm2=policy.static_process_variance_mm2,
        process_direction_variance=max(policy.static_process_variance_mm2 * 1e-4, 1e-9),
    )
    return LoopSetup(
        steps, int(entry_pose), model, t_cal, frames.invert(t_cal), plane_kw, target_tip,
        target_dir, j5_step, depth_steps, approach, tissue_sign, prior_sd, kalman, still,
    )  # fmt: skip


def nominal(steps, model: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """The nominal needle (tip RBF mm, unit direction) at the step vector ``steps``."""
    return forward(model.q_from_steps(steps), model, check=False)


# -- set-points ---------------------------------------------------------------------------------


def clip_setpoint(current, steps, depth_before_mm: float, depth_after_mm: float, policy, model):
    """The set-point that may be sent for ``steps``: inside the joint limits and, in tissue,
    each of J1-J4 within ``policy.correction_bound_rad`` of ``current`` (None before the first
    command). Returns (requested (5,) int, clipped (5,) int, in_tissue, bound_rad)."""
    requested = np.asarray(steps, dtype=np.int64).reshape(5)
    s = np.clip(requested, model.step_lower, model.step_upper)
    in_tissue = max(depth_before_mm, depth_after_mm) > 0
    bound = math.inf
    if in_tissue and current is not None:
        bound = policy.correction_bound_rad(max(depth_before_mm, depth_after_mm))
        max_steps = policy.correction_bound_steps(max(depth_before_mm, depth_after_mm), model)
        s[:4] = current[:4] + np.clip(s[:4] - current[:4], -max_steps, max_steps)
    return requested, s, in_tissue, bound


class CommandLog:
    """The loop's command history: every set-point goes through ``clip_setpoint`` before it is
    sent, and is recorded (``LoopCommand``) once the robot acknowledged it. No device here: the
    driver sends what ``prepare`` returns and hands the acknowledgement to ``acknowledge``.

    Attributes
    ----------
    commands : every ``LoopCommand`` in order.
    current : (5,) int, the last acknowledged steps (None before the first).
    settled_s : the clock when the robot last acknowledged, s (-inf before the first).
    """

    def __init__(self, policy: LoopPolicy, model: RobotModel):
        self.policy, self.model = policy, model
        self.commands: list[LoopCommand] = []
        self.current: np.ndarray | None = None
        self.settled_s = -math.inf
        self._pending = None

    def prepare(self, steps, kind: str, depth_before_mm: float, depth_after_mm: float):
        """The set-point (5,) int to send for ``steps`` (``clip_setpoint``)."""
        req, s, in_tissue, bound = clip_setpoint(
            self.current, steps, depth_before_mm, depth_after_mm, self.policy, self.model
        )
        self._pending = (req, s, float(depth_after_mm), in_tissue, bound, kind)
        return s.copy()

    def acknowledge(self, ack, time_s: float) -> np.ndarray:
        """Record the robot's acknowledgement of the prepared set-point at ``time_s``.

        Raises
        ------
        FeedbackError
            when the robot acknowledged another set-point than the one sent.
        """
        req, s, depth, in_tissue, bound, kind = self._pending
        ack = np.asarray(ack, dtype=np.int64).reshape(5)
        if not np.array_equal(ack, s):
            raise FeedbackError(
                f"the robot acknowledged {ack.tolist()} for the set-point {s.tolist()}; "
                "stop and check the controller link"
            )
        self.current, self.settled_s, self._pending = ack, float(time_s), None
        self.commands.append(LoopCommand(ack, req, depth, in_tissue, bound, kind, self.settled_s))
        return ack


def stage_setpoint(current, goal, entry_steps, depth_mm: float, stage: int, policy, model):
    """The next stage along J5 (J1-J4 stay where the insertion aimed them): (set-point, commanded
    depth past the entry, mm), or None at the target depth. The first stage goes
    ``first_feedback_depth_mm``, the others ``stage_mm``, the last to the goal exactly."""
    if int(current[4]) >= int(goal[4]):
        return None
    j5_step = float(model.step_size[4])
    step_mm = policy.first_feedback_depth_mm if stage == 0 else policy.stage_mm
    pass_depth = float((goal[4] - entry_steps[4]) * j5_step)
    new_depth = min(depth_mm + step_mm, pass_depth)
    look = policy.final_look_mm  # a last look this far before the goal
    if look and new_depth >= pass_depth - 0.5 * j5_step and pass_depth - depth_mm > look + 1.0:
        new_depth = pass_depth - look
    nxt = np.array(current, dtype=np.int64)
    nxt[4] = entry_steps[4] + int(round(new_depth / j5_step))
    if new_depth >= pass_depth - 0.5 * j5_step:
        nxt[4] = goal[4]
    return nxt, new_depth


def reorient_setpoints(current, entry_steps, approach, policy) -> list:
    """The re-orientation outside the breast: J1-J4 first (J5 stays retracted), then J5 to the
    entry; every joint ends its move the way the plan approached it (``approach``), overshooting
    by ``approach_overshoot_steps`` first when it would come from the other side (II-D.3's
    pneumatic steppers: one side for every set-point). [(set-point, depth before, after), ...]"""
    back = -policy.retract_clearance_mm
    reorient = np.array(current, dtype=np.int64)
    reorient[:4] = entry_steps[:4]
    move = np.sign(reorient[:4] - current[:4])
    reverse = (move == -approach) & (approach != 0)
    out = []
    if policy.approach_overshoot_steps > 0 and np.any(reverse):
        over = reorient.copy()
        over[:4] = np.where(
            reverse, reorient[:4] - approach * policy.approach_overshoot_steps, over[:4]
        )
        out.append((over, back, back))
    return out + [(reorient, back, back), (np.array(entry_steps, dtype=np.int64), back, 0.0)]


def retract_setpoint(current, pass_entry_j5_mm: float, policy, model) -> np.ndarray:
    """J5 ``retract_clearance_mm`` behind this insertion's entry (outside the breast)."""
    back = np.array(current, dtype=np.int64)
    back[4] = int(
        math.floor((pass_entry_j5_mm - policy.retract_clearance_mm) / float(model.step_size[4]))
    )
    return back


# -- frames -------------------------------------------------------------------------------------


def expected_offset(stage: int, adjustments: int, offset, previous: dict, seen: dict):
    """The tip offset (3,) expected at this stage: after a correction the one just seen
    (``offset``); else the last insertion's at this stage (``previous``), moved by how this
    insertion's (``seen``) differs from it so far."""
    guess = previous.get(stage)
    if adjustments > 0 or guess is None:
        return offset
    if (stage - 1) in previous and (stage - 1) in seen:
        return guess + seen[stage - 1] - previous[stage - 1]
    return guess


def frame_request(steps, offset, depth_mm: float, setup: LoopSetup, policy, plane=None):
    """The slice to ask for and the segmenter's hint: (plane, (tip pixel, base pixel)).

    The plane goes through the needle the loop expects (the nominal needle at ``steps`` moved by
    ``offset``) unless ``plane`` is given; with ``plane_orientation="pitch"`` it is turned about
    the needle to hold the direction J3 moves the tip (J3's shortfall, J4's sag and the bending
    lie mostly in that plane; a slice measures the needle only in it)."""
    tip_nom, dir_exp = nominal(steps, setup.model)
    tip_exp = tip_nom + offset
    pcs = setup.pcs_from_rbf
    if plane is None:
        plane = plane_through_needle(
            frames.apply(pcs, tip_exp), frames.apply_direction(pcs, dir_exp), **setup.plane_kw
        )
        if policy.plane_orientation == "pitch":
            t3 = tip_jacobian(steps, setup.model)[:, 2]
            n = np.cross(dir_exp, t3)
            if np.linalg.norm(n) > 1e-9:
                n = frames.apply_direction(pcs, n / np.linalg.norm(n))
                n = n - (n @ plane.read) * plane.read
                n /= np.linalg.norm(n)
                plane = ScanPlane(
                    plane.centre_pcs_mm, plane.read, np.cross(n, plane.read), n,
                    plane.pixel_spacing_mm, plane.shape, plane.thickness_mm,
                )  # fmt: skip
    base_exp = tip_exp - max(depth_mm, 1.0) * dir_exp
    hint = (
        plane.pixel_from_rbf(tip_exp, setup.rbf_from_pcs)[0],
        plane.pixel_from_rbf(base_exp, setup.rbf_from_pcs)[0],
    )
    return plane, hint


def cross_plane(plane: ScanPlane, tip_rbf_mm, setup: LoopSetup) -> ScanPlane:
    """The slice through the needle at right angles to ``plane``, centred on ``tip_rbf_mm``: it
    sees the needle's offset across ``plane``, which ``plane`` cannot.

    It holds ``plane``'s read, the direction the needle was expected along, not the one
    ``plane`` measured. A needle turned within ``plane`` leaves it early (thesis seed 1057: 14°,
    out of the 5 mm slab 10 mm behind the tip, only its bloom seen). Tried on tuning seeds
    (2026-12-18): the cross slice along the measured in-plane direction verifies 192 instead of
    190 of 200 thesis procedures (p95 0.93 -> 0.79 mm), but in the lab, where the first slice may
    have measured a track, it follows the track: median 5.32 -> 6.64 mm (paired Wilcoxon
    p = 0.11) and one false verification (seed 4002: verified at 0.24 mm, truly 5.5 mm off).
    The cross slice's independence of the first one's finding is kept."""
    return ScanPlane(
        frames.apply(setup.pcs_from_rbf, tip_rbf_mm), plane.read, -plane.normal, plane.phase,
        plane.pixel_spacing_mm, plane.shape, plane.thickness_mm,
    )  # fmt: skip


def plane_mismatch(reported: ScanPlane, requested: ScanPlane) -> tuple[float, float]:
    """``(distance_mm, angle_deg)`` between a frame's reported slice and the one asked for: the
    distance between their centres and the largest angle between their read, phase and
    normal."""
    dist = float(np.linalg.norm(np.asarray(reported.centre_pcs_mm) - requested.centre_pcs_mm))
    cosines = [
        float(np.clip(np.dot(u, v), -1.0, 1.0))
        for u, v in (
            (reported.read, requested.read),
            (reported.phase, requested.phase),
            (reported.normal, requested.normal),
        )
    ]
    return dist, math.degrees(max(math.acos(c) for c in cosines))


def frame_check(frame, plane: ScanPlane, settled_s: float, now_s: float, policy) -> str | None:
    """Why a frame may not be used, or None when it may: never a frame as if it were current.
    ``"missing"``: no frame came (None); ``"stale"``: acquired before the last acknowledged
    command (``settled_s``); ``"plane_mismatch"``: its reported plane beyond
    ``plane_tolerance_mm`` / ``plane_tolerance_deg`` of ``plane`` (within them it is used as
    reported: a scanner that rounds its slice position to 0.01 mm measures); ``"too_old"``:
    older than ``max_frame_age_s`` now."""
    if frame is None:
        return "missing"
    if frame.acquired_s < settled_s:
        return "stale"
    dist, angle = plane_mismatch(frame.plane, plane)
    if dist > policy.plane_tolerance_mm or angle > policy.plane_tolerance_deg:
        return "plane_mismatch"
    if now_s - float(frame.acquired_s) > policy.max_frame_age_s:
        return "too_old"
    return None


#: what each of ``frame_check``'s reasons adds to a stage's (frames discarded, requests with no
#: frame, plane mismatches)
LOST_COUNTS = {
    "missing": np.array([0, 1, 0]),
    "stale": np.array([1, 0, 0]),
    "too_old": np.array([1, 0, 0]),
    "plane_mismatch": np.array([1, 0, 1]),
}


def frame_usable(frame, plane: ScanPlane, settled_s: float, now_s: float, policy) -> bool:
    """``frame_check`` finds nothing against the frame."""
    return frame_check(frame, plane, settled_s, now_s, policy) is None


# -- the evidence at the target -----------------------------------------------------------------


def tip_bound_mm(estimate, P, target_tip) -> float:
    """The 95 % bound on the tip's distance from ``target_tip``: ``|e| + sqrt(χ²₃(0.95) ·
    λ_max(P_tip))`` with ``e`` the estimated tip's error and ``P_tip`` the tracker's (3, 3) tip
    block, mm.

    Why the chi-square 3-D bound and not ``|e| + 1.96 σ`` along ``e``: the true tip lies in the
    95 % ellipsoid of P about the estimate, and every point of it is within this bound of the
    target, whatever the direction of the error and however small it is. The bound along
    ``e`` linearises the distance, which fails exactly where verification is decided, near
    the target: at ``e = 0`` with an isotropic P the distance is σ·χ₃, and 1.96 σ covers only
    72 % of it (2.80 σ covers 95 %). Away from the target it is conservative, where nothing is
    verified anyway.

    The loop takes ``P`` from its ``NeedleTracker`` (which fused the same frames as the still
    estimate). Until the filter measures per slice (issue 19.2), that P takes a slice's
    across coordinate as measured; the verification therefore also asks for the cross slice,
    which does measure it (``Evidence.verified``).

    Measured coverage (tuning seeds, the evaluated loop; ``d² = eᵀ P⁻¹ e`` of the estimate's
    error against the true tip, χ²₃-distributed if P were honest: mean 3, 95 % under 7.81):

    - ``thesis``, seeds 1000-1199: estimate minus true tip median 0.13 mm, p95 0.43 mm; d²
      mean 0.35, 100 % under 7.81. P is about 8× too large in variance there: the loop's
      filter takes III-6's 1 mm² per frame (``LOOP_KALMAN``), and the still needle's process
      noise (0.01 mm² a frame) keeps λmax at 0.11-0.15 mm² after 8-12 frames, so a tip verifies
      only within about 0.5 mm of its aim.
    - ``lab``, seeds 4000-4099: estimate minus true tip median 5.3 mm; d² mean 511, 45 % under
      7.81. Here P is far too small, and not because of R: the frames agree with each other
      (the found tips of the last pose within about 1 mm of their median) and are wrong together
      (the finder takes an earlier insertion's track end for the tip: ``feedback.needle_finder``,
      ``ArtefactCalibration.blooms``).
    - Tried: the still frames with ``R = segmentation_sd_mm² = 0.25 mm²``. ``thesis`` 191 of
      200 verified (188 with 1 mm²), d² under 7.81 in 98.5 %; but ``lab`` 11 of 100 verified
      with one false (seed 4020, true tip 8.15 mm off, estimate 8.5 mm wrong). Not kept: a
      tighter bound is safe only once the lab's measurements are."""
    e = np.asarray(target_tip, float) - np.asarray(estimate, float)[:3]
    P_tip = np.asarray(P, float)[:3, :3]
    lam = float(np.max(np.linalg.eigvalsh(0.5 * (P_tip + P_tip.T))))
    return float(np.linalg.norm(e)) + math.sqrt(CHI2_3D_95 * max(lam, 0.0))


@dataclasses.dataclass(frozen=True)
class Evidence:
    """What the loop has measured of the still needle at its current pose at the target depth.

    Attributes
    ----------
    in_plane : frames in which the needle was found in the first slice's orientation (and
        the filter's gate did not reject it).
    cross : the same in the cross slice's orientation.
    bound_mm : ``tip_bound_mm`` of the estimate, mm.
    reimages : re-imaging rounds taken at this pose.
    widened : the widened search was taken at this pose.
    """

    in_plane: int = 0
    cross: int = 0
    bound_mm: float = math.inf
    reimages: int = 0
    widened: bool = False

    @property
    def measured(self) -> bool:
        """The needle was found in a frame at this pose."""
        return self.in_plane + self.cross > 0

    def verified(self, policy) -> bool:
        """Measured in both slices, the bound under ``verify_tolerance_mm``."""
        return self.in_plane > 0 and self.cross > 0 and self.bound_mm < policy.verify_tolerance_mm

    @classmethod
    def of(cls, found: list, estimate, P, setup, looked: list) -> Evidence:
        """From ``found = [((tip, base), in_a), ...]``, the estimate and its P, and the rounds
        ``looked`` at this pose ("reimage", "widen")."""
        n_a = sum(1 for _, in_a in found if in_a)
        return cls(
            n_a, len(found) - n_a, tip_bound_mm(estimate, P, setup.target_tip),
            looked.count("reimage"), "widen" in looked,
        )  # fmt: skip


def look_frames(kind: str | None, policy) -> int:
    """How many frames of the still needle a round takes: the first (``kind`` None, after the
    stage's own frame) ``final_frames - 1``, a re-imaging ``final_frames``, the widened search
    one per offset and slice."""
    if kind is None:
        return policy.final_frames - 1
    if kind == "reimage":
        return policy.final_frames
    if kind == "widen":
        return len(policy.widen_offsets_mm) * (2 if policy.cross_plane else 1)
    raise FeedbackError(f"look: expected None, 'reimage' or 'widen', got {kind!r}")


def look_plane(kind, i: int, found: list, plane_a: ScanPlane, x_first, setup, policy):
    """The slice of the ``i``-th frame of a round (``look_frames``): the first round and a
    re-imaging alternately across and in the first slice (``still_plane``); the widened search
    the first slice shifted along its normal and the cross slice along its own (the first
    slice's phase) by each of ``widen_offsets_mm``. Returns (plane, in_a, expected x)."""
    if kind != "widen":
        return still_plane(i, found, plane_a, x_first, setup, policy)
    ref = still_estimate(found, plane_a, x_first, setup) if found else x_first
    per = 2 if policy.cross_plane else 1
    o = float(policy.widen_offsets_mm[i // per])
    if i % per == 0:
        centre = plane_a.centre_pcs_mm + o * plane_a.normal
        return dataclasses.replace(plane_a, centre_pcs_mm=centre), True, ref
    p_a = frames.apply_direction(setup.rbf_from_pcs, plane_a.phase)
    return cross_plane(plane_a, ref[:3] + o * p_a, setup), False, ref


def unverified_reason(evidence: Evidence | None, steps, estimate, reinsertions: int,
                      setup: LoopSetup, policy) -> str:
    """Why a loop that ends on "hold" at ``steps`` could not verify the tip, in words: what
    was not measured, what held the bound over the tolerance, what was left (issue 19: an
    unverified loop holds and says so)."""
    ev = Evidence() if evidence is None else evidence
    if not ev.measured:
        looked = f"{ev.reimages} re-imaging round(s)"
        looked += ", the widened search" if ev.widened else ""
        return f"the needle was not found in any frame at the target depth (after {looked})"
    parts = []
    if not (ev.in_plane and ev.cross):
        which = "the first slice" if ev.in_plane else "the cross slice"
        parts.append(f"the tip was found in {which} only")
    short = float((setup.target_tip - np.asarray(estimate, float)[:3]) @ setup.target_dir)
    if int(steps[4]) >= int(setup.model.step_upper[4]) and short > 0.0:
        parts.append(f"J5 is at its travel limit with the tip {short:.1f} mm short of the target")
    dist = float(np.linalg.norm(setup.target_tip - np.asarray(estimate, float)[:3]))
    parts.append(
        f"the tip is estimated {dist:.1f} mm from the target, its 95 % bound {ev.bound_mm:.1f} mm"
        f" over the {policy.verify_tolerance_mm:g} mm tolerance"
    )
    if reinsertions >= policy.max_reinsertions:
        parts.append(f"all {policy.max_reinsertions} re-insertions were used")
    return "; ".join(parts)


#: the causes an ``unverified_reason`` names, as (cause, the words its part of the reason holds),
#: in the order ``unverified_cause`` tries them
UNVERIFIED_CAUSES = (
    ("needle not found at the target depth", "the needle was not found in any frame"),
    ("J5 at its travel limit, the tip short", "J5 is at its travel limit"),
    ("tip found in one slice only", " slice only"),
    ("tip measured, its 95 % bound over the tolerance", "its 95 % bound"),
)


def unverified_cause(reason: str) -> str:
    """The first ``UNVERIFIED_CAUSES`` cause whose words an ``unverified_reason`` holds ("other"
    when none does: a reason from elsewhere, e.g. the open loop's)."""
    for cause, words in UNVERIFIED_CAUSES:
        if words in (reason or ""):
            return cause
    return "other"


def outcome_of(action: str) -> str:
    """The outcome of a loop that ended on ``action``: only a "stop" (``decide`` stops only on
    a verified tip) is ``"at_target_verified"``."""
    return "at_target_verified" if action == "stop" else "unverified"


# -- the filter's inputs ------------------------------------------------------------------------


def control_input(last_steps, steps, model: RobotModel) -> tuple[float, np.ndarray]:
    """The command history as control input: the J5 advance since the last estimate (eq. 28's
    ``advance_mm``) and what the rest of the commanded change does to the needle (6,)."""
    tip, d = nominal(steps, model)
    t_old, d_old = nominal(last_steps, model)
    advance = float(model.q_from_steps(steps)[4] - model.q_from_steps(last_steps)[4])
    return advance, np.concatenate([tip - t_old - advance * d, d - d_old])


def filter_inputs(started: bool, last_steps, steps, offset, z, setup: LoopSetup, policy) -> dict:
    """The tracker's keywords for this stage: the first of an insertion re-orients at the needle
    expected (the nominal needle moved by ``offset``; eq. 27's x_planned), the others predict
    along the J5 advance with the command history since ``last_steps`` as control input; the
    noise with the chord's direction variance of the measurement ``z`` (``measurement_settings``).
    """
    settings = measurement_settings(setup.kalman, z, policy)
    if not started:
        tip, d = nominal(steps, setup.model)
        x_planned = np.concatenate([tip + offset, d])
        return {"mode": "reorientation", "x_planned": x_planned, "settings": settings}
    advance, shift = control_input(last_steps, steps, setup.model)
    return {"mode": "insertion", "advance_mm": advance, "control": shift, "settings": settings}


def measurement_settings(base: KalmanSettings, z, policy) -> KalmanSettings:
    """``base`` with the measured chord's direction variance (``LoopPolicy.direction_variance``)
    when there is a measurement ``z = (tip, base)``; ``base`` itself without one."""
    if z is None:
        return base
    var = policy.direction_variance(
        float(np.linalg.norm(z[0] - z[1])), base.measurement_direction_variance
    )
    return dataclasses.replace(base, measurement_direction_variance=var)


def still_plane(i: int, found: list, plane_a: ScanPlane, x_first, setup: LoopSetup, policy):
    """The slice of the ``i``-th extra frame of the still needle: alternately the cross slice
    (through the tip estimated so far) and the first one. Returns (plane, in_a, expected x)."""
    in_a = i % 2 == 1 or not policy.cross_plane
    ref = still_estimate(found, plane_a, x_first, setup) if found else x_first
    return (plane_a if in_a else cross_plane(plane_a, ref[:3], setup)), in_a, ref


def still_estimate(found: list, plane_a: ScanPlane, x, setup: LoopSetup) -> np.ndarray:
    """The needle standing still, from frames ``found`` = [((tip, base), in_a), ...] in
    ``plane_a`` and its cross plane: each component across the needle from the plane that holds
    it, along the needle from all (medians); the direction likewise from the bases. ``x`` fills
    what none saw."""
    t_cal = setup.rbf_from_pcs
    r = frames.apply_direction(t_cal, plane_a.read)
    n_a = frames.apply_direction(t_cal, plane_a.normal)
    p_a = frames.apply_direction(t_cal, plane_a.phase)
    tip, base = x[:3].copy(), x[:3] - 20.0 * x[3:]
    out = []
    for k, ref in ((0, tip), (1, base)):
        a = [z[k] for z, in_a in found if in_a]
        b = [z[k] for z, in_a in found if not in_a]
        v = ref.copy()
        pts = np.array(a + b)
        if len(pts):
            v = v + np.median((pts - ref) @ r) * r
        if a:
            v = v + np.median((np.array(a) - ref) @ p_a) * p_a
        if b:
            v = v + np.median((np.array(b) - ref) @ n_a) * n_a
        out.append(v)
    return np.concatenate([out[0], normalised_direction(np.r_[out[0], out[0] - out[1]])[3:]])


# -- decisions ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Decision:
    """What ``decide`` chose at one stage.

    Attributes
    ----------
    action : "advance" (the next stage), "adjust" (one in-tissue correction, ``change``),
        "reinsert" (retract, re-orient, re-insert), "reimage" (more frames of the still
        needle), "widen" (frames in shifted slices), "stop" (verified at the target: the loop
        ends ``"at_target_verified"``), "hold" (the loop ends ``"unverified"``).
    final_offset : (3,) the tip offset at the target depth the next re-aim compensates.
    change : (5,) int, the in-tissue correction for "adjust" (may be all zero: nothing left to
        move within the bound), else None.
    lateral_error_mm : distance of the estimated tip from the planned needle line, mm.
    tip_error_mm : distance of the estimated tip from the target, mm.
    verified : at the target, ``Evidence.verified`` (False before it).
    bound_mm : at the target, the evidence's 95 % bound on the tip's distance from the
        target (``tip_bound_mm``), mm; NaN before it.
    """

    action: str
    final_offset: np.ndarray
    change: np.ndarray | None
    lateral_error_mm: float
    tip_error_mm: float
    verified: bool = False
    bound_mm: float = math.nan

    @property
    def record(self) -> tuple:
        """``(lateral_error_mm, tip_error_mm, action, bound_mm)``: the stage record's part."""
        return self.lateral_error_mm, self.tip_error_mm, self.action, self.bound_mm


def correction_plan(steps, error_rbf_mm, corrections: int, depth_mm: float, setup, policy):
    """The ``corrections`` bounded in-tissue corrections left, chained (each on the error the
    last leaves, through the tip's Jacobian at ``steps``): (the first change (5,) int or None
    when none is left, the predicted remaining error (3,) mm). Each joint of J1-J4 within the
    bound at ``depth_mm + max_final_adjustment_mm`` (J3 one-sided), J5 within
    ``max_final_adjustment_mm``."""
    bound = policy.correction_bound_steps(depth_mm + policy.max_final_adjustment_mm, setup.model)
    max_j5 = int(policy.max_final_adjustment_mm / setup.j5_step)
    first, residual = None, np.asarray(error_rbf_mm, float).copy()
    for _ in range(corrections):
        change, residual = in_tissue_correction(
            steps, residual, bound, setup.tissue_sign, max_j5_steps=max_j5, model=setup.model
        )
        first = change if first is None else first
    return first, residual


def look_further(evidence: Evidence, policy) -> str:
    """What the loop does when the tip is not verified: "reimage" while re-imaging rounds are
    left, then "widen" once when a slice has not found the needle (``widen_offsets_mm``; a
    needle found in both is not lost, its bound is what is short), then "hold"."""
    if evidence.reimages < policy.max_reimages:
        return "reimage"
    both = evidence.in_plane > 0 and evidence.cross > 0
    if policy.widen_offsets_mm and not evidence.widened and not both:
        return "widen"
    return "hold"


def decide(
    *,
    steps,
    at_target: bool,
    depth_mm: float,
    estimate,
    offset,
    measured: bool,
    stage: int,
    previous: dict,
    final_offset,
    adjustments: int,
    reinsertions: int,
    setup: LoopSetup,
    policy: LoopPolicy,
    evidence: Evidence | None = None,
) -> Decision:
    """The decision table (``procedure.intraop``'s docstring, step 7).

    Before the target depth: the tip's offset across the needle (``offset``, measured at this
    stage) differs from the one the last insertion saw at this stage (``previous``; the first
    insertion: from the planned line) by more than ``early_reinsert_tolerance_mm`` (first
    insertion ``first_insertion_abort_mm``) and re-insertions are left -> "reinsert", with the
    target-depth offset predicted from this stage's change; a stage without a measurement, here
    or in the last insertion, compares nothing -> "advance".

    At the target depth, on the ``evidence`` of this pose (None: nothing measured), never on a
    prediction alone (issue 19):

    ============================================  ==============================================
    nothing of the needle found at this pose       look further (``look_further``: "reimage",
                                                   then "widen", then "hold")
    estimate within ``target_tolerance_mm``        "stop" when verified (both slices, the 95 %
                                                   bound under ``verify_tolerance_mm``); else,
                                                   found in both slices with the re-imaging
                                                   spent, "adjust" when a correction moves a
                                                   joint (the bound is held up by the error
                                                   itself: bring the tip nearer); else look
                                                   further
    the corrections left cannot bring the tip      "reinsert" (while re-insertions are left)
    within ``reinsert_tolerance_mm`` across
    a correction left that moves a joint           "adjust" with it
    nothing left to correct                        "stop" when verified, else look further
    that look ends in "hold" on a tip found in     "reinsert" (``reinsert_unverified``, while
    both slices                                    re-insertions are left)
    ============================================  ==============================================
    """
    err = setup.target_tip - estimate[:3]
    miss = float(np.linalg.norm(lateral_part(-err, setup.target_dir)))
    tip_error = float(np.linalg.norm(err))
    can_reinsert = reinsertions < policy.max_reinsertions
    if not at_target:
        expected = previous.get(stage, np.zeros(3))
        deviation = float(np.linalg.norm(lateral_part(offset - expected, setup.target_dir)))
        if not measured or (previous and stage not in previous):
            deviation = 0.0
        tol = policy.early_reinsert_tolerance_mm if previous else policy.first_insertion_abort_mm
        if deviation > tol and can_reinsert:
            predicted = previous.get(-1, np.zeros(3)) + offset - expected
            return Decision("reinsert", predicted, None, miss, tip_error)
        return Decision("advance", final_offset, None, miss, tip_error)
    ev = Evidence() if evidence is None else evidence
    verified = ev.verified(policy)
    settled = "stop" if verified else look_further(ev, policy)
    left = policy.max_final_adjustments - adjustments
    change, residual = correction_plan(steps, err, left, depth_mm, setup, policy)
    reach = float(np.linalg.norm(lateral_part(residual, setup.target_dir)))
    movable = change is not None and bool(np.any(change))
    both = ev.in_plane > 0 and ev.cross > 0
    if not ev.measured:
        action = look_further(ev, policy)
    elif tip_error <= policy.target_tolerance_mm:
        nearer = both and ev.reimages >= policy.max_reimages and movable
        action = "adjust" if not verified and nearer else settled
    elif reach > policy.reinsert_tolerance_mm and can_reinsert:
        action = "reinsert"
    elif movable:
        action = "adjust"
    else:
        action = settled
    spread = ev.bound_mm - tip_error  # the bound's part from P: what no re-aim takes away
    if (  # measured in both slices, re-imaged, nothing left to correct, and still not verified:
        action == "hold"  # the error holds the bound up, and a re-insertion can undo it
        and policy.reinsert_unverified and both and can_reinsert and not movable
        and spread < policy.verify_tolerance_mm
    ):  # fmt: skip
        action = "reinsert"
    change = change if action == "adjust" else None
    return Decision(action, offset, change, miss, tip_error, verified, ev.bound_mm)


# -- re-aim -------------------------------------------------------------------------------------


def aim_steps(tip_rbf_mm, fallback, setup: LoopSetup, policy) -> np.ndarray:
    """The step vector whose nominal tip is nearest ``tip_rbf_mm`` with the needle within the
    orientation tolerance of the plan's (II-E's optimal discretisation, the tolerance widened
    step by step up to ``max_aim_angle_deg`` while the tip is off by more than
    ``aim_tip_tolerance_mm``), J5 ``aim_j5_reserve_mm`` short of its limit when such a pose
    exists (else without the reserve); ``aim_by_jacobian`` from ``fallback`` when no such pose
    is near enough."""
    model = setup.model
    reserve = int(math.ceil(policy.aim_j5_reserve_mm / setup.j5_step - 1e-9))
    boxes = [None]
    if reserve > 0:
        boxes.insert(0, np.r_[model.step_upper[:4], model.step_upper[4] - reserve])
    for upper in boxes:
        best = _aim_within(tip_rbf_mm, upper, setup, policy)
        if best is not None and best.tip_error_mm <= policy.aim_tip_tolerance_mm:
            return np.asarray(best.steps, dtype=np.int64)
    # no pose along a direction near the plan's (the offset line misses a helper circle of the
    # IK, or a joint limit): turn the needle as little as the tip needs
    near = aim_by_jacobian(fallback, tip_rbf_mm, model)
    if best is None:
        return near
    near_err = float(np.linalg.norm(nominal(near, model)[0] - tip_rbf_mm))
    return near if near_err < best.tip_error_mm else np.asarray(best.steps, dtype=np.int64)


def _aim_within(tip_rbf_mm, step_upper, setup: LoopSetup, policy):
    """``optimal_steps`` within ``step_upper`` (None: the joint limits), the orientation
    tolerance doubled from ``orientation_tolerance_deg`` up to ``max_aim_angle_deg`` until the
    tip is within ``aim_tip_tolerance_mm``: the best ``Discretisation`` found, or None."""
    best = None
    angle = policy.orientation_tolerance_deg
    while True:
        try:
            res = optimal_steps(
                tip_rbf_mm, setup.target_dir, angle, setup.model, step_upper=step_upper
            )
            if best is None or res.tip_error_mm < best.tip_error_mm - 1e-9:
                best = res
        except UnreachableError:
            pass
        if (best is not None and best.tip_error_mm <= policy.aim_tip_tolerance_mm) or (
            angle >= policy.max_aim_angle_deg
        ):
            return best
        angle = min(2.0 * angle, policy.max_aim_angle_deg)


def reaim(goal, entry_steps, final_offset, setup: LoopSetup, policy) -> np.ndarray:
    """The next insertion's goal (its pose at the target depth): the nominal tip aimed at
    ``target − learning_gain · b`` with ``b = final_offset`` the offset measured at the target
    depth, along the plan's direction (eq. 8-9 via II-E's discretisation, ``aim_steps``)."""
    at_depth = np.array(goal, dtype=np.int64)
    at_depth[4] = entry_steps[4] + setup.depth_steps
    tip = nominal(at_depth, setup.model)[0]
    aim_tip = tip + policy.learning_gain * (setup.target_tip - tip - final_offset)
    return aim_steps(aim_tip, goal, setup, policy)
