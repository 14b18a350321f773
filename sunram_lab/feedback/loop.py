"""The closed feedback loop the thesis proposes but does not run (II-F last paragraph, IV-F).

"Based on the newly acquired state estimation ... the system either retracts itself and
reorients if the difference between planned and estimated is large or adjusts only slightly
during insertion. Reorientation involves retraction from the breast, recalibrating to the newly
estimated position and orientation, and moving to the planned trajectory for J1-J4 and inserting
again along J5" (II-F). ``run_loop`` does that, with its collaborators passed in:

``robot.move_to(steps) -> acknowledged steps``
    sends one integer set-point (5,) and returns once the controller acknowledged it (the steps
    it reports, which the loop keeps as the command history);
``scanner.acquire(plane) -> frame | None``
    asks for the next real-time frame at a ``ScanPlane``; a frame has ``pixels``, ``plane`` and
    ``acquired_s`` (the scanner's acquisition time); None when no frame came in time (dropped);
``segmenter(frame, hint) -> NeedleSegment | None``
    the needle in the frame (``classical_segmenter`` wraps ``segment_needle``; the segmentation
    service's client fits behind the same call);
``clock() -> seconds``
    the time base the frames are stamped in (the simulated twin's clock, or the scanner's
    synchronised clock in the lab).

The procedure (thesis II-D.3 and II-F):

1. The poses up to the entry run as planned (in air, no feedback).
2. **Insertion in stages**: J5 advances ``first_feedback_depth_mm`` into tissue (II-F: 10 mm for
   a first recognition), then ``stage_mm`` (10 mm) per stage up to the target depth; J1-J4
   stay where the insertion aimed them.
3. At each stage a frame is requested at a slice through the needle the loop expects: the
   nominal pose's needle moved by the tip offset seen so far at that depth. The slice holds the
   needle and is turned about it to hold the direction J3 moves the tip (``plane_orientation
   = "pitch"``): J3's shortfall, J4's sag and a needle bending under its load lie mostly in
   that plane, and a slice only measures the needle *in* it (its offset across the slice is
   the slice's own position). Frames arrive late and some never arrive: a frame is used only if
   it was **acquired after the robot acknowledged its last command**, is at the requested
   plane, and is not older than ``max_frame_age_s`` when it is used; otherwise it is discarded
   and the next one requested (up to ``max_frame_attempts``). When the slice shows no needle
   the cross slice (below) is tried; without a usable frame the stage goes on with the
   prediction alone (eq. 28-29 without the update).
4. The segmented tip and base go through the calibration to RBF, into the filter
   (``NeedleTracker`` with gating): the first stage of an insertion in ``"reorientation"`` mode
   with the expected state as ``x_planned`` (eq. 27), the following ones in ``"insertion"``
   mode with the J5 advance as ``advance_mm`` (eq. 28) and the joint changes commanded since the
   last estimate added to the prediction (the control input, from the command history). **At
   the target depth** the needle stands still and ``final_frames`` frames are taken,
   alternately in the cross slice (at right angles to the first, through the measured tip: it
   sees the offset across the first slice) and the first; they go through the filter as a
   still state (process noise ``static_process_variance_mm2``), and the estimate takes each
   component across the needle from the slice that holds it, along the needle from all
   (medians).
5. **Learning the offset instead of the joints.** A fit of joint offsets to one shallow
   measurement cannot tell a parallel shift from a tilt, and no joint offset represents a
   needle that bends more the deeper it goes (∝ depth²). What the next insertion needs is only
   where the physical tip ends up at the target depth relative to where the nominal pose puts
   it: the offset ``b = x̂ − FK(q)`` measured there. The re-insertion aims the *nominal* tip at
   ``target − learning_gain · b``, along the plan's direction, by II-E's optimal discretisation
   (``optimal_steps``, the orientation tolerance widened step by step up to
   ``max_aim_angle_deg`` when the tip needs it; ``aim_by_jacobian`` when no pose along that
   direction exists). Zero offsets, J4's sag, J3's shortfall (made constant by 6) and the
   bending at that depth all sit in ``b``; the offset J5's missed steps leave behind as well
   (they accumulate). The estimate's joint calibration δ (``joint_offset_from_estimate``) is
   still fitted at the end and reported (``LoopResult.joint_offset``).
6. **One side for every set-point.** The plan approaches each joint from one side; every
   re-orientation (in air) ends each joint's move from that side, overshooting by
   ``approach_overshoot_steps`` first when it would come from the other (the rule of the
   pneumatic steppers' firmware of the Sunram family). A joint that stops short of its
   set-point on the side it came from (J3 in III-5) then stops short by the same amount every
   time, and that constant is part of ``b``. In tissue no overshoot is possible, so the
   ``one_sided_joints`` (default J3) only move the way they approached.
7. **Decision.** Before the target depth: the tip's offset across the needle differs from the
   one the last insertion saw at this stage (the first insertion: from the planned line) by
   more than ``early_reinsert_tolerance_mm`` (first insertion ``first_insertion_abort_mm``) ->
   retract and re-insert now (the target-depth offset predicted from this stage's change). At
   the target depth: the estimated tip within ``target_tolerance_mm`` of the target -> stop;
   else if the bounded in-tissue corrections left (``max_final_adjustments``) cannot bring
   the tip within ``reinsert_tolerance_mm`` across the needle (predicted through the tip's
   Jacobian) and re-insertions are left (``max_reinsertions``) -> retract J5
   ``retract_clearance_mm`` behind the entry (outside the breast), re-aim (5, 6), re-insert;
   else one in-tissue correction.
8. **In-tissue correction at the target** (``in_tissue_correction``): the integer change of
   J1-J4, **each joint within the in-tissue bound** ``correction_bound_rad(depth)`` (J3 one-
   sided), and of J5 (within ``max_final_adjustment_mm``) that brings the estimated tip
   nearest the target through the tip's Jacobian; then the frames of 4 again. Combinations of
   joints place the tip finer than any one joint's step.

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
import math
from collections.abc import Callable
from typing import Protocol

import numpy as np
from filterpy.kalman import predict as kf_predict

from .. import frames
from ..errors import FeedbackError, UnreachableError
from ..robot.discretise import optimal_steps
from ..robot.kinematics import forward
from ..robot.model import SUNRAM7, RobotModel
from .aim import (  # the aiming geometry lives in feedback.aim; re-exported for callers
    aim_by_jacobian,
    in_tissue_correction,
    joint_offset_from_estimate,
    lateral_part,
    tip_jacobian,
)
from .kalman import (
    GatingSettings,
    KalmanSettings,
    NeedleTracker,
    insertion_transition,
    normalised_direction,
)
from .needle import NeedleSegment, segment_needle
from .scanplane import ScanPlane, plane_through_needle

__all__ = [
    "LoopPolicy",
    "Robot",
    "Scanner",
    "Segmenter",
    "LoopCommand",
    "LoopStage",
    "LoopResult",
    "classical_segmenter",
    "run_loop",
    "LOOP_KALMAN",
]

#: The filter the loop uses: III-6's variances, unit directions, gating on (base jumps drop the
#: direction, a Mahalanobis outlier at 0.999 is rejected).
LOOP_KALMAN = KalmanSettings(gating=GatingSettings(enabled=True))


@dataclasses.dataclass(frozen=True)
class LoopPolicy:
    """How the closed loop inserts, corrects and re-inserts (module docstring, steps 2-8).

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
    target_tolerance_mm : the estimated tip this close to the target ends the loop, mm.
    max_reinsertions : re-insertions allowed per procedure.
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
    cross_plane : take the cross slice (module docstring, 3-4).
    plane_orientation : "pitch" (the slice holds the needle and the direction J3 moves the
        tip) or "scanner" (the slice nearest ``plane_settings``' preferred scanner plane).
    aim_tip_tolerance_mm : the re-aimed nominal tip this close to its aim point is good enough:
        the orientation tolerance is widened until it is, mm.
    max_aim_angle_deg : the widest orientation tolerance a re-aimed insertion may use, deg.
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


class Robot(Protocol):
    """The robot as the loop sees it (the controller link or the twin)."""

    def move_to(self, steps: np.ndarray) -> np.ndarray:
        """Send one set-point (5,) int; return the acknowledged steps once reached."""


class Scanner(Protocol):
    """The real-time scanner as the loop sees it (Access-i, OpenIGTLink or the twin)."""

    def acquire(self, plane: ScanPlane):
        """The next frame at ``plane`` (``pixels``, ``plane``, ``acquired_s``), or None."""


Segmenter = Callable[..., NeedleSegment | None]


def classical_segmenter(frame, hint=None) -> NeedleSegment | None:
    """``segment_needle`` over a frame (its pixels and the plane's spacing), with the hint."""
    return segment_needle(frame.pixels, frame.plane.pixel_spacing_mm, hint=hint)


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
    frames_discarded : frames discarded as stale, at another plane or too old.
    frames_missing : requests that returned no frame.
    measured : a needle was segmented and filtered.
    action : the filter gate's action ("accepted", ...) or "no measurement".
    estimate : (6,) the needle estimate after this stage (tip RBF mm, unit direction).
    lateral_error_mm : distance of the estimated tip from the planned needle line, mm.
    tip_error_mm : distance of the estimated tip from the target, mm.
    decision : "advance", "reinsert", "adjust" (one in-tissue correction), "stop".
    """

    insertion: int
    depth_mm: float
    frames_discarded: int
    frames_missing: int
    measured: bool
    action: str
    estimate: np.ndarray
    lateral_error_mm: float
    tip_error_mm: float
    decision: str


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
    """

    commands: list
    stages: list
    reinsertions: int
    estimate: np.ndarray
    joint_offset: np.ndarray
    trackers: list
    seconds: float

    @property
    def steps(self) -> np.ndarray:
        """(n, 5) int: every acknowledged set-point."""
        return np.array([c.steps for c in self.commands], dtype=np.int64).reshape(-1, 5)


class _Commander:
    """Sends set-points through the joint limits and the in-tissue bound; keeps the history."""

    def __init__(self, robot, clock, model: RobotModel, policy: LoopPolicy):
        self.robot, self.clock, self.model, self.policy = robot, clock, model, policy
        self.commands: list[LoopCommand] = []
        self.current: np.ndarray | None = None
        self.settled_s = -math.inf
        self.lo, self.hi = model.step_lower, model.step_upper

    def send(self, steps, kind: str, depth_before_mm: float, depth_after_mm: float):
        requested = np.asarray(steps, dtype=np.int64).reshape(5)
        s = np.clip(requested, self.lo, self.hi)
        in_tissue = max(depth_before_mm, depth_after_mm) > 0
        bound = math.inf
        if in_tissue and self.current is not None:
            bound = self.policy.correction_bound_rad(max(depth_before_mm, depth_after_mm))
            max_steps = np.floor(bound / self.model.step_size[:4] + 1e-9).astype(np.int64)
            delta = np.clip(s[:4] - self.current[:4], -max_steps, max_steps)
            s[:4] = self.current[:4] + delta
        ack = np.asarray(self.robot.move_to(s.copy()), dtype=np.int64).reshape(5)
        if not np.array_equal(ack, s):
            raise FeedbackError(
                f"the robot acknowledged {ack.tolist()} for the set-point {s.tolist()}; "
                "stop and check the controller link"
            )
        self.settled_s = float(self.clock())
        self.commands.append(
            LoopCommand(
                ack, requested, float(depth_after_mm), in_tissue, bound, kind, self.settled_s
            )
        )
        self.current = ack
        return ack


def run_loop(
    robot,
    scanner,
    segmenter,
    path_steps,
    entry_pose: int,
    q_target,
    rbf_from_pcs,
    *,
    clock: Callable[[], float],
    policy: LoopPolicy = LoopPolicy(),  # noqa: B008 (frozen)
    kalman: KalmanSettings = LOOP_KALMAN,
    model: RobotModel = SUNRAM7,
    plane_settings: dict | None = None,
) -> LoopResult:
    """Run one biopsy insertion with image feedback (module docstring, steps 1-8).

    Parameters
    ----------
    robot, scanner, segmenter, clock : the collaborators (module docstring).
    path_steps : (P, 5) int, the discretised planned path (``DiscretePath.steps``); pose
        ``entry_pose`` is the entry, the last pose the target.
    entry_pose : index of the entry pose in ``path_steps``.
    q_target : (5,) the continuous target configuration (``PlannedPath.q_target``), rad/mm:
        the needle line the loop steers onto, and its tip the target.
    rbf_from_pcs : (4, 4) the calibration (PCS -> RBF), for the scan planes and to bring the
        segmented needle into RBF.
    policy : ``LoopPolicy``.
    kalman : the filter's noise and gating (``LOOP_KALMAN``).
    plane_settings : keyword arguments of ``feedback.plane_through_needle`` (fov_mm, matrix,
        prefer, thickness_mm, ...; ``prefer`` counts with ``plane_orientation="scanner"``).

    Returns
    -------
    LoopResult

    Raises
    ------
    FeedbackError
        on malformed inputs or a robot that acknowledges another set-point than the one sent.
    """
    steps = np.asarray(path_steps)
    if steps.ndim != 2 or steps.shape[1] != 5 or not np.issubdtype(steps.dtype, np.integer):
        raise FeedbackError(f"path_steps: expected (P, 5) integer steps, got {steps.shape}")
    if not 0 <= entry_pose < len(steps) - 1:
        raise FeedbackError(f"entry_pose: expected 0..{len(steps) - 2}, got {entry_pose}")
    q_target = np.asarray(q_target, float).reshape(5)
    t_cal = frames.check_transform(rbf_from_pcs, "rbf_from_pcs")
    pcs_from_rbf = frames.invert(t_cal)
    plane_kw = dict(plane_settings or {})
    plane_kw.pop("model", None)
    target_tip, target_dir = forward(q_target, model)
    j5_step = float(model.step_size[4])
    steps = steps.astype(np.int64)
    entry_j5_plan = float(model.q_from_steps(steps[entry_pose])[4])
    total_depth = float(q_target[4] - entry_j5_plan)
    depth_steps = max(int(round(total_depth / j5_step)), 1)
    cmd = _Commander(robot, clock, model, policy)
    t0 = float(clock())
    prior_sd = np.r_[
        policy.joint_offset_prior_steps * model.step_size[:4], policy.j5_offset_prior_mm
    ]
    one_sided = set(policy.one_sided_joints) if policy.approach_overshoot_steps > 0 else set()

    # the side each joint approaches its target from in the plan (-1, 0, +1): the side of the
    # last move of each joint up to the entry
    approach = np.zeros(4)
    moved = np.sign(np.diff(steps[: entry_pose + 1, :4], axis=0))
    for j in range(4):
        nz = moved[:, j][moved[:, j] != 0]
        approach[j] = nz[-1] if len(nz) else 0
    # in tissue a one-sided joint only moves the way it approached (it cannot overshoot there)
    tissue_sign = np.array([approach[j] if j in one_sided else np.nan for j in range(4)])
    # 1. the poses up to the entry, in air, as planned
    for s in steps[: entry_pose + 1]:
        cmd.send(s, "plan", 0.0, 0.0)

    stages: list[LoopStage] = []
    trackers: list[NeedleTracker] = []
    reinsertions = 0
    x_est = np.concatenate([target_tip, target_dir])
    P_est = kalman.process_covariance.copy()
    static_kalman = dataclasses.replace(
        kalman,
        process_position_variance_mm2=policy.static_process_variance_mm2,
        process_direction_variance=max(policy.static_process_variance_mm2 * 1e-4, 1e-9),
    )

    def nominal(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tip, d = forward(model.q_from_steps(s), model, check=False)
        return tip, d

    def aim(tip_rbf_mm: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        """The step vector whose nominal tip is nearest ``tip_rbf_mm`` with the needle within
        the orientation tolerance of the plan's (II-E's optimal discretisation)."""
        best = None
        angle = policy.orientation_tolerance_deg
        while True:
            try:
                res = optimal_steps(tip_rbf_mm, target_dir, angle, model)
                if best is None or res.tip_error_mm < best.tip_error_mm - 1e-9:
                    best = res
            except UnreachableError:
                pass
            if (best is not None and best.tip_error_mm <= policy.aim_tip_tolerance_mm) or (
                angle >= policy.max_aim_angle_deg
            ):
                break
            angle = min(2.0 * angle, policy.max_aim_angle_deg)
        if best is not None and best.tip_error_mm <= policy.aim_tip_tolerance_mm:
            return np.asarray(best.steps, dtype=np.int64)
        # no pose along a direction near the plan's (the offset line misses a helper circle
        # of the IK, or a joint limit): turn the needle as little as the tip needs
        near = aim_by_jacobian(fallback, tip_rbf_mm, model)
        if best is None:
            return near
        near_err = float(np.linalg.norm(nominal(near)[0] - tip_rbf_mm))
        return near if near_err < best.tip_error_mm else np.asarray(best.steps, dtype=np.int64)

    def measure(depth: float, bias: np.ndarray, plane: ScanPlane | None = None):
        """Request frames until one is usable; segment it. ((tip, base) in RBF or None,
        discarded, missing, plane). The plane goes through the needle the loop expects (the
        nominal pose's needle moved by ``bias``, the tip offset measured at this depth so far)
        unless ``plane`` is given."""
        tip_nom, dir_exp = nominal(cmd.current)
        tip_exp = tip_nom + bias
        if plane is None:
            plane = plane_through_needle(
                frames.apply(pcs_from_rbf, tip_exp),
                frames.apply_direction(pcs_from_rbf, dir_exp),
                **plane_kw,
            )
            if policy.plane_orientation == "pitch":
                # turned about the needle to hold the direction J3 moves the tip
                t3 = tip_jacobian(cmd.current, model)[:, 2]
                n = np.cross(dir_exp, t3)
                if np.linalg.norm(n) > 1e-9:
                    n = frames.apply_direction(pcs_from_rbf, n / np.linalg.norm(n))
                    n = n - (n @ plane.read) * plane.read
                    n /= np.linalg.norm(n)
                    plane = ScanPlane(
                        plane.centre_pcs_mm,
                        plane.read,
                        np.cross(n, plane.read),
                        n,
                        plane.pixel_spacing_mm,
                        plane.shape,
                        plane.thickness_mm,
                    )
        base_exp = tip_exp - max(depth, 1.0) * dir_exp
        discarded = missing = 0
        for _ in range(policy.max_frame_attempts):
            frame = scanner.acquire(plane)
            if frame is None:
                missing += 1
                continue
            age = float(clock()) - float(frame.acquired_s)
            same_plane = np.allclose(
                frame.plane.centre_pcs_mm, plane.centre_pcs_mm
            ) and np.allclose(frame.plane.normal, plane.normal)
            # never a frame as if it were current: acquired after the last acknowledged command,
            # at the plane asked for, and fresh enough
            if frame.acquired_s < cmd.settled_s or not same_plane or age > policy.max_frame_age_s:
                discarded += 1
                continue
            hint_tip, _ = plane.pixel_from_rbf(tip_exp, t_cal)
            hint_base, _ = plane.pixel_from_rbf(base_exp, t_cal)
            seg = segmenter(frame, hint=(hint_tip, hint_base))
            if seg is None:
                return None, discarded, missing, plane
            tip, base = seg.to_rbf(frame.plane, t_cal)
            return (tip, base), discarded, missing, plane
        return None, discarded, missing, plane

    def cross_plane(plane: ScanPlane, tip_rbf_mm: np.ndarray) -> ScanPlane:
        """The slice through the needle at right angles to ``plane``, centred on the measured
        tip: it sees the needle's offset across ``plane``, which ``plane`` cannot."""
        return ScanPlane(
            frames.apply(pcs_from_rbf, tip_rbf_mm),
            plane.read,
            -plane.normal,
            plane.phase,
            plane.pixel_spacing_mm,
            plane.shape,
            plane.thickness_mm,
        )

    def still_estimate(found: list, plane_a: ScanPlane, x: np.ndarray) -> np.ndarray:
        """The needle standing still, from frames in ``plane_a`` and its cross plane: each
        component across the needle from the plane that holds it, along the needle from all
        (medians); the direction likewise from the bases. ``x`` fills what none saw."""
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

    def filter_step(tracker, z, x_expect, *, mode, advance=0.0, shift=None, settings=None):
        """One filter step (eq. 25-31) with the chord's direction variance; the prediction alone
        without a measurement. Returns (x, P, action)."""
        base = kalman if settings is None else settings
        if z is not None:
            var = policy.direction_variance(
                float(np.linalg.norm(z[0] - z[1])), base.measurement_direction_variance
            )
            tracker.settings = dataclasses.replace(base, measurement_direction_variance=var)
        if mode == "reorientation":
            if z is not None:
                up = tracker.step(z[0], z[1], mode="reorientation", x_planned=x_expect)
                return up.x, up.P, up.decision.action
            return x_expect.copy(), base.process_covariance.copy(), "no measurement"
        x0 = tracker.x + (0.0 if shift is None else shift)
        if z is not None:
            tracker.x = x0
            up = tracker.step(z[0], z[1], mode="insertion", advance_mm=advance)
            return up.x, up.P, up.decision.action
        x, P = kf_predict(x0, tracker.P, F=insertion_transition(advance), Q=base.process_covariance)
        tracker.x, tracker.P = x, P
        return x, P, "no measurement"

    goal = steps[-1].copy()  # the pose of this insertion at the target depth
    goal_entry_j5 = int(steps[entry_pose][4])
    previous_bias: dict[int, np.ndarray] = {}  # stage -> tip offset seen in the last insertion
    final_bias = np.zeros(3)
    q_now = model.q_from_steps(cmd.current)
    while True:
        # 2. one insertion: to the entry of this pass (in air), then in stages
        entry_steps = goal.copy()
        entry_steps[4] = goal_entry_j5
        pass_entry_j5 = float(model.q_from_steps(entry_steps)[4])
        if reinsertions > 0:
            # re-orient outside the breast: J1-J4 first (J5 stays retracted), then J5 to the
            # entry; every joint ends its move the way the plan approached it (II-D.3's
            # pneumatic steppers' rule: one side for every set-point), so a joint that stops
            # short on the side it came from stops short by the same amount every time
            reorient = cmd.current.copy()
            reorient[:4] = entry_steps[:4]
            move = np.sign(reorient[:4] - cmd.current[:4])
            reverse = (move == -approach) & (approach != 0)
            if policy.approach_overshoot_steps > 0 and np.any(reverse):
                over = reorient.copy()
                over[:4] = np.where(
                    reverse, reorient[:4] - approach * policy.approach_overshoot_steps, over[:4]
                )
                cmd.send(
                    over, "reorient", -policy.retract_clearance_mm, -policy.retract_clearance_mm
                )
            cmd.send(
                reorient, "reorient", -policy.retract_clearance_mm, -policy.retract_clearance_mm
            )
            cmd.send(entry_steps, "reorient", -policy.retract_clearance_mm, 0.0)
        tracker = NeedleTracker(kalman)
        trackers.append(tracker)
        depth = 0.0
        stage = 0
        bias = previous_bias.get(0, np.zeros(3)).copy()
        seen_bias: dict[int, np.ndarray] = {}
        retract = False
        adjustments = 0
        last_steps = cmd.current.copy()
        while True:
            # 3. the next stage along J5 (J1-J4 stay where the insertion aimed them)
            if int(cmd.current[4]) < int(goal[4]):
                step_mm = policy.first_feedback_depth_mm if stage == 0 else policy.stage_mm
                pass_depth = float((goal[4] - entry_steps[4]) * j5_step)
                new_depth = min(depth + step_mm, pass_depth)
                nxt = cmd.current.copy()
                nxt[4] = entry_steps[4] + int(round(new_depth / j5_step))
                if new_depth >= pass_depth - 0.5 * j5_step:
                    nxt[4] = goal[4]
                cmd.send(nxt, "stage", depth, new_depth)
                depth = float(model.q_from_steps(cmd.current)[4] - pass_entry_j5)
            q_now = model.q_from_steps(cmd.current)
            at_target = int(cmd.current[4]) >= int(goal[4])
            # the offset expected here: after a correction the one just seen; else the last
            # insertion's at this stage, moved by how this insertion's differs from it so far
            guess = previous_bias.get(stage)
            if adjustments > 0 or guess is None:
                guess = bias
            elif (stage - 1) in previous_bias and (stage - 1) in seen_bias:
                guess = guess + seen_bias[stage - 1] - previous_bias[stage - 1]
            z, discarded, missing, plane_a = measure(depth, guess)
            if z is None and policy.cross_plane:
                # nothing in the first plane: the needle may be off it; look across it
                z_b, d_b, m_b, _ = measure(
                    depth, guess, cross_plane(plane_a, nominal(cmd.current)[0] + guess)
                )
                discarded, missing = discarded + d_b, missing + m_b
                if z_b is not None:
                    # its offset across the first plane is seen; the rest is the expectation
                    z = z_b
            tip_nom, dir_nom = nominal(cmd.current)
            x_expect = np.concatenate([tip_nom + guess, dir_nom])
            if tracker.x is None:
                x, P, action = filter_step(tracker, z, x_expect, mode="reorientation")
                if z is None:
                    tracker.x, tracker.P = x, P
            else:
                # the command history as control input: what the commanded change since the
                # last estimate does to the needle, beyond the J5 advance of eq. 28
                t_old, d_old = nominal(last_steps)
                advance = float(q_now[4] - model.q_from_steps(last_steps)[4])
                shift = np.concatenate([tip_nom - t_old - advance * dir_nom, dir_nom - d_old])
                x, P, action = filter_step(
                    tracker, z, x_expect, mode="insertion", advance=advance, shift=shift
                )
            last_steps = cmd.current.copy()
            if at_target:
                # 4. still needle at the target depth: more frames, alternately in the cross
                # plane and the first plane, filtered as a still state; the estimate takes each
                # component from the plane that sees it
                found = [] if z is None else [(z, True)]
                x_first = normalised_direction(x)
                for i in range(policy.final_frames - 1):
                    in_a = i % 2 == 1 or not policy.cross_plane
                    ref = still_estimate(found, plane_a, x_first) if found else x_first
                    pl = plane_a if in_a else cross_plane(plane_a, ref[:3])
                    z2, d2, m2, _ = measure(depth, ref[:3] - tip_nom, pl)
                    discarded, missing = discarded + d2, missing + m2
                    if z2 is not None:
                        found.append((z2, in_a))
                    x, P, a2 = filter_step(tracker, z2, x, mode="insertion", settings=static_kalman)
                    action = a2 if action == "no measurement" else action
                    z = z if z is not None else z2
                if found:
                    x = still_estimate(found, plane_a, x_first)
            x_est, P_est = normalised_direction(x), P
            bias = x_est[:3] - tip_nom
            if z is not None:
                seen_bias[stage] = bias.copy()
            err = target_tip - x_est[:3]
            miss = float(np.linalg.norm(lateral_part(-err, target_dir)))
            tip_error = float(np.linalg.norm(err))
            decision = "advance"
            if not at_target:
                # 6. early: the tip away from where this insertion should have it by more than
                # the tolerance (the first insertion: the planned line) -> re-insert now
                # (a stage of no measurement, here or in the last insertion, compares nothing)
                expected = previous_bias.get(stage, np.zeros(3))
                deviation = float(np.linalg.norm(lateral_part(bias - expected, target_dir)))
                if z is None or (previous_bias and stage not in previous_bias):
                    deviation = 0.0
                tol = (
                    policy.early_reinsert_tolerance_mm
                    if previous_bias
                    else policy.first_insertion_abort_mm
                )
                if deviation > tol and reinsertions < policy.max_reinsertions:
                    decision = "reinsert"
                    # the offset at the target depth predicted from this one
                    final_bias = previous_bias.get(-1, np.zeros(3)) + bias - expected
            else:
                final_bias = bias
                # 7. at the target: bounded corrections in tissue, or re-insert when they cannot
                # bring the tip within the tolerance
                left = policy.max_final_adjustments - adjustments
                residual = err.copy()
                for _ in range(left):
                    b_steps = _bound_steps(policy, model, depth + policy.max_final_adjustment_mm)
                    ch, residual = in_tissue_correction(
                        cmd.current,
                        residual,
                        b_steps,
                        tissue_sign,
                        max_j5_steps=int(policy.max_final_adjustment_mm / j5_step),
                        model=model,
                    )
                reach = float(np.linalg.norm(lateral_part(residual, target_dir)))
                if tip_error <= policy.target_tolerance_mm:
                    decision = "stop"
                elif (
                    reach > policy.reinsert_tolerance_mm and reinsertions < policy.max_reinsertions
                ):
                    decision = "reinsert"
                elif left > 0:
                    decision = "adjust"
                else:
                    decision = "stop"
            stages.append(
                LoopStage(
                    reinsertions,
                    depth,
                    discarded,
                    missing,
                    z is not None,
                    action,
                    x_est.copy(),
                    miss,
                    tip_error,
                    decision,
                )
            )
            if decision == "stop":
                break
            if decision == "reinsert":
                retract = True
                break
            if decision == "adjust":
                # 8. one bounded correction of J1-J5 in tissue towards the target
                b_steps = _bound_steps(policy, model, depth + policy.max_final_adjustment_mm)
                ch, _ = in_tissue_correction(
                    cmd.current,
                    err,
                    b_steps,
                    tissue_sign,
                    max_j5_steps=int(policy.max_final_adjustment_mm / j5_step),
                    model=model,
                )
                adjustments += 1
                if not np.any(ch):
                    break
                before = cmd.current.copy()
                nxt = before + ch
                new_depth = depth + ch[4] * j5_step
                cmd.send(nxt, "final", depth, new_depth)
                depth = float(model.q_from_steps(cmd.current)[4] - pass_entry_j5)
                goal = cmd.current.copy()
                # at the target depth again: the loop re-measures there
                continue
            stage += 1
        if not retract:
            break
        # 5. learn: the next insertion aims the nominal tip where the target minus the offset
        # seen at the target depth puts the physical tip (eq. 8-9 via II-E's discretisation)
        previous_bias = dict(seen_bias)
        previous_bias[-1] = final_bias.copy()
        goal_j5_nominal = goal.copy()
        goal_j5_nominal[4] = entry_steps[4] + depth_steps
        aim_tip = nominal(goal_j5_nominal)[0] + policy.learning_gain * (
            target_tip - nominal(goal_j5_nominal)[0] - final_bias
        )
        new_goal = aim(aim_tip, goal)
        goal_entry_j5 = int(new_goal[4] - depth_steps)
        goal = new_goal
        reinsertions += 1
        back = cmd.current.copy()
        back[4] = int(math.floor((pass_entry_j5 - policy.retract_clearance_mm) / j5_step))
        cmd.send(back, "retract", depth, -policy.retract_clearance_mm)
    delta = joint_offset_from_estimate(q_now, x_est, P_est, prior_sd, q_start=q_now, model=model)
    return LoopResult(
        commands=cmd.commands,
        stages=stages,
        reinsertions=reinsertions,
        estimate=x_est,
        joint_offset=delta,
        trackers=trackers,
        seconds=float(clock()) - t0,
    )


def _bound_steps(policy: LoopPolicy, model: RobotModel, depth_mm: float) -> np.ndarray:
    """(4,) int: the in-tissue bound at ``depth_mm`` in whole steps of J1-J4."""
    bound = policy.correction_bound_rad(depth_mm)
    return np.floor(bound / model.step_size[:4] + 1e-9).astype(np.int64)
