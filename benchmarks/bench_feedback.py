"""Time the per-frame feedback compute and the twin's real-time frames (issue 9's targets).

Run: python benchmarks/bench_feedback.py [--repeat N]
Budgets: per frame, scan plane + needle segmentation + mapping the tip and base to RBF under
10 ms for a 256 x 256 frame (so 30 Hz imaging never waits on us), printed with its ratio to
reslicing a 3D volume alone at the same plane; the twin's frame rendering well under 10 ms.
"""

from __future__ import annotations

import argparse

import numpy as np
from timing import best_of

from sunram_lab import frames
from sunram_lab.feedback import scan_plane, segment_needle
from sunram_lab.imaging.reslice import reslice
from sunram_lab.robot import SUNRAM7, forward
from sunram_lab.world.realtime import Needle, render_frame
from sunram_lab.world.scans import ScanRecipe, nominal_pcs_from_rbf, render_calibration_scan
from sunram_lab.world.scene import default_scene

BUDGET_S = 0.010


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=50)
    args = parser.parse_args()
    rbf_from_pcs = frames.invert(nominal_pcs_from_rbf())
    q = SUNRAM7.q_from_steps([70, 7, 20, 52, -59])  # III-5's target pose
    tip, d = forward(q)
    scene = default_scene()
    rng = np.random.default_rng(0)
    plane = scan_plane(q, rbf_from_pcs)
    frame = render_frame(scene, plane, rbf_from_pcs, Needle.straight(tip, d), rng)

    def per_frame():
        p = scan_plane(q, rbf_from_pcs)
        seg = segment_needle(frame.pixels, p.pixel_spacing_mm)
        return seg.to_rbf(p, rbf_from_pcs)

    volume, _ = render_calibration_scan(ScanRecipe(seed=1))
    vol_plane = plane.as_reslice_plane()
    t_feedback = best_of(per_frame, args.repeat)
    t_reslice = best_of(lambda: reslice(volume, vol_plane), args.repeat)
    t_render = best_of(
        lambda: render_frame(
            scene, plane, rbf_from_pcs, Needle.straight(tip, d), rng, with_truth=False
        ),
        args.repeat,
    )
    t_truth = best_of(
        lambda: render_frame(scene, plane, rbf_from_pcs, Needle.straight(tip, d), rng),
        args.repeat,
    )
    print(f"{'what':52s} {'ms':>8s} {'budget ms':>10s} {'ratio':>7s}")
    rows = [
        ("scan plane + segmentation + to RBF (256x256)", t_feedback, BUDGET_S),
        ("reslice of a 3D volume alone (256x256)", t_reslice, None),
        ("twin frame rendering (256x256)", t_render, BUDGET_S),
        ("twin frame rendering with its truth", t_truth, None),
    ]
    for name, t, budget in rows:
        ratio = f"{t / budget:7.2f}" if budget else "       "
        b = f"{budget * 1e3:10.1f}" if budget else " " * 10
        print(f"{name:52s} {t * 1e3:8.2f} {b} {ratio}")
    print(f"feedback compute / reslicing alone: {t_feedback / t_reslice:.2f}")


if __name__ == "__main__":
    main()
