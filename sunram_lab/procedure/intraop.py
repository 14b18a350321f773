"""The closed feedback loop the thesis proposes but does not run (II-F last paragraph, IV-F).

"Based on the newly acquired state estimation ... the system either retracts itself and
reorients if the difference between planned and estimated is large or adjusts only slightly
during insertion. Reorientation involves retraction from the breast, recalibrating to the newly
estimated position and orientation, and moving to the planned trajectory for J1-J4 and inserting
again along J5" (II-F). ``run_loop`` does that: a short driver; every rule and decision it
follows is a pure function of ``feedback.policy``, and the needle filter is touched only through
``feedback.NeedleTracker``. Its collaborators are passed in:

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
   and the next one requested (up to ``max_frame_attempts``). The plane the scanner reports is
   compared with the one asked for within ``plane_tolerance_mm`` and ``plane_tolerance_deg``
   and then used as reported (the segmented points go to RBF through it); beyond them the
   frame is a plane mismatch, counted in ``LoopStage.plane_mismatch``. When the slice shows no
   needle the cross slice (below) is tried; without a usable frame the stage goes on with the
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
   the target depth, **never a claim without a measurement** (``feedback.policy.decide`` on
   the pose's ``Evidence``): the tip found in the first *and* the cross slice, its 95 % bound
   on the distance to the target (``tip_bound_mm``, from the filter's P) under
   ``verify_tolerance_mm`` and the estimate within ``target_tolerance_mm`` -> stop, outcome
   ``"at_target_verified"``; the needle not found, or not well enough -> re-image the still
   needle (``max_reimages`` rounds), widen the search (slices shifted by
   ``widen_offsets_mm``) when a slice has not found it, and then hold (outcome
   ``"unverified"``); else if the bounded in-tissue corrections left
   (``max_final_adjustments``) cannot bring the tip within ``reinsert_tolerance_mm`` across
   the needle (predicted through the tip's Jacobian) and re-insertions are left
   (``max_reinsertions``) -> retract J5 ``retract_clearance_mm`` behind the entry (outside
   the breast), re-aim (5, 6), re-insert; else one in-tissue correction.
8. **In-tissue correction at the target** (``in_tissue_correction``): the integer change of
   J1-J4, **each joint within the in-tissue bound** ``correction_bound_rad(depth)`` (J3 one-
   sided), and of J5 (within ``max_final_adjustment_mm``) that brings the estimated tip
   nearest the target through the tip's Jacobian; then the frames of 4 again. Combinations of
   joints place the tip finer than any one joint's step.

The in-tissue bound and the joint-limit clip are ``feedback.policy``'s (its docstring).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..feedback import policy as rules
from ..feedback.aim import joint_offset_from_estimate
from ..feedback.kalman import KalmanSettings, NeedleTracker, normalised_direction
from ..feedback.lesion import LesionSpec, LesionWatch
from ..feedback.policy import LOOP_KALMAN, LoopPolicy, LoopResult, LoopStage
from ..robot.model import SUNRAM7, RobotModel

__all__ = ["run_loop"]


# fmt: off
def run_loop(robot, scanner, segmenter, path_steps, entry_pose: int, q_target, rbf_from_pcs, *,
             clock: Callable[[], float], policy: LoopPolicy = LoopPolicy(),  # noqa: B008 (frozen)
             kalman: KalmanSettings = LOOP_KALMAN, model: RobotModel = SUNRAM7,
             plane_settings: dict | None = None, lesion: LesionSpec | None = None) -> LoopResult:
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
    plane_settings : keyword arguments of ``feedback.plane_through_needle`` (``prefer``,
        ``fov_mm``, ``matrix``, ``thickness_mm``, ``centre_offset_mm``; ``prefer`` counts with
        ``plane_orientation="scanner"``); any other key is refused.
    lesion : ``feedback.lesion.LesionSpec``: follow the lesion in every frame and aim (and
        verify) at where it is now (issue 19.3); None: the planned target throughout. A dark
        lesion's disc goes with each frame to a segmenter that ``takes_dark_disc`` (the
        ``NeedleFinder``: ``LesionWatch.dark_disc``), which must not take it for the bloom.

    Returns
    -------
    LoopResult

    Raises
    ------
    FeedbackError
        on malformed inputs, an unknown ``plane_settings`` key, or a robot that acknowledges
        another set-point than the one sent.
    """
    s = rules.loop_setup(path_steps, entry_pose, q_target, rbf_from_pcs, policy=policy,
                         kalman=kalman, model=model, plane_settings=plane_settings)
    cmd, t0 = rules.CommandLog(policy, model), float(clock())
    watch = None if lesion is None else LesionWatch(lesion, s.target_tip, s.rbf_from_pcs)

    def send(steps, kind, depth_before, depth_after):
        ready = cmd.prepare(steps, kind, depth_before, depth_after)
        cmd.acknowledge(robot.move_to(ready), clock())
    for p in s.steps[: entry_pose + 1]:  # 1. the poses up to the entry, in air, as planned
        send(p, "plan", 0.0, 0.0)

    def measure(depth, offset, lost, plane=None):
        """Frames until one is usable, segmented: ((tip, base) RBF or None, plane); counts in
        ``lost`` the frames discarded, the requests with no frame, the plane mismatches."""
        plane, hint = rules.frame_request(cmd.current, offset, depth, s, policy, plane)
        for _ in range(policy.max_frame_attempts):
            frame = scanner.acquire(plane)
            if (why := rules.frame_check(frame, plane, cmd.settled_s, clock(), policy)) is None:
                takes = watch is not None and getattr(segmenter, "takes_dark_disc", False)
                disc = watch.dark_disc(frame.plane) if takes else None  # not the bloom
                extra = {} if disc is None else {"dark_disc": disc}
                seg = segmenter(frame, hint=hint, **extra)  # the plane as the scanner reports it
                _ = watch and watch.see(frame, seg, hint, model.q_from_steps(cmd.current)[4])
                return None if seg is None else seg.to_rbf(frame.plane, s.rbf_from_pcs), plane
            lost += rules.LOST_COUNTS[why]
        return None, plane

    stages, trackers, previous, final, reinsertions = [], [], {}, np.zeros(3), 0
    goal = s.steps[-1].copy()
    entry = np.r_[goal[:4], s.steps[entry_pose][4]]
    while True:  # 2. one insertion: from the entry of this pass, in stages
        pass_entry = float(model.q_from_steps(entry)[4])
        trackers.append(tracker := NeedleTracker(kalman))
        depth, stage, adjustments, seen, look = 0.0, 0, 0, {}, None
        offset, last = previous.get(0, np.zeros(3)).copy(), cmd.current.copy()
        while True:
            lost = np.zeros(3, dtype=int)  # frames discarded, requests with no frame, mismatches
            if look is None:  # a new pose: 3. the next stage along J5 and its frame
                nxt = rules.stage_setpoint(cmd.current, goal, entry, depth, stage, policy, model)
                if nxt is not None:
                    send(nxt[0], "stage", depth, nxt[1])
                    depth = float(model.q_from_steps(cmd.current)[4] - pass_entry)
                at_target, tip_nom = cmd.current[4] >= goal[4], rules.nominal(cmd.current, model)[0]
                guess = rules.expected_offset(stage, adjustments, offset, previous, seen)
                z, plane_a = measure(depth, guess, lost)
                across, in_a = rules.cross_plane(plane_a, tip_nom + guess, s), z is not None
                if z is None and policy.cross_plane:  # the needle may be off the slice: across
                    z = measure(depth, guess, lost, across)[0]
                x, P, action = tracker.track(z, **rules.filter_inputs(
                    tracker.x is not None, last, cmd.current, guess, z, s, policy))
                last, x_first = cmd.current.copy(), normalised_direction(x)
                found, looked = [] if z is None or action == "rejected" else [(z, in_a)], []
            else:  # the same still pose: another round of frames (re-image, widened search)
                z, action = None, "no measurement"
            for i in range(rules.look_frames(look, policy) if at_target else 0):  # 4. still needle
                plane, in_a, ref = rules.look_plane(look, i, found, plane_a, x_first, s, policy)
                z2 = measure(depth, ref[:3] - tip_nom, lost, plane)[0]
                still = rules.measurement_settings(s.still_kalman, z2, policy)
                x, P, a2 = tracker.track(z2, mode="insertion", advance_mm=0.0, settings=still)
                found += [] if z2 is None or a2 == "rejected" else [(z2, in_a)]
                action, z = (a2 if action == "no measurement" else action), z or z2
            x_est = rules.still_estimate(found, plane_a, x_first, s) if at_target and found else x
            x_est = normalised_direction(x_est)
            offset = x_est[:3] - tip_nom
            seen |= {} if z is None else {stage: offset.copy()}
            s_now, aim_cov = (s, np.zeros((3, 3))) if watch is None else watch.aimed(s)
            P_aim = P + np.pad(aim_cov, (0, len(P) - 3))  # the bound: tip's and lesion's
            ev = rules.Evidence.of(found, x_est, P_aim, s_now, looked) if at_target else None
            d = rules.decide(steps=cmd.current, at_target=at_target, depth_mm=depth,
                             estimate=x_est, offset=offset, measured=z is not None, stage=stage,
                             previous=previous, final_offset=final, adjustments=adjustments,
                             reinsertions=reinsertions, setup=s_now, policy=policy, evidence=ev)
            final = d.final_offset
            stages.append(LoopStage(reinsertions, depth, *map(int, lost), z is not None, action,
                                    x_est.copy(), *d.record))
            look = d.action if d.action in ("reimage", "widen") else None
            looked += [look] if look else []
            if d.action == "adjust":  # 8. one bounded correction in tissue
                adjustments += 1
                send(cmd.current + d.change, "final", depth, depth + d.change[4] * s.j5_step)
                depth = float(model.q_from_steps(cmd.current)[4] - pass_entry)
                goal = cmd.current.copy()
            elif d.action == "advance":
                stage += 1
            elif look is None:  # "stop" (verified) or "hold"; a "reinsert" goes on below
                break
        if d.action != "reinsert":
            break
        # 5. learn: the next insertion aims where the offset seen at the target depth is undone
        previous = {**seen, -1: final.copy()}
        goal = rules.reaim(goal, entry, final, s_now, policy)
        reinsertions += 1
        back = rules.retract_setpoint(cmd.current, pass_entry, policy, model)
        send(back, "retract", depth, -policy.retract_clearance_mm)
        # re-orient outside the breast; each joint ends its move the way the plan approached it
        entry = np.r_[goal[:4], goal[4] - s.depth_steps]
        for p, d0, d1 in rules.reorient_setpoints(cmd.current, entry, s.approach, policy):
            send(p, "reorient", d0, d1)
    q_now = model.q_from_steps(cmd.current)
    delta = joint_offset_from_estimate(q_now, x_est, P, s.prior_sd, q_start=q_now, model=model)
    outcome = rules.outcome_of(d.action)  # the outcome: only on a measurement, and why not
    why = "" if outcome == "at_target_verified" else rules.unverified_reason(
        ev, cmd.current, x_est, reinsertions, s_now, policy)
    return LoopResult(cmd.commands, stages, reinsertions, x_est, delta, trackers,
                      float(clock()) - t0, outcome, {} if watch is None else watch.fields(), why)
# fmt: on
