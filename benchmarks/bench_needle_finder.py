"""The needle finder (issue 19.4) against ``segment_needle``: time per 256² frame, no-needle
false positives on frames written independently of the twin, tip errors (independent frames
and the twin's own, with shifted and missing blooms).

Run: python benchmarks/bench_needle_finder.py [--repeat N]
(no timing asserts anywhere: the numbers are printed, with the ratio new / old)
"""

from __future__ import annotations

import argparse
import sys
import types
from pathlib import Path

import numpy as np
from timing import best_of

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "feedback"))
import independent_frames as F  # noqa: E402

from sunram_lab import frames  # noqa: E402
from sunram_lab.feedback import plane_through_needle, scan_plane, segment_needle  # noqa: E402
from sunram_lab.feedback.needle_finder import (  # noqa: E402
    NeedleFinder,
    calibrate_artefact,
    find_needle,
)
from sunram_lab.robot import SUNRAM7, forward  # noqa: E402
from sunram_lab.world.realtime import (  # noqa: E402
    Needle,
    NeedleArtefact,
    RealtimeSettings,
    render_frame,
)
from sunram_lab.world.scans import nominal_pcs_from_rbf  # noqa: E402
from sunram_lab.world.scene import default_scene  # noqa: E402

PCS = nominal_pcs_from_rbf()
RBF = frames.invert(PCS)
SCENE = default_scene()
NEEDLE = {"void_radius_mm": 1.3, "void_signal": 0.15}


def _q(e):
    e = np.asarray(e, float)
    f = e[np.isfinite(e)]
    if not len(f):
        return "found 0"
    return (
        f"median {np.median(f):.2f}  p95 {np.percentile(f, 95):.2f}  <2 mm {np.mean(e < 2):.0%}"
        f"  found {len(f)}/{len(e)}"
    )


def _err_px(seg, f):
    return np.nan if seg is None else float(np.linalg.norm((seg.tip_px - f.tip_px) * f.spacing_mm))


def timing(repeat):
    q = SUNRAM7.q_from_steps([70, 7, 20, 52, -59])
    tip, d = forward(q)
    plane = scan_plane(q, RBF)
    frame = render_frame(SCENE, plane, RBF, Needle.straight(tip, d), np.random.default_rng(0))
    hint = (frame.truth.tip_px + 1.0, frame.truth.entry_px - 1.0)
    sp = plane.pixel_spacing_mm
    old = best_of(lambda: segment_needle(frame.pixels, sp, hint=hint), repeat)
    new = best_of(lambda: find_needle(frame.pixels, sp, hint), repeat)
    finder = NeedleFinder()
    finder(frame, hint=hint)
    hist = best_of(lambda: finder(frame, hint=hint), repeat)
    print("time per 256² frame (best of %d), twin frame with hint:" % repeat)
    print(f"  segment_needle        {old * 1e3:6.2f} ms")
    print(f"  find_needle           {new * 1e3:6.2f} ms   ×{new / old:.2f}")
    print(f"  NeedleFinder (history){hist * 1e3:6.2f} ms   ×{hist / old:.2f}")
    nf = F.needle_set(n=8)
    old = best_of(lambda: [segment_needle(f.pixels, f.spacing_mm, hint=f.hint) for f in nf], 3)
    new = best_of(lambda: [find_needle(f.pixels, f.spacing_mm, f.hint) for f in nf], 3)
    print(
        f"  independent frames (distractors): old {old / 8 * 1e3:.2f} ms, "
        f"new {new / 8 * 1e3:.2f} ms   ×{new / old:.2f}"
    )


def no_needle():
    rng = np.random.default_rng(99)
    cf = F.make_frame(rng, bloom_radius_mm=3.0, bubbles=0, tracks=0, snr=14, depth_mm=30, **NEEDLE)
    cal = calibrate_artefact(cf.pixels, cf.spacing_mm, cf.tip_px, cf.hint)
    cf0 = F.make_frame(rng, bloom_radius_mm=0.0, bubbles=0, tracks=0, snr=14, depth_mm=30, **NEEDLE)
    cal0 = calibrate_artefact(cf0.pixels, cf0.spacing_mm, cf0.tip_px, cf0.hint)
    nn = F.no_needle_set()
    old = sum(segment_needle(f.pixels, f.spacing_mm, hint=f.hint) is not None for f in nn)
    old_nh = sum(segment_needle(f.pixels, f.spacing_mm) is not None for f in nn)
    res = [find_needle(f.pixels, f.spacing_mm, f.hint) for f in nn]
    res_c = [find_needle(f.pixels, f.spacing_mm, f.hint, artefact=cal).found for f in nn]
    res_c0 = [find_needle(f.pixels, f.spacing_mm, f.hint, artefact=cal0).found for f in nn]
    print(f"no-needle frames with a hint ({len(nn)}; independent of the twin): needle reported")
    print(f"  segment_needle                      {old}   (without the hint: {old_nh})")
    print(
        f"  find_needle, not calibrated         {sum(r.found for r in res)}"
        f"   (ambiguous {sum(r.ambiguous for r in res)})"
    )
    print(f"  find_needle, calibrated (blooms)    {sum(res_c)}")
    print(f"  find_needle, calibrated (no bloom)  {sum(res_c0)}")
    return cal, cal0


