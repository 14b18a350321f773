"""Closed-loop timing: one loop iteration's compute (target < 10 ms) and one whole simulated
procedure (target < 2 s on one core). Prints the ratios to the targets."""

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


if __name__ == "__main__":
    it = iteration_ms()
    print(f"loop iteration compute: {it:.2f} ms (target 10 ms, ratio {it / 10:.2f})")
    wall, cpu = procedure_s()
    print(f"whole closed-loop procedure: {wall:.2f} s wall (target 2 s, ratio {wall / 2:.2f})")
    print(f"whole closed-loop procedure: {cpu:.2f} s CPU (target 2 s, ratio {cpu / 2:.2f})")
