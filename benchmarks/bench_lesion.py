"""Time one ``find_lesion`` on a 256² twin frame against the target of 5 ms, and a tracker step.

Run: python benchmarks/bench_lesion.py [--repeat N] [--calls C]
Prints the best of N runs of C calls, per call, with its target and the ratio target / measured:
the Ø10 mm target lesion (1.25) without and with the needle's void over it, the Ø14 mm one
(1.12, the largest window), a miss (the slice 10 mm from the lesion), and
``LesionTracker.track`` (predict + update + Saver history).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
from timing import best_of

from sunram_lab import frames
from sunram_lab.feedback import plane_through_needle
from sunram_lab.feedback.lesion import LesionTracker, find_lesion
from sunram_lab.world.realtime import Needle, RealtimeSettings, render_frame
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import default_scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--calls", type=int, default=50)
    args = parser.parse_args()
    pcs_from_rbf = nominal_pcs_from_rbf()
    rbf_from_pcs = frames.invert(pcs_from_rbf)
    scene = default_scene()
    rng = np.random.default_rng(0)
    d = np.array([0.05, 1.0, 0.15]) / np.linalg.norm([0.05, 1.0, 0.15])

    def case(i, needle=False, h_mm=0.0):
        c = scene.lesions.centres_rbf_mm[i]
        plane = plane_through_needle(
            frames.apply(pcs_from_rbf, c), frames.apply_direction(pcs_from_rbf, d)
        )
        plane = dataclasses.replace(plane, centre_pcs_mm=plane.centre_pcs_mm + h_mm * plane.normal)
        n = Needle.straight(c, d) if needle else None
        f = render_frame(scene, plane, rbf_from_pcs, n, rng, RealtimeSettings(snr=10.0))
        hint = (f.truth.tip_px, f.truth.entry_px) if needle else None
        expected = frames.apply(pcs_from_rbf, c) + 1.0
        r = float(scene.lesions.radii_mm[i])

        def run():
            for _ in range(args.calls):
                find_lesion(f.pixels, plane, expected, r, polarity="bright", needle_px=hint)

        return run, f, plane, expected, r

    run0, f0, plane0, e0, r0 = case(0)
    tracker = LesionTracker(scene.lesions.centres_rbf_mm[0])
    sighting = find_lesion(f0.pixels, plane0, e0, r0, polarity="bright")

    def track():
        for _ in range(args.calls):
            tracker.track(sighting, rbf_from_pcs, advance_mm=1.0)

    rows = [
        ("find_lesion, Ø10 mm lesion, SNR 10", run0, 5e-3),
        ("find_lesion, Ø10 mm, the needle's void over it", case(0, needle=True)[0], 5e-3),
        ("find_lesion, Ø14 mm lesion (largest window)", case(2)[0], 5e-3),
        ("find_lesion, a miss (slice 10 mm off)", case(0, h_mm=10.0)[0], 5e-3),
        ("LesionTracker.track (predict + update)", track, None),
    ]
    print(f"{'what':<48} {'best/call (ms)':>15} {'target (ms)':>12} {'target/measured':>16}")
    for name, fn, target in rows:
        t = best_of(fn, args.repeat) / args.calls
        tgt = f"{target * 1e3:.3f}" if target else "—"
        ratio = f"{target / t:.1f}x" if target else "—"
        print(f"{name:<48} {t * 1e3:>15.4f} {tgt:>12} {ratio:>16}")


if __name__ == "__main__":
    main()
