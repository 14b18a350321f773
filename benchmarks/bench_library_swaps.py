"""Each library swap of the house issue against the hand-written code it replaced (or would).

Run: python benchmarks/bench_library_swaps.py [--repeat N]
Prints, per swap, the best time of the old path and of the library's, and old / new (> 1: the
library is faster). The old paths are kept here, verbatim, as the baselines:

- template matching: rfftn product by hand vs ``scipy.signal.fftconvolve`` (fftconvolve was kept
  at first; reverted to the rfftn product, which is what ``match_template`` runs again, because
  importing scipy.signal costs ~1 s, most of one ``sunram-lab calibrate``: the row now compares
  the two equal paths);
- robust sphere fit: Cauchy-weighted Gauss-Newton vs ``scipy.optimize.least_squares`` (kept);
- voxel lookup: a dict of voxel tuples vs ``ravel_multi_index`` + ``searchsorted`` (kept);
- breast surface: our surface nets vs ``skimage.measure.marching_cubes``, and point-in-mesh by
  our winding numbers vs trimesh's ``contains`` (ray tests through ``rtree``): measured when
  scikit-image / rtree are installed (they are not dependencies); the winner is reported.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import scipy.fft

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import best_of  # noqa: E402

from sunram_lab.calibration import markers as mk  # noqa: E402
from sunram_lab.directions import fibonacci_directions  # noqa: E402
from sunram_lab.planning import mesh as pm  # noqa: E402
from sunram_lab.robot.workspace import monte_carlo_map  # noqa: E402
from sunram_lab.world.datasets import load_recipes  # noqa: E402
from sunram_lab.world.scans import render_calibration_scan  # noqa: E402


def rfftn_correlation(image, template):
    tpl = np.asarray(template, dtype=np.float32)[::-1, ::-1, ::-1]
    h = [(m - 1) // 2 for m in tpl.shape]
    img = np.pad(np.asarray(image, dtype=np.float32), [(a, a) for a in h], mode="edge")
    full = [n + m - 1 for n, m in zip(img.shape, tpl.shape, strict=True)]
    fast = [scipy.fft.next_fast_len(n, real=True) for n in full]
    out = scipy.fft.irfftn(scipy.fft.rfftn(img, fast) * scipy.fft.rfftn(tpl, fast), fast)
    o = [2 * a for a in h]
    k, i, j = image.shape
    return out[o[0] : o[0] + k, o[1] : o[1] + i, o[2] : o[2] + j]


def gauss_newton_sphere(points, centre0, radius0, f_scale_mm, iterations=12):
    c, r = np.asarray(centre0, float).copy(), float(radius0)
    for _ in range(iterations):
        d = points - c
        dist = np.linalg.norm(d, axis=1)
        e = dist - r
        w = 1.0 / (1.0 + (e / f_scale_mm) ** 2)
        jac = np.concatenate([-d / np.maximum(dist, 1e-9)[:, None], -np.ones((len(e), 1))], 1)
        jw = jac * w[:, None]
        step = np.linalg.lstsq(jw.T @ jac, -jw.T @ e, rcond=None)[0]
        c = c + step[:3]
        r = float(np.clip(r + step[3], radius0 - 1.5, radius0 + 1.5))
        if np.linalg.norm(step) < 1e-5:
            break
    return c, r


def dict_contains(grid, points):
    table = {tuple(ix): n for n, ix in enumerate(grid.indices.tolist())}
    return np.array([tuple(ix) in table for ix in grid.index_of(points).tolist()])


def row(name, old_s, new_s, kept):
    print(
        f"{name:44s} old {old_s * 1e3:9.2f} ms   new {new_s * 1e3:9.2f} ms   "
        f"old/new {old_s / new_s:6.2f}   kept: {kept}"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)

    volume, truth = render_calibration_scan(load_recipes("table_iv_trials")[0])
    image = mk.smooth(volume.voxels, volume.spacing_mm, 1.0)
    template = mk.sphere_template(volume.spacing_mm)
    old = best_of(lambda: rfftn_correlation(image, template), args.repeat)
    new = best_of(lambda: mk.match_template(image, template), args.repeat)
    row(f"template matching {image.shape}", old, new, "rfftn product (scipy.signal not imported)")

    pts = 5.0 * fibonacci_directions(200) + rng.normal(0, 0.15, (200, 3))
    pts[:20] += rng.normal(0, 2.0, (20, 3))
    start = rng.normal(0, 0.7, 3)
    old = best_of(lambda: gauss_newton_sphere(pts, start, 5.0, 0.375), args.repeat * 20)
    new = best_of(lambda: mk.fit_sphere(pts, start, 5.0, 0.375), args.repeat * 20)
    row("robust sphere fit, 200 edge points", old, new, "least_squares (bounds, one call)")

    grid, _ = monte_carlo_map(np.random.default_rng(1))
    query = rng.uniform(-150, 250, (100_000, 3))
    old = best_of(lambda: dict_contains(grid, query), args.repeat)
    new = best_of(lambda: grid.contains(query), args.repeat)
    row("voxel lookup, 100,000 points", old, new, "ravel_multi_index + searchsorted")

    try:
        from skimage import measure
    except ImportError:
        print("breast surface: scikit-image not installed; surface nets kept (not measured)")
        return 0
    field = mk.smooth(volume.voxels, volume.spacing_mm, 1.0)
    level = float(mk.otsu_threshold(field))
    old = best_of(lambda: pm.surface_nets(field, level, volume.spacing_mm), args.repeat)
    new = best_of(
        lambda: measure.marching_cubes(field, level, spacing=tuple(volume.spacing_mm)),
        args.repeat,
    )
    sn = pm.surface_nets(field, level, volume.spacing_mm)
    verts, faces, _, _ = measure.marching_cubes(field, level, spacing=tuple(volume.spacing_mm))
    import trimesh

    mc = trimesh.Trimesh(verts, faces, process=True)
    # marching cubes is faster, but the surface is built once per scan (tens of ms) and
    # scikit-image would be a new dependency for it: surface nets kept (see pyproject.toml)
    kept = "surface nets" if sn.is_watertight else "marching cubes"
    row(
        f"breast surface ({len(sn.faces)} vs {len(mc.faces)} faces)",
        old,
        new,
        f"{kept} (watertight: surface nets {sn.is_watertight}, marching cubes {mc.is_watertight})",
    )

    mesh = pm.breast_mesh_from_scan(volume, truth.rbf_from_dcs, truth.markers_dcs_mm)
    lo, hi = mesh.bounds
    inside_query = rng.uniform(lo, hi, (2000, 3))
    old = best_of(lambda: pm.contains(mesh, inside_query), args.repeat)
    try:
        import rtree  # noqa: F401

        new = best_of(lambda: mesh.contains(inside_query), args.repeat)
        agree = float(np.mean(pm.contains(mesh, inside_query) == mesh.contains(inside_query)))
        # the planner tests one target at a time; a bulk query is the only place rtree helps
        one = best_of(lambda: pm.contains(mesh, inside_query[:1]), args.repeat)
        print(f"{'point in mesh, 1 point (the planner)':44s} ours {one * 1e3:9.2f} ms")
        kept = "winding numbers (one target at a time; no new dependency)"
        row(f"point in mesh, 2,000 points (agree {agree:.3f})", old, new, kept)
    except ImportError:
        print("point in mesh: rtree not installed; winding numbers kept (not measured)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
