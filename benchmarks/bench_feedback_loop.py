"""Closed-loop timing: one loop iteration's compute (target < 10 ms) and one whole simulated
procedure (target < 2 s on one core); then the loop as issue 19 evaluates it (the needle
finder with its artefact calibration, the lesion followed, a lesion drawn per procedure) per
world: the preparation's and the closed loop's CPU seconds per procedure against issue 19's
0.5 s, and the finder's time per 256² frame. Prints the ratios to the targets.

Measured 2026-12-17 (2-core machine, CPU s per procedure, preparation + closed loop, medians
of seeds 4000-4002): before the robust calibration fit and the finder's line median, thesis
1.63 + 1.69, lab 1.27 + 3.47, harsh 1.20 + 0.77 (seeds 4000-4003); after, thesis 1.32 + 1.58,
lab 1.04 + 2.86, harsh 1.10 + 2.16; the finder 16-28 ms per 256² frame. Issue 19's 0.5 s is
not met (ratio 6-8): the loop renders and segments ~80 frames of 256² at ~15 + ~20 ms each;
the iteration's compute (segmentation, filter, aim) is 6-9 ms against its 10 ms.

Measured 2026-12-18, the same seeds, by the OpenCV threads this process runs with (OpenCV's
default on 2 cores, then ``OPENCV_FOR_THREADS_NUM=1`` as ``sunram-lab reproduce`` and pytest
run it; the finder's rows are the same value for value): thesis 0.75 + 0.95 -> 0.71 + 0.76 s,
lab 0.70 + 2.03 -> 0.70 + 1.62 s, harsh 0.70 + 1.34 -> 0.69 + 1.09 s; the finder 11-14 ->
6.6-8.6 ms a frame; the iteration's compute 4.5 -> 4.4 ms. Issue 19's 0.5 s is still not met
(ratio 3.0-4.6 with one thread).

Measured 2026-12-18 again, one OpenCV thread, the same seeds, two runs (their spread is the
machine's noise), with the loop's own compute per frame (``own_ms_per_frame``: ``run_loop``'s
CPU less the twin's rendering and robot physics inside it, over the frames the finder saw): per
procedure thesis 1.61-1.65 s (ratio 3.2-3.3 to issue 19's 0.5 s), lab 2.69-3.43 s (5.4-6.9),
harsh 2.11-3.19 s (4.2-6.4); the finder 10.2-10.3 / 10.1-12.0 / 7.7-8.9 ms a frame; **the loop's
own compute 14.4-15.6 / 15.2-20.9 / 12.9-20.0 ms a frame against issue 19's 10 ms including the
lesion (ratio 1.3-2.1): not met**. The ``iteration_ms`` below (4.5-7.9 ms) times the first
segmenter (``segment_needle``) on one frame, not the finder, the lesion search and the
decisions the evaluated loop runs; it is kept as the baseline the issue names ("today's
code").

Measured 2026-12-18 (a slower machine: the same code took ~1.5× yesterday's CPU), one OpenCV
thread, before and after the speed-ups that change no result (the hint's lines thresholded by a
count instead of a running median, the plane's transforms and single poses kept, the twin's
void and tracks in one vectorised cylinders kernel, the frame's signal in single precision;
22 closed-loop rows identical, bit for bit), two interleaved runs each, the closed loop's CPU
per procedure: thesis 1.31-1.40 -> 1.13-1.26 s, lab 2.72-2.99 -> 2.30-2.37 s, harsh
1.94-1.98 -> 1.66-1.77 s (12-17 % less); the preparation unchanged (1.10-1.29 s: the
calibration scan's rendering ~0.45 s and its calibration ~0.55 s); whole procedure thesis
2.40-2.64 -> 2.32-2.55 s (ratio 4.6-5.1 to issue 19's 0.5 s), lab 3.84-4.18 -> 3.49-3.64 s
(7.0-7.3); the finder's median 13.2-14.5 -> 12.1-14.5 ms a frame (its mean over the frames
of 3 thesis and 4 lab procedures replayed, each frame's best of 5: 16.4 -> 13.0 and 16.0 ->
11.0 ms); the loop's own compute 21.7-23.9 -> 19.9-22.3 ms a frame. **Issue 19's 0.5 s and
10 ms are not met.**"""

from __future__ import annotations

import time

import numpy as np

from sunram_lab.feedback.aim import joint_offset_from_estimate
from sunram_lab.feedback.kalman import NeedleTracker
from sunram_lab.feedback.policy import LOOP_KALMAN
from sunram_lab.feedback.needle import segment_needle
from sunram_lab.feedback.scanplane import scan_plane
from sunram_lab.robot.kinematics import forward
from sunram_lab.procedure import workspace_map
from sunram_lab.studies.closed_loop import run_procedure
from sunram_lab.studies.path_execution import plan_execution
from sunram_lab.world.realtime import Needle, render_frame
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import default_scene


def iteration_ms(n: int = 30) -> float:
    """Plane + segmentation + filter + joint calibration for one frame (rendering excluded)."""
    scene = default_scene()
    path, discrete = plan_execution(scene=scene)
    t = np.linalg.inv(nominal_pcs_from_rbf())
    q = discrete.q[-2]
    tip, d = forward(q)
    plane = scan_plane(q, t)
    frame = render_frame(scene, plane, t, Needle.straight(tip, d), np.random.default_rng(0))
    hint = (plane.pixel_from_rbf(tip, t)[0], plane.pixel_from_rbf(tip - 20 * d, t)[0])
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        plane = scan_plane(q, t)
        seg = segment_needle(frame.pixels, plane.pixel_spacing_mm, hint=hint)
        a, b = seg.to_rbf(plane, t)
        tracker = NeedleTracker(LOOP_KALMAN)
        up = tracker.step(a, b, mode="reorientation", x_planned=np.concatenate([tip, d]))
        joint_offset_from_estimate(q, up.x, up.P)
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


