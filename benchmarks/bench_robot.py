"""Time FK, IK and both workspace maps against the design targets (the toolkit's targets, README).

Run: python benchmarks/bench_robot.py [--repeat N]
Prints the best of N runs of each, with its target and the ratio target / measured.
"""

from __future__ import annotations

import argparse

import numpy as np
from timing import best_of

from sunram_lab.robot import SUNRAM7, forward, inverse_batch
from sunram_lab.robot.workspace import WorkspaceSettings, ik_quality_map, monte_carlo_map


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    q = rng.uniform(SUNRAM7.lower, SUNRAM7.upper, (100_000, 5))
    grid, _ = monte_carlo_map(np.random.default_rng(1))
    settings = WorkspaceSettings()
    tips = np.repeat(grid.centres_mm, 100, axis=0)[:510_000]
    dirs = rng.normal(size=(len(tips), 3)) * [0.3, 1.0, 0.3] + [0, 2.0, 0]
    rows = [
        ("FK, 100,000 configurations", lambda: forward(q), 0.050),
        (f"IK, {len(tips):,} (tip, direction) pairs", lambda: inverse_batch(tips, dirs), None),
        (
            "Monte Carlo map, 100,000 samples",
            lambda: monte_carlo_map(np.random.default_rng(1)),
            None,
        ),
        (
            f"IK map, {len(grid):,} voxels x 100 directions",
            lambda: ik_quality_map(grid, settings),
            5.0,
        ),
    ]
    print(f"{'what':<46} {'best (s)':>10} {'target (s)':>11} {'target/measured':>16}")
    for name, fn, target in rows:
        t = best_of(fn, args.repeat)
        tgt = f"{target:.3f}" if target else "—"
        ratio = f"{target / t:.1f}x" if target else "—"
        print(f"{name:<46} {t:>10.4f} {tgt:>11} {ratio:>16}")


if __name__ == "__main__":
    main()
