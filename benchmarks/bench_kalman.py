"""Time one needle-filter step (eq. 25-31) against the target of 0.1 ms, and the Table VI replay.

Run: python benchmarks/bench_kalman.py [--repeat N] [--steps S]
Prints the best of N runs of S steps, per step, with its target and the ratio target / measured;
the thesis's filter (gating off), the gated filter, the unchecked hot-loop path, the tracker,
and filterpy's own predict + update for comparison.
"""

from __future__ import annotations

import argparse

import numpy as np
from filterpy.kalman import predict, update
from timing import best_of

from sunram_lab.feedback.kalman import (
    GatingSettings,
    KalmanSettings,
    NeedleTracker,
    insertion_transition,
    kalman_step,
)
from sunram_lab.studies.kalman_replay import replay_set, twin_measurements


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    n = args.steps
    x = np.array([30.0, 90.0, 25.0, -0.2, 0.93, -0.3])
    P = KalmanSettings().process_covariance
    z = x + 0.5
    plain, gated = KalmanSettings(), KalmanSettings(gating=GatingSettings(enabled=True))
    F, Q, R = insertion_transition(10.0), plain.process_covariance, plain.measurement_covariance

    def steps(settings, check=True, mode="insertion"):
        def run():
            for _ in range(n):
                kalman_step(x, P, z, mode=mode, x_planned=x, settings=settings, check=check)

        return run

    def tracker_steps():
        t = NeedleTracker()
        t.step(x[:3], x[:3] - 10 * x[3:], mode="reorientation", x_planned=x)
        for _ in range(n):
            t.step(x[:3], x[:3] - 10 * x[3:], mode="insertion")

    def filterpy_only():
        for _ in range(n):
            xp, Pp = predict(x, P, F=F, Q=Q)
            update(xp, Pp, z, R, H=np.eye(6))

    mset = twin_measurements(0)
    rows = [
        ("kalman_step, insertion, thesis (no gating)", steps(plain), 1e-4, n),
        ("kalman_step, reorientation, thesis", steps(plain, mode="reorientation"), 1e-4, n),
        ("kalman_step, insertion, gated", steps(gated), 1e-4, n),
        ("kalman_step, insertion, check=False", steps(plain, check=False), 1e-4, n),
        ("NeedleTracker.step (eq. 24 + Saver history)", tracker_steps, None, n),
        ("filterpy predict + update alone", filterpy_only, None, n),
        ("Table VI replay, both strategies", lambda: replay_set(mset), None, 1),
    ]
    print(f"{'what':<46} {'best/step (ms)':>15} {'target (ms)':>12} {'target/measured':>16}")
    for name, fn, target, per in rows:
        t = best_of(fn, args.repeat) / per
        tgt = f"{target * 1e3:.3f}" if target else "—"
        ratio = f"{target / t:.1f}x" if target else "—"
        print(f"{name:<46} {t * 1e3:>15.4f} {tgt:>12} {ratio:>16}")


if __name__ == "__main__":
    main()
