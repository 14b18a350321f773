"""``sunram-lab calibrate PATH [--json]``: detect the markers in a scan and register it.

Prints the markers found (name, DCS, PCS and fitted RBF positions, residual), ``rbf_from_pcs``,
the FRE and the TRE expected at the phantom's centre. With ``--json`` it prints one object::

    {"markers": [{"name": "red", "dcs_mm": [..], "pcs_mm": [..], "rbf_mm": [..],
                  "residual_mm": r}, ...],
     "rbf_from_pcs": [[4x4]], "rbf_from_dcs": [[4x4]], "fre_mm": f, "expected_tre_mm": t,
     "fle_mm": e, "scale": s, "missing": [...], "warnings": [...],
     "phantom_centre_pcs_mm": [..], "threshold_factor": k, "ok": true,
     "max_residual_mm": m}

Exit status 0 on success, 2 when the scan cannot be calibrated, 3 when it calibrated but
a marker's residual exceeds ``--max-residual-mm`` (``"ok": false``; the calibration is still
printed, and stderr says why) unless ``--accept-large-residual`` is given.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from ..errors import SunramError

__all__ = ["HELP", "EXIT_CODES", "add_arguments", "run", "calibration_summary"]

HELP = "detect the markers in a 3D calibration scan and register it to the robot"
EXIT_CODES = {
    0: "calibrated",
    2: "the scan cannot be calibrated (the message says why)",
    3: "calibrated, but a marker's residual exceeds --max-residual-mm",
}


def add_arguments(parser) -> None:
    parser.add_argument("path", help="DICOM folder or file(s) of the 3D calibration scan")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--min-markers", type=int, default=4, help="fewest markers accepted (default 4)"
    )
    parser.add_argument(
        "--max-residual-mm",
        type=float,
        default=1.5,
        help="largest marker residual of a good fit (default 1.5 mm)",
    )
    parser.add_argument(
        "--accept-large-residual",
        action="store_true",
        help="exit 0 even when a residual exceeds --max-residual-mm",
    )


def _load_volume(path):
    """The scan at ``path`` (a DICOM series) as a ``Volume``."""
    from ..imaging.dicom import read_series

    return read_series(path)


def calibration_summary(cal) -> dict:
    """The JSON-able summary of a ``Calibration`` (the ``--json`` object)."""
    return {
        "markers": cal.markers_table(),
        "rbf_from_pcs": np.asarray(cal.rbf_from_pcs).tolist(),
        "rbf_from_dcs": np.asarray(cal.rbf_from_dcs).tolist(),
        "fre_mm": float(cal.fre_mm),
        "expected_tre_mm": float(cal.expected_tre_at_phantom_mm),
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
    print(
        f"calibration of {args.path}: {len(summary['markers'])} of {len(cal.marker_names)} markers"
    )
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
        f"(Fitzpatrick 1998, FLE = {summary['fle_mm']:.3f} mm from the FRE)"
    )
    for w in summary["warnings"]:
        print(f"warning: {w}")
    print("ok" if cal.ok else "NOT ok: " + cal.problem)
    return status
