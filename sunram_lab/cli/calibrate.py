"""``sunram-lab calibrate PATH [PATH ...] [--json]``: detect the markers in a scan, register it.

PATH is one DICOM folder, or several DICOM files of one series. Prints the markers found
(name, DCS, PCS and fitted RBF positions, residual), ``rbf_from_pcs``, the FRE and the TRE
expected at the phantom's centre — FLE propagated through the similarity fit (its scale
included), and beside it Fitzpatrick, West & Maurer's (1998) rigid formula
FLE²/N (1 + ⅓ Σ d_k²/f_k²). With ``--json`` it prints one object::

    {"markers": [{"name": "red", "dcs_mm": [..], "pcs_mm": [..], "rbf_mm": [..],
                  "residual_mm": r}, ...],
     "rbf_from_pcs": [[4x4]], "rbf_from_dcs": [[4x4]], "fre_mm": f,
     "expected_tre_mm": t, "expected_tre_method": "...",
     "expected_tre_rigid_mm": t_rigid, "expected_tre_rigid_method": "...",
     "fle_mm": e, "scale": s, "missing": [...], "warnings": [...],
     "phantom_centre_pcs_mm": [..], "threshold_factor": k, "ok": true,
     "max_residual_mm": m}

Arguments are checked before anything is read: ``--min-markers`` is an integer from 4 to 6
and ``--max-residual-mm`` a finite length > 0; a bad one is refused with one message (exit 2).
Exit status 0 on success, 2 when an argument is refused or the scan cannot be calibrated, 3
when it calibrated but a marker's residual exceeds ``--max-residual-mm`` (``"ok": false``;
the calibration is still printed, and stderr says why) unless ``--accept-large-residual``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from ..errors import SunramError

__all__ = [
    "HELP",
    "EXIT_CODES",
    "add_arguments",
    "run",
    "calibration_summary",
    "marker_count",
    "residual_limit_mm",
    "TRE_SIMILARITY",
    "TRE_RIGID",
]

HELP = "detect the markers in a 3D calibration scan and register it to the robot"
EXIT_CODES = {
    0: "calibrated",
    2: "an argument is refused or the scan cannot be calibrated (the message says why)",
    3: "calibrated, but a marker's residual exceeds --max-residual-mm",
}

#: what the two expected-TRE numbers are (text output and ``--json``)
TRE_SIMILARITY = "FLE propagated to first order through the similarity fit (scale included)"
TRE_RIGID = "Fitzpatrick, West & Maurer 1998, rigid fit: FLE^2/N (1 + 1/3 sum d_k^2/f_k^2)"

#: --min-markers: 4 (a similarity fit checks itself) to the constellation's 6
MIN_MARKERS, MAX_MARKERS = 4, 6


def marker_count(text: str) -> int:
    """argparse type of ``--min-markers``: an integer from 4 to 6."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a whole number of markers from {MIN_MARKERS} to {MAX_MARKERS}, got {text!r}"
        ) from None
    if not MIN_MARKERS <= value <= MAX_MARKERS:
        raise argparse.ArgumentTypeError(
            f"expected {MIN_MARKERS} to {MAX_MARKERS} markers (the phantom has {MAX_MARKERS}; "
            f"a fit needs {MIN_MARKERS} to check itself), got {value}"
        )
    return value


