"""Calibration benchmark: time per scan and localisation error (Table III/IV recipes, stress set).

Run: ``/work/venv/bin/python benchmarks/bench_calibration.py [--quick]``.

Prints (1) detection + registration time of one 1.5 mm scan of Table IV's field of view
against the 3 s budget, (2) the localisation error (mean, max) over the 15 Table IV trials
against the issue's 0.1 mm target and the thesis's 3.03 mm (Table III), (3) per stress case:
calibrated or not, mean/max error, FRE and the true TRE at the lesions.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from sunram_lab import calibration, thesis
from sunram_lab.world.datasets import load_recipes
from sunram_lab.world.scans import render_calibration_scan

BUDGET_S = 3.0
CLEAN_TARGET_MM = 0.1


def errors_of(volume, truth):
    cal = calibration.calibrate(volume)
    err = np.linalg.norm(cal.markers_dcs_mm - truth.markers_dcs_mm, axis=1)
    tre = cal.registration.target_errors_mm(truth.lesions_pcs_mm, truth.lesions_rbf_mm)
    return cal, err, tre


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="5 trials, 6 stress cases")
    args = parser.parse_args(argv)
    print(f"cores: {os.cpu_count()}")

    trials = load_recipes("table_iv_trials")
    vol, truth = render_calibration_scan(trials[0])
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        calibration.calibrate(vol)
        times.append(time.perf_counter() - t0)
    best = min(times)
    print(
        f"time per scan ({vol.shape} voxels, {vol.spacing_mm[0]:.1f} mm): best {best:.2f} s, "
        f"median {np.median(times):.2f} s; budget {BUDGET_S} s -> ratio {best / BUDGET_S:.2f}"
    )

    errs = []
    for recipe in trials[: 5 if args.quick else None]:
        v, t = render_calibration_scan(recipe)
        _, err, _ = errors_of(v, t)
        errs.append(err)
    errs = np.array(errs)
    thesis_mm = thesis.value("calib_localisation_error_mean")
    print(
        f"Table IV trials ({len(errs)}): localisation error {np.nanmean(errs):.3f} ± "
        f"{np.nanstd(errs):.3f} mm, max {np.nanmax(errs):.3f} mm; target {CLEAN_TARGET_MM} mm "
        f"(ratio {np.nanmean(errs) / CLEAN_TARGET_MM:.2f}); thesis {thesis_mm} mm (ratio "
        f"{np.nanmean(errs) / thesis_mm:.3f})"
    )

    stress = load_recipes("stress")
    if args.quick:
        stress = stress[:6]
    ok = 0
    print(
        f"{'stress case':24s} {'found':>5s} {'mean mm':>8s} {'max mm':>7s} {'FRE mm':>7s} "
        f"{'TRE mm':>7s}"
    )
    for recipe in stress:
        v, t = render_calibration_scan(recipe)
        try:
            cal, err, tre = errors_of(v, t)
        except Exception as exc:  # report, do not hide: a failure is a benchmark result
            print(f"{recipe.name:24s} FAILED: {exc}")
            continue
        ok += 1
        print(
            f"{recipe.name:24s} {int(cal.found.sum()):5d} {np.nanmean(err):8.3f} "
            f"{np.nanmax(err):7.3f} {cal.fre_mm:7.3f} {tre.max():7.3f}"
        )
    print(f"stress set: {ok}/{len(stress)} calibrated with no hand tuning")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
