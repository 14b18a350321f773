"""Calibration benchmark: time per scan and localisation error (Table III/IV recipes, stress set).

Run: ``.venv/bin/python benchmarks/bench_calibration.py [--quick] [--before]``.

Prints (1) ``calibrate`` time per scan (CPU and wall, best of ``--repeat``) on varied cases
(a clean Table IV trial, uneven markers, oblique, a hidden marker, dim markers, everything at
once) against the 2 s budget; with ``--before`` also with the model fit as it was before it
was sped up (numerical Jacobian, no bound on the evaluations) and the ratio old/new;
(2) the localisation error (mean, max) over the 15 Table IV trials against the issue's
0.1 mm target and the thesis's 3.03 mm (Table III); (3) the same over the ``uneven`` set (the
issue's target: every marker within 0.3 mm, mean under 0.1 mm); (4) per stress case:
calibrated or not, mean/max error, FRE and the true TRE at the lesions.

Measured on the loaded 2-core machine, CPU s per ``calibrate`` (mean / worst per set, before
-> after the analytic Jacobian, the evaluation bound and the refit cache): Table IV trials
2.02 / 2.61 -> 0.63 / 0.86, stress 2.93 / 7.78 -> 0.64 / 1.14, uneven 2.25 / 6.99 -> 0.65 /
0.94; localisation error unchanged (uneven 0.095 / 0.225 mm, Table IV 0.026 / 0.077 mm).

Then the model and edge fits by ``markers._fit_robust`` instead of ``least_squares``' trf
(2026-12-17, quiet machine, best of 2, CPU s): trial_01 0.61 -> 0.51, uneven_04 0.70 -> 0.52,
oblique 1.09 -> 0.46, marker_hidden 0.91 -> 0.66, dim_markers 0.88 -> 0.65, snr8_bubble 1.06
-> 0.41, everything 0.80 -> 0.62; localisation error the same to the third decimal (Table IV
0.026 / 0.072 mm, uneven 0.094 / 0.225 mm, stress 22/22, every case within 0.02 mm of before).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time

import numpy as np
import scipy.optimize

from sunram_lab import calibration, thesis
from sunram_lab.calibration import markers
from sunram_lab.world.datasets import load_recipes
from sunram_lab.world.scans import render_calibration_scan

BUDGET_S = 2.0
CLEAN_TARGET_MM = 0.1
UNEVEN_TARGET_MM = (0.1, 0.3)  # mean, worst
TIMED = {
    "table_iv_trials": ("trial_01",),
    "uneven": ("uneven_04",),
    "stress": ("oblique", "marker_hidden", "dim_markers", "snr8_bubble", "everything"),
}


def errors_of(volume, truth):
    cal = calibration.calibrate(volume)
    err = np.linalg.norm(cal.markers_dcs_mm - truth.markers_dcs_mm, axis=1)
    tre = cal.registration.target_errors_mm(truth.lesions_pcs_mm, truth.lesions_rbf_mm)
    return cal, err, tre


def _fit_marker_model_before(voxels, spacing_mm, centre_dcs_mm, radius_mm=5.0, shell_mm=2.5,
                             max_nfev=None):  # fmt: skip
    """The model fit as it was (numerical Jacobian, default tolerances, no evaluation bound)."""
    spacing = np.asarray(spacing_mm, dtype=float)
    c0 = np.asarray(centre_dcs_mm, dtype=float)
    big_r = float(radius_mm)
    reach = big_r + shell_mm + 2.0
    shape = np.asarray(voxels.shape)
    lo = np.clip(np.floor((c0 - reach) / spacing).astype(int), 0, shape)
    hi = np.clip(np.ceil((c0 + reach) / spacing).astype(int) + 1, 0, shape)
    box = np.asarray(voxels[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], dtype=float)
    x = (np.indices(box.shape).reshape(3, -1).T + lo) * spacing
    y = box.ravel()
    d0 = np.linalg.norm(x - c0, axis=1) - big_r
    sel = np.abs(d0) <= shell_mm
    outer, inner = sel & (d0 > 1.5), sel & (d0 < -1.0)
    if outer.sum() < 20 or inner.sum() < 20:
        return None
    xs, ys = x[sel], y[sel]
    b0 = float(np.median(y[outer]))
    a0 = float(np.percentile(y[inner], 75)) - b0
    if not a0 > 0:
        return None
    sigma0 = float(np.sqrt(np.mean(spacing**2) / 12.0))
    scale = 0.1 * a0
    cdf = markers._cdf

    def filled(q):
        v = xs - q[:3]
        dist = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
        s = abs(q[8])
        return q[3], q[4] + (v / big_r) @ q[5:8], cdf((big_r - dist) / s), v, s

    def plain(q):
        b, a, sph, _, _ = filled(q)
        return b + a * sph - ys

    def surface(q):
        b, a, sph, v, s = filled(q)
        n = q[9:12] / np.linalg.norm(q[9:12])
        return b + a * sph * (1 - (1 - q[13]) * cdf((v @ n - q[12]) / s)) - ys

    def bubble(q):
        b, a, sph, _, s = filled(q)
        rho = np.linalg.norm(xs - q[9:12], axis=1) - q[12]
        return b + a * sph * (1 - (1 - q[13]) * cdf(-rho / s)) - ys

    def solve(fun, q0, lo_b=None, hi_b=None):
        bounds = (-np.inf, np.inf) if lo_b is None else (lo_b, hi_b)
        return scipy.optimize.least_squares(
            fun, q0, loss="soft_l1", f_scale=scale, x_scale="jac", bounds=bounds
        )

    first = solve(plain, np.r_[c0, b0, a0, 0.0, 0.0, 0.0, sigma0])
    p = first.x
    best_cost, best = first.cost, p[:3]
    g = p[5:8]
    n0 = -g / max(float(np.linalg.norm(g)), 1e-9)
    free = np.full(12, np.inf)
    start = np.r_[p[:4], a0, 0.0, 0.0, 0.0, p[8]]
    fits = [
        (surface, np.r_[start, n0, h, 0.2], np.r_[-free, -big_r, -0.5], np.r_[free, big_r, 1.0])
        for h in (0.0, 2.0)
    ]
    fits.append(
        (bubble, np.r_[start, p[:3] + n0 * (big_r - 2.5), 2.5, 0.1],
         np.r_[-free, 1.0, -0.5], np.r_[free, 4.0, 1.0])
    )  # fmt: skip
    for fun, q0, lo_b, hi_b in fits:
        fit = solve(fun, q0, lo_b, hi_b)
        if fit.cost < best_cost:
            best_cost, best = fit.cost, fit.x[:3]
    return np.asarray(best, dtype=float)


@contextlib.contextmanager
def model_fit_before():
    """``calibrate`` with the model fit as it was before it was sped up."""
    now = markers.fit_marker_model
    markers.fit_marker_model = _fit_marker_model_before
    try:
        yield
    finally:
        markers.fit_marker_model = now


def time_per_scan(volume, repeat: int) -> tuple[float, float]:
    """(CPU s, wall s) of one ``calibrate``, each the best of ``repeat`` (the least disturbed)."""
    cpu, wall = [], []
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        calibration.calibrate(volume)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return min(cpu), min(wall)


def timed_scans(quick: bool):
    for set_name, names in TIMED.items():
        recipes = {r.name: r for r in load_recipes(set_name)}
        for name in names[:2] if quick else names:
            yield name, render_calibration_scan(recipes[name])[0]


def error_line(label, errs, target_mm):
    errs = np.array(errs)
    return (
        f"{label}: localisation error {np.nanmean(errs):.3f} ± {np.nanstd(errs):.3f} mm, max "
        f"{np.nanmax(errs):.3f} mm; target {target_mm} mm (ratio "
        f"{np.nanmean(errs) / target_mm:.2f})"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer timed scans and trials")
    parser.add_argument("--before", action="store_true", help="also time the old model fit")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many (default 3)")
    args = parser.parse_args(argv)
    print(f"cores: {os.cpu_count()}; budget {BUDGET_S} s per scan")

    head = f"{'scan':16s} {'voxels':>15s} {'CPU s':>6s} {'wall s':>6s} {'CPU/budget':>10s}"
    print(head + ("  before CPU s  ratio old/new" if args.before else ""))
    for name, vol in timed_scans(args.quick):
        cpu, wall = time_per_scan(vol, args.repeat)
        line = f"{name:16s} {str(vol.shape):>15s} {cpu:6.2f} {wall:6.2f} {cpu / BUDGET_S:10.2f}"
        if args.before:
            with model_fit_before():
                old, _ = time_per_scan(vol, args.repeat)
            line += f"  {old:12.2f}  {old / cpu:13.1f}"
        print(line)

    trials = load_recipes("table_iv_trials")
    errs = [errors_of(*render_calibration_scan(r))[1] for r in trials[: 5 if args.quick else None]]
    thesis_mm = thesis.value("calib_localisation_error_mean")
    print(
        error_line(f"Table IV trials ({len(errs)})", errs, CLEAN_TARGET_MM)
        + f"; thesis {thesis_mm} mm (ratio {np.nanmean(errs) / thesis_mm:.3f})"
    )

    uneven = load_recipes("uneven")
    errs = [errors_of(*render_calibration_scan(r))[1] for r in uneven[: 4 if args.quick else None]]
    print(
        error_line(f"uneven ({len(errs)})", errs, UNEVEN_TARGET_MM[0])
        + f"; worst target {UNEVEN_TARGET_MM[1]} mm"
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