def residual_limit_mm(text: str) -> float:
    """argparse type of ``--max-residual-mm``: a finite length > 0 mm."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(
            f"expected a length in mm greater than 0 (default 1.5), got {text!r}"
        )
    return value


def add_arguments(parser) -> None:
    parser.add_argument(
        "path",
        nargs="+",
        help="the 3D calibration scan: one DICOM folder, or several DICOM files of one series",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--min-markers",
        type=marker_count,
        default=4,
        help=f"fewest markers accepted, {MIN_MARKERS} to {MAX_MARKERS} (default 4)",
    )
    parser.add_argument(
        "--max-residual-mm",
        type=residual_limit_mm,
        default=1.5,
        help="largest marker residual of a good fit, mm > 0 (default 1.5)",
    )
    parser.add_argument(
        "--accept-large-residual",
        action="store_true",
        help="exit 0 even when a residual exceeds --max-residual-mm",
    )


def _load_volume(paths):
    """The scan at ``paths`` (one folder, or the files of one series) as a ``Volume``."""
    from ..errors import DicomError
    from ..imaging.dicom import read_series

    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    if len(paths) == 1:
        return read_series(paths[0])
    folders = [str(p) for p in paths if p.is_dir()]
    if folders:
        raise DicomError(
            f"got {len(paths)} paths, {len(folders)} of them folder(s) ({', '.join(folders)}): "
            "give one folder, or the DICOM files of one series"
        )
    return read_series(paths)


def calibration_summary(cal) -> dict:
    """The JSON-able summary of a ``Calibration`` (the ``--json`` object)."""
    return {
        "markers": cal.markers_table(),
        "rbf_from_pcs": np.asarray(cal.rbf_from_pcs).tolist(),
        "rbf_from_dcs": np.asarray(cal.rbf_from_dcs).tolist(),
        "fre_mm": float(cal.fre_mm),
        "expected_tre_mm": float(cal.expected_tre_at_phantom_mm),
        "expected_tre_method": TRE_SIMILARITY,
        "expected_tre_rigid_mm": float(cal.expected_tre_rigid_at_phantom_mm),
        "expected_tre_rigid_method": TRE_RIGID,
        "fle_mm": float(cal.registration.fle_mm),
        "scale": float(cal.registration.scale),
        "missing": [n for n, ok in zip(cal.marker_names, cal.found, strict=True) if not ok],
        "warnings": list(cal.warnings),
        "phantom_centre_pcs_mm": np.asarray(cal.phantom_centre_pcs_mm).tolist(),
        "threshold_factor": float(cal.detection.threshold_factor),
        "ok": bool(cal.ok),
        "max_residual_mm": float(cal.max_residual_mm),
    }


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:8.2f}" for x in v) + ")"


def run(args) -> int:
    from ..calibration import calibrate

    try:
        volume = _load_volume(args.path)
        cal = calibrate(volume, min_matched=args.min_markers, max_residual_mm=args.max_residual_mm)
    except SunramError as exc:
        print(f"sunram-lab calibrate: {exc}", file=sys.stderr)
        return 2
    summary = calibration_summary(cal)
    status = 0
    if not cal.ok:
        if args.accept_large_residual:
            print(f"sunram-lab calibrate: accepted although {cal.problem}", file=sys.stderr)
        else:
            print(
                f"sunram-lab calibrate: bad fit: {cal.problem}; the calibration is not to "
                "be trusted (--accept-large-residual to accept it)",
                file=sys.stderr,
            )
            status = 3
    if args.json:
        print(json.dumps(summary))
        return status
    where = args.path[0] if len(args.path) == 1 else f"{len(args.path)} files"
    print(f"calibration of {where}: {len(summary['markers'])} of {len(cal.marker_names)} markers")
    print(
        f"{'marker':8s} {'DCS (mm)':>30s} {'PCS (mm)':>30s} {'fitted RBF (mm)':>30s} "
        f"{'residual':>9s}"
    )
    for m in summary["markers"]:
        print(
            f"{m['name']:8s} {_fmt(m['dcs_mm']):>30s} {_fmt(m['pcs_mm']):>30s} "
            f"{_fmt(m['rbf_mm']):>30s} {m['residual_mm']:7.3f} mm"
        )
    print("rbf_from_pcs =")
    for row in summary["rbf_from_pcs"]:
        print("  [" + " ".join(f"{x:10.4f}" for x in row) + "]")
    print(
        f"FRE = {summary['fre_mm']:.3f} mm (RMS over the markers), scale = {summary['scale']:.5f}"
    )
    print(
        f"expected TRE at the phantom's centre = {summary['expected_tre_mm']:.3f} mm "
        f"({TRE_SIMILARITY}; FLE = {summary['fle_mm']:.3f} mm from the FRE)"
    )
    print(
        f"  rigid-fit reference at the same point = {summary['expected_tre_rigid_mm']:.3f} mm "
        f"({TRE_RIGID}; same FLE)"
    )
    for w in summary["warnings"]:
        print(f"warning: {w}")
    print("ok" if cal.ok else "NOT ok: " + cal.problem)
    return status