def independent(cal, cal0):
    print("tip error on independent needle frames (mm, with hint; 24 frames, SNR 6-20):")
    for name, kw, c in (
        ("random needles, no calibration", {}, None),
        ("this needle (bloom 3 mm), calibrated", {"bloom_radius_mm": 3.0, **NEEDLE}, cal),
        ("this needle (no bloom), calibrated", {"bloom_radius_mm": 0.0, **NEEDLE}, cal0),
    ):
        ns = F.needle_set(**kw)
        eo = [_err_px(segment_needle(f.pixels, f.spacing_mm, hint=f.hint), f) for f in ns]
        en = [
            _err_px(find_needle(f.pixels, f.spacing_mm, f.hint, artefact=c).segment, f) for f in ns
        ]
        print(f"  {name}\n    segment_needle {_q(eo)}\n    find_needle    {_q(en)}")


def twin():
    print("tip error on the twin's frames (mm, vs the physical tip; hint ±2 mm; 40 needles):")
    for name, art in (
        ("default artefact", NeedleArtefact()),
        ("bloom 2 mm ahead", NeedleArtefact(bloom_offset_mm=(2.0, 0.0))),
        ("bloom 1.5 mm across", NeedleArtefact(bloom_offset_mm=(0.0, 1.5))),
        ("no bloom", NeedleArtefact(bloom_radius_mm=0.0)),
    ):
        for snr in (None, 10.0, 6.0):
            rng = np.random.default_rng(11)
            ct, cd = np.array([0.0, 100.0, 40.0]), np.array([0.0, 1.0, 0.0])

            def frame(tip, d, snr=snr, art=art):
                plane = plane_through_needle(
                    frames.apply(PCS, tip), frames.apply_direction(PCS, d)
                )
                return render_frame(
                    SCENE, plane, RBF, Needle.straight(tip, d), rng,
                    RealtimeSettings(snr=snr, artefact=art),
                )  # fmt: skip

            cf = frame(ct, cd)
            cal = calibrate_artefact(
                cf.pixels, cf.plane.pixel_spacing_mm, cf.truth.tip_px,
                (cf.truth.tip_px, cf.truth.entry_px),
            )  # fmt: skip
            eo, en, ec = [], [], []
            n = 0
            while n < 40:
                tip = np.array([0.0, 105.0, 40.0]) + rng.uniform([-30, -25, -20], [30, 20, 20])
                d = np.array([0.0, 1.0, 0.0]) + rng.normal(0, 0.25, 3)
                d /= np.linalg.norm(d)
                f = frame(tip, d)
                n += 1
                if not f.truth.needle_in_tissue or np.linalg.norm(tip - f.truth.entry_rbf_mm) < 10:
                    continue
                hint = (
                    f.truth.tip_px + rng.normal(0, 2, 2),
                    f.truth.entry_px + rng.normal(0, 2, 2),
                )
                sp = f.plane.pixel_spacing_mm
                true = frames.apply(PCS, tip)

                def e(seg, f=f, true=true):
                    if seg is None:
                        return np.nan
                    return float(np.linalg.norm(seg.to_pcs(f.plane)[0] - true))

                eo.append(e(segment_needle(f.pixels, sp, hint=hint)))
                en.append(e(find_needle(f.pixels, sp, hint).segment))
                ec.append(e(find_needle(f.pixels, sp, hint, artefact=cal).segment))
            print(f"  {name}, SNR {snr}:")
            print(f"    segment_needle        {_q(eo)}")
            print(f"    find_needle           {_q(en)}")
            print(
                f"    find_needle+calibr.   {_q(ec)}   (offset along {cal.along_mm:+.2f}, "
                f"across {cal.across_mm:+.2f} mm, {cal.tip_source})"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=30)
    args = parser.parse_args()
    _ = types
    timing(args.repeat)
    cal, cal0 = no_needle()
    independent(cal, cal0)
    twin()


if __name__ == "__main__":
    main()
