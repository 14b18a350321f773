"""Time the simulated calibration scan and an oblique reslice (the toolkit's targets).

Run: python benchmarks/bench_imaging.py [--repeat N]
Budgets: a 1.5 mm calibration scan rendered well within the 3 s of one calibration;
a 256x256 oblique reslice within a 33 ms frame of 30 Hz imaging (per-frame feedback < 10 ms
for the whole frame is the later target).
"""

from __future__ import annotations

import argparse

import numpy as np
from timing import best_of

from sunram_lab.imaging.reslice import Plane, reslice
from sunram_lab.world.scans import ScanRecipe, render_calibration_scan


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    recipe = ScanRecipe(seed=1)
    volume, _ = render_calibration_scan(recipe)
    plane = Plane(
        volume.centre_pcs_mm,
        [1.0, 0.0, 0.0],
        [0.0, np.cos(0.3), np.sin(0.3)],
        fov_mm=(200, 200),
        matrix=(256, 256),
    )
    rows = [
        (
            f"render 1.5 mm calibration scan {volume.shape}",
            lambda: render_calibration_scan(recipe),
            3.0,
        ),
        ("oblique reslice 256x256", lambda: reslice(volume, plane), 0.033),
    ]
    print(f"{'what':<52} {'best (s)':>9} {'budget (s)':>11} {'budget/measured':>16}")
    for name, fn, budget in rows:
        t = best_of(fn, args.repeat)
        print(f"{name:<52} {t:>9.4f} {budget:>11.3f} {budget / t:>15.1f}x")


if __name__ == "__main__":
    main()