def procedure_s(n: int = 3) -> tuple[float, float]:
    """Median wall and CPU seconds of one closed-loop procedure (the CPU time is what one core
    spends whatever else runs on the machine)."""
    workspace_map()
    wall, cpu = [], []
    for seed in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        run_procedure(seed, "closed")
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def evaluated_procedure_cpu(world: str, seeds=range(4000, 4003)) -> dict:
    """CPU of the loop as evaluated (``AcrossWorldsSettings().procedure``) in ``world``, medians
    over ``seeds``: ``prep_s`` and ``loop_s`` per procedure, ``finder_ms`` per 256² frame, and
    ``own_ms_per_frame``: the loop's own compute per frame, i.e. ``run_loop``'s CPU less the
    twin's inside it (the scanner's rendering and the robot's physics, ``twin.devices``) over the
    frames the finder saw: one iteration's segmentation, lesion search, filters, plane and
    decision, issue 19's "≤ 10 ms including the lesion" (NaN for a loop that saw no frame)."""
    import dataclasses

    from sunram_lab.feedback import needle_finder
    from sunram_lab.studies import closed_loop
    from sunram_lab.studies.across_worlds import AcrossWorldsSettings
    from sunram_lab.twin import devices

    ps = dataclasses.replace(AcrossWorldsSettings().procedure, world=world)
    spent, twin, depth, loops = [], [0.0], [0], []

    def timed(fn):
        def inner(*a, **k):  # the twin's CPU, counted once however its calls nest
            depth[0] += 1
            c0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                depth[0] -= 1
                if depth[0] == 0:
                    twin[0] += time.process_time() - c0

        return inner

    class Timed(needle_finder.NeedleFinder):
        def find(self, frame, hint=None, dark_disc=None):
            frame.pixels  # rendered outside the finder's time  # noqa: B018
            c0 = time.process_time()
            out = super().find(frame, hint, dark_disc)
            spent.append(time.process_time() - c0)
            return out

    def run_loop(*a, **k):  # the loop alone: not the finder's calibration before it
        n0, twin[0], c0 = len(spent), 0.0, time.process_time()
        try:
            return loop_before(*a, **k)
        finally:
            frames = len(spent) - n0
            own = time.process_time() - c0 - twin[0]
            loops.append(own / frames if frames else float("nan"))

    patched = [
        (devices.SimulatedScanner, "_render"), (devices.SimulatedScanner, "acquire"),
        (devices.SimulatedRobot, "move_to"), (devices.SimulatedRobot, "needle_at"),
    ]  # fmt: skip
    saved = [(cls, name, getattr(cls, name)) for cls, name in patched]
    finder_before, loop_before = closed_loop.NeedleFinder, closed_loop.run_loop
    prep_s, loop_s = [], []
    try:
        for cls, name, fn in saved:
            setattr(cls, name, timed(fn))
        closed_loop.NeedleFinder, closed_loop.run_loop = Timed, run_loop
        for seed in seeds:
            c0 = time.process_time()
            prep = closed_loop._prepare(seed, ps)
            c1 = time.process_time()
            closed_loop._execute(prep, "closed")
            prep_s.append(c1 - c0)
            loop_s.append(time.process_time() - c1)
    finally:
        closed_loop.NeedleFinder, closed_loop.run_loop = finder_before, loop_before
        for cls, name, fn in saved:
            setattr(cls, name, fn)
    return {
        "prep_s": float(np.median(prep_s)),
        "loop_s": float(np.median(loop_s)),
        "finder_ms": 1000 * float(np.median(spent)),
        "own_ms_per_frame": 1000 * float(np.nanmedian(loops)),
    }


if __name__ == "__main__":
    import cv2

    # OpenCV's threads as the environment sets them (OPENCV_FOR_THREADS_NUM, read at import):
    # `sunram-lab reproduce` and pytest run with 1, a plain process with the machine's cores
    print(f"OpenCV threads: {cv2.getNumThreads()}")
    workspace_map()
    for world in ("thesis", "lab", "harsh"):
        m = evaluated_procedure_cpu(world)
        total = m["prep_s"] + m["loop_s"]
        print(
            f"{world}: {m['prep_s']:.2f} s preparation + {m['loop_s']:.2f} s closed loop = "
            f"{total:.2f} s CPU per procedure (issue 19's target 0.5 s, ratio {total / 0.5:.1f}); "
            f"finder {m['finder_ms']:.1f} ms per 256² frame; the loop's own compute "
            f"{m['own_ms_per_frame']:.1f} ms per frame, the twin's excluded (issue 19's 10 ms, "
            f"ratio {m['own_ms_per_frame'] / 10:.2f})"
        )
    it = iteration_ms()
    print(f"loop iteration compute: {it:.2f} ms (target 10 ms, ratio {it / 10:.2f})")
    wall, cpu = procedure_s()
    print(f"whole closed-loop procedure: {wall:.2f} s wall (target 2 s, ratio {wall / 2:.2f})")
    print(f"whole closed-loop procedure: {cpu:.2f} s CPU (target 2 s, ratio {cpu / 2:.2f})")
