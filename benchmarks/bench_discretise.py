"""Discretisation benchmark: ours (exact, certified) against the thesis's grid and joint-effect
searches (II-E, Table V), in one run, as ratios of time and of tip error.

Run: ``python benchmarks/bench_discretise.py [--extra N] [--seed S]``. Targets: Table V's five
published trials (directions reconstructed from their printed angles) plus N seeded ones.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sunram_lab import thesis
from sunram_lab.robot import discretise as dz
from sunram_lab.studies import discretisation as study


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--extra", type=int, default=5, help="seeded targets beside Table V's")
    parser.add_argument("--seed", type=int, default=2024)
    args = parser.parse_args(argv)

    trials = study.table_v_trials(thesis.load("table_v"))
    extra_tips, extra_dirs = study.random_targets(args.extra, np.random.default_rng(args.seed))
    tips = np.vstack([np.stack(trials["tip"]), extra_tips])
    dirs = np.vstack([np.stack(trials["direction"]), extra_dirs])
    starts = list(trials["steps_rounded"]) + [None] * args.extra

    t0 = time.perf_counter()
    table, _ = study.compare_methods(tips, dirs, starts)
    total = time.perf_counter() - t0
    by = table.set_index(["trial", "method"])

    def col(method, name):
        return by.xs(method, level="method")[name].to_numpy()

    print(
        f"{len(tips)} targets ({len(trials)} from Table V + {args.extra} seeded), run {total:.1f} s"
    )
    print(f"{'method':24s} {'error mm':>18s} {'angle deg':>10s} {'time s':>18s}")
    for m in table["method"].unique():
        e, a, s = col(m, "tip_error_mm"), col(m, "angle_deg"), col(m, "seconds")
        print(
            f"{m:24s} {e.mean():8.4f} ± {e.std(ddof=1):6.4f} {a.mean():10.3f} "
            f"{s.mean():8.4f} ± {s.std(ddof=1):6.4f}"
        )
    print(
        f"thesis (Table V): grid {thesis.value('discretise_grid_error_mean_mm')} mm in "
        f"{thesis.value('discretise_grid_time_mean_s')} s; joint effect "
        f"{thesis.value('discretise_joint_error_mean_mm')} mm in "
        f"{thesis.value('discretise_joint_time_mean_s')} s"
    )

    for tol in (1.0, 2.0, 3.0):
        secs = [dz.optimal_steps(t, d, tol).seconds for t, d in zip(tips, dirs, strict=True)]
        print(
            f"ours within {tol:.0f}°: {np.mean(secs) * 1e3:6.1f} ms mean, "
            f"{np.max(secs) * 1e3:6.1f} ms max per target (target < 200 ms)"
        )

    print("\nratios, mean over targets")
    for m, r in study.ratios(table).iterrows():
        print(
            f"  vs {m:13s} time theirs/ours: {r['time theirs/ours (2°)']:6.1f}x (2°), "
            f"{r['time theirs/ours (their angle)']:6.1f}x (their angle); error ours/theirs: "
            f"{r['error ours(2°)/theirs']:5.3f} (2°), {r['error ours(their angle)/theirs']:5.3f} "
            "(their angle)"
        )
    thesis_ratio = thesis.value("discretise_grid_time_mean_s") / np.mean(col("optimal", "seconds"))
    print(
        f"  thesis grid time / ours: {thesis_ratio:,.0f}x; thesis joint-effect time / ours: "
        f"{thesis.value('discretise_joint_time_mean_s') / np.mean(col('optimal', 'seconds')):,.0f}x"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
