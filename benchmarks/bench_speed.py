"""The slow paths of issue 17 and 19, timed here and in another revision, interleaved.

Each stage runs in a fresh process for this tree and for ``--base`` (a git revision, unpacked
with ``git archive`` into a temporary folder), alternately, ``--repeat`` times; the best CPU
second of each is kept (what one core spends, whatever else runs on the machine), and the
ratio base / here printed. Nothing is asserted: the tests pin the numbers, not the times.

    python benchmarks/bench_speed.py --base 46050ef            # every stage
    python benchmarks/bench_speed.py --base 46050ef frame mesh  # some

Stages: ``scan`` (a procedure's calibration scan), ``calibrate`` (its calibration),
``mesh`` (its breast surface), ``frame`` (the real-time frames of one closed procedure),
``procedure`` (one closed procedure, seed 1), ``cli`` (``sunram-lab calibrate`` on a DICOM
folder of trial_01, wall seconds of the whole command).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# each stage: set-up (not timed) and the timed statement, run in the tree on sys.path
STAGES = {
    "scan": (
        "from sunram_lab.world.scans import ScanRecipe, render_calibration_scan\n"
        "r = ScanRecipe(name='b', seed=1001, voxel_mm=(1.5, 1.5, 1.5))\n",
        "render_calibration_scan(r)",
    ),
    "calibrate": (
        "from sunram_lab.world.scans import ScanRecipe, render_calibration_scan\n"
        "from sunram_lab.calibration import calibrate\n"
        "v, _ = render_calibration_scan(ScanRecipe(name='b', seed=1001, voxel_mm=(1.5,) * 3))\n",
        "calibrate(v, workers=1)",
    ),
    "mesh": (
        "from sunram_lab.world.scans import ScanRecipe, render_calibration_scan\n"
        "from sunram_lab.planning.mesh import breast_mesh_from_scan\n"
        "v, t = render_calibration_scan(ScanRecipe(name='b', seed=1001, voxel_mm=(1.5,) * 3))\n",
        "breast_mesh_from_scan(v, t.rbf_from_dcs, t.markers_dcs_mm)",
    ),
    "frame": (
        "import numpy as np\n"
        "import sunram_lab.world.realtime as rt, sunram_lab.twin.devices as dev\n"
        "calls = []\n"
        "def keep(*a, **k):\n"
        "    calls.append((a, k)); return rt.render_frame(*a, **k)\n"
        "dev.render_frame = keep\n"
        "from sunram_lab.studies.closed_loop import run_procedure\n"
        "run_procedure(1, 'closed')\n"
        "dev.render_frame = rt.render_frame\n"
        "def frames():\n"
        "    for a, k in calls:\n"
        "        rt.render_frame(*a[:4], np.random.default_rng(0), *a[5:], **k)\n",
        "frames()",
    ),
    "procedure": (
        "from sunram_lab.studies.closed_loop import run_procedure\n"
        "from sunram_lab.procedure.preop import workspace_map\n"
        "workspace_map()\n",
        "run_procedure(1, 'closed')",
    ),
}

RUNNER = """
import sys, time
{setup}
best = float('inf')
for _ in range({inner}):
    t0 = time.process_time()
    {stmt}
    best = min(best, time.process_time() - t0)
print(best)
"""

CLI = """
import sys
from sunram_lab.cli import main
sys.exit(main(sys.argv[1:]))
"""


def unpack(rev: str, into: Path) -> Path:
    """The tree of ``rev`` in ``into`` (``git archive``)."""
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", rev, "sunram_lab"], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def run_stage(tree: Path, name: str, inner: int) -> float:
    setup, stmt = STAGES[name]
    code = RUNNER.format(setup=setup, stmt=stmt, inner=inner)
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True)
    return float(out.stdout.decode().split()[-1])


def run_cli(tree: Path, folder: Path) -> float:
    import time

    env = {**os.environ, "PYTHONPATH": str(tree)}
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-c", CLI, "calibrate", str(folder), "--json"],
        env=env,
        check=True,
        capture_output=True,
    )
    return time.perf_counter() - t0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stages", nargs="*", default=[*STAGES, "cli"])
    parser.add_argument("--base", default="main", help="the revision to compare with")
    parser.add_argument("--repeat", type=int, default=3, help="processes per tree and stage")
    parser.add_argument("--inner", type=int, default=2, help="timed calls per process")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        base = unpack(args.base, Path(tmp))
        here = ROOT
        folder = None
        if "cli" in args.stages:
            sys.path.insert(0, str(here))
            from sunram_lab.world.datasets import load_recipes, write_scan

            write_scan(load_recipes("table_iv_trials")[0], Path(tmp) / "scan")
            folder = Path(tmp) / "scan" / "dicom"
        print(f"{'stage':10s} {args.base:>10s} {'here':>10s}  ratio  (best CPU s; cli: wall s)")
        for name in args.stages:
            times = {"base": [], "here": []}
            for _ in range(args.repeat):
                for label, tree in (("base", base), ("here", here)):
                    if name == "cli":
                        times[label].append(run_cli(tree, folder))
                    else:
                        times[label].append(run_stage(tree, name, args.inner))
            b, h = min(times["base"]), min(times["here"])
            print(f"{name:10s} {b:10.3f} {h:10.3f}  {b / h:5.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
