"""Needle finding that does not depend on one artefact (issue 19, item 4; thesis II-F eq. 24).

``segment_needle`` (``feedback.needle``) takes the nearest elongated dark component and puts
the tip at the centroid of the bloom bump: a bloom that sits off the tip moves the tip with it,
an old track or a row of bubbles near the hinted line is taken for the needle, and a frame with
no needle but with a track near the hint reports one. This module keeps ``segment_needle``'s
darkness map (grey closing, normalised black top-hat, the same settings) and changes what is
made of it:

1. **Candidates.** With a hint: straight lines within ``hint_angle_deg`` of the hinted
   direction and ``hint_across_mm`` of the hinted tip, scored by their longest dark run from
   the entry side (continuity along the shaft), the best ones apart (a line pivoting on a
   structure already taken is that structure) — so a track crossing the needle, merged with it
   into one dark component, does not turn its axis. Without a hint: the elongated dark
   components, as ``segment_needle``. Each is analysed with every *other* component masked out
   of its strip (a bubble or track beside it does not enter its profile), twice (the second
   time along the axis the first fitted): the darkness profile along the axis, integrated
   across it (the closing's noise bias subtracted); its plateau (the shaft); the **contiguous
   void**: the run of the profile on the shaft's own band (``shaft_half_width_mm``) above half
   its plateau, gaps up to ``gap_mm`` bridged towards the tip and ``entry_gap_join_mm``
   towards the entry (a noisy shaft).
2. **Shaft and tip.** The shaft's axis is a line fitted to the across-centroids of the void
   *outside* the bloom (so a bloom beside the needle does not tilt or shift it). The void's far
   end is where the shaft's void ends. A **bloom** is a bump of the profile at that end (worth
   ``bloom_min_excess_mm`` of the plateau, its centre within ``bloom_max_radius_mm`` of the end;
   a bump in the middle of the shaft, e.g. a bubble touching it, is not a bloom). The tip is
   on the shaft's axis: at the bloom's centre along the axis when there is a bloom (its offset
   across the needle, beyond ``bloom_across_tol_mm``, is dropped: the tip lies on the shaft;
   within it, the bloom's across centroid is used: a bending shaft's extrapolation to the tip
   is less direct), else at the end of the void
   (``tip_source`` "bloom" or "shaft end"). The base is where the tissue signal along the axis,
   from the tip towards the air, falls to half the tissue level (the entry, as before).
3. **Artefact offset.** A bloom centred ahead of the physical tip puts every bloom-based tip
   ahead by the same amount, and inside the ball the shaft's end cannot be seen (the ball is
   darker and wider than the shaft). ``calibrate_artefact`` measures, from one frame of the
   needle at a known depth in air-free tissue (the true tip known), the offset of the found tip
   from the true one along and across the needle, the bloom's radius and the shaft's darkness;
   ``ArtefactCalibration`` is then applied to every tip found *the same way* (the same
   ``tip_source``); it also says whether this needle has a bloom.
4. **Distractors.** A candidate counts only when (a) it is flanked by tissue on both sides (an
   edge sliver is not), (b) its void starts within ``max_entry_gap_mm`` of the entry into
   tissue along its axis (continuity along the shaft from the base: a piece of a track
   crossing the slice, a row of bubbles, is not), or, when it does not, it ends in a bloom (a
   needle tilted out of the slice shows only near its tip, where the bloom, wider than the
   shaft, is seen farthest off the slice), (c) with a hint: within ``hint_angle_deg``,
   its tip within ``hint_across_mm`` of the hinted line and ``hint_along_mm`` of the hinted tip
   along it, (d) with a calibration that says the needle blooms: it has a bloom of that
   radius (± ``bloom_radius_tol_mm``) at its end (a track has none), and its shaft is about
   as dark as the calibrated one, (e) with the previous frame through the same plane
   (``NeedleFinder``): when the hint moved by ``min_motion_mm`` or more since then, the
   darkness along it changed over ``min_new_mm`` or more (come: the advanced shaft and the
   bloom; or gone: where the tip was before a retraction; a bubble or a track does neither).
   Among the candidates left, the one nearest the hint (a χ²-like cost across, along and in
   angle; a bloom lowers it; the needle found there last time, when it stood still, lowers
   it more) wins, unless the next is within ``ambiguity_margin`` of it: then the frame is
   **ambiguous** and no needle is reported. A frame with no candidate left gives none, with
   the reason.

5. **A dark lesion.** A hypo-intense lesion (the phantom's 0.7 one) cut by the slice is a dark
   disc of a bloom's size: ahead of the shaft it is the bloom at the void's end, and where the
   needle's own bloom is small (a needle nearer B0's direction) the tip is found at the
   lesion's far side. Given the lesion's disc and signal (``dark_disc``, from the loop's
   ``LesionWatch``), the finder first brings the disc to the tissue's level
   (``flatten_dark_disc``); the needle's void inside it stays as dark as elsewhere.

``find_needle`` works on one frame; ``NeedleFinder`` is the loop's segmenter (``finder(frame,
hint=...)`` like ``classical_segmenter``), with the per-plane history of (e) and the counts of
found / none / ambiguous frames; ``finder.last`` is the last ``NeedleFinding`` with its reason.
"""

from __future__ import annotations

import collections
import dataclasses

import cv2
import numpy as np
from scipy import ndimage

from ..errors import FeedbackError
from .needle import (
    NeedleSegment,
    SegmenterSettings,
    check_frame,
    check_hint,
    darkness_map,
    segment_needle,
)
from .scanplane import ScanPlane

__all__ = [
    "FinderSettings",
    "ArtefactCalibration",
    "NeedleFinding",
    "find_needle",
    "calibrate_artefact",
    "combine_calibrations",
    "NeedleFinder",
    "flatten_dark_disc",
]

_ = segment_needle  # the method this one builds on (module docstring)


@dataclasses.dataclass(frozen=True)
class FinderSettings:
    """Fixed settings of the needle finder (no per-frame tuning).

    Attributes
    ----------
    segmenter : ``SegmenterSettings`` for the darkness map and the candidates (smoothing,
        closing, noise threshold, shortest line, elongation, strip half width).
    gap_mm : gaps in the void along the shaft bridged, mm.
    tip_shaft_mm : the shaft's axis is fitted on this much of it behind the tip (a quadratic
        when 15 mm or more: a bending needle), mm.
    shaft_half_width_mm : half width of the band whose profile decides where the void ends.
    max_entry_gap_mm : the void must start this close to the entry into tissue, mm.
    entry_gap_join_mm : towards the entry, pieces of the void this far apart are one void.
    min_shaft_mm : a void not continuous from the entry counts when this much shaft ends in a
        bloom (a needle tilted out of the slice), mm.
    flank_mm : (inner, outer) distance across the axis where tissue must be on both sides, mm.
    flank_share : share of the shaft where both sides must be tissue.
    hint_across_mm, hint_along_mm, hint_angle_deg : the hint's gates (tip across the hinted
        line, tip along it from the hinted tip, direction).
    sd_across_mm, sd_along_mm, sd_angle_deg : the hint's scatter in the cost.
    ambiguity_margin : the runner-up within this cost of the best: ambiguous.
    bloom_min_excess_mm : a bloom is a bump worth at least this many mm of the plateau.
    bloom_max_radius_mm : its centre at most this far from its far end, mm.
    bloom_tail_mm : at most this much void beyond the bloom (a bubble touching it), mm.
    bloom_across_tol_mm : a bloom within this of the shaft's line sets the tip's across
        position; farther, it is off the needle and the shaft's line does.
    bloom_bonus : a candidate with a bloom: its cost lowered by this much.
    bloom_radius_tol_mm : with a calibrated bloom, the found one within this of its radius.
    bloom_mass_ratio : with a calibrated bloom, the found one's darkness within (1/r, r) of it.
    darkness_ratio : with a calibration, the shaft's darkness within (1/r, r) of the
        calibrated one.
    same_plane_mm, same_plane_deg : two frames are through the same plane within these.
    min_motion_mm : the hint moved at least this much: the needle is expected to move.
    min_new_mm : a moving candidate has at least this much of new void along it, mm.
    history_planes : planes remembered.
    line_window_mm : with a hint, a line is also dark where the darkness's median over this
        length along it passes the threshold lowered by the noise the median removes (a thin,
        faint void that no pixel shows above the noise: a needle near B0's direction at low
        SNR); None: only pixels above the threshold count. 5 mm: on lab tuning seeds
        4000-4019 the closed loop's median 5.3 -> 3.0 mm, on 4040-4079 6.8 -> 4.9 mm (p95 25 ->
        12 mm), thesis seeds 4000-4015 16 of 16 verified as before (a mean over 3 or 10 mm did
        worse; the mean also joined a row of bubbles into a line, the median does not).
    flatten_dark_disc : a ``dark_disc`` given with a frame is brought to the tissue's level
        before the search (module docstring, 5). Measured 2026-12-18 on tuning seeds (closed
        loop, verified of all; p95 of the true tip error), before -> after. The thesis world
        with one of the lab's needle-artefact fields, seeds 1000-1029: the B0-scaled width
        (``imaging.artefact_width_b0_dependent``) 19 -> 21 of 30 (p95 9.9 -> 6.2 mm), the
        bloom's radius 24 -> 28 (4.1 -> 1.3 mm), the needle's contrast 26 -> 28 (1.3 -> 0.6
        mm), the bloom across 26 -> 27. The thesis world, seeds 1000-1199: 183 -> 184 of 200,
        median 0.364 -> 0.315 mm, p95 1.32 -> 1.22 mm (the 60 procedures aimed at the dark
        lesion: median 0.50 -> 0.33 mm, 59 -> 60 verified). The lab world, seeds 4000-4099:
        median 4.50 -> 3.70 mm, p95 18.7 -> 13.4 mm, 8 -> 10 of 100 verified, none falsely.
        The thesis world with the lab's lesion push, 1000-1199: 77 -> 82 verified, 1 falsely
        as before (seed 1115). Only procedures aimed at the dark lesion change (a bright
        lesion gives no disc): in the thesis world the other 140 are unchanged.
    max_artefact_offset_mm : ``calibrate_artefact`` refuses a frame whose found tip is farther
        than this from where the needle is held: not this needle's artefact but something else
        dark near it (the modelled bloom offsets reach 1.2 mm in the lab, 2.5 mm in ``harsh``;
        measured 2026-12-18 on tuning seeds, the calibrations' offsets reach 0.18 mm in the
        thesis world and 2.67 mm in the lab, while a needle no frame shows, ``needle_contrast
        0``, was "calibrated" at 6-17 mm, from noise, in 4 of seeds 1060-1199, and ``harsh``
        seeds 4000-4039 at 16.8, 6.1 and 5.1 mm among 31 others of 0.1-4.7 mm). With it, thesis
        seeds 1000-1199 are unchanged value for value; lab seeds 4000-4099 change in 6 rows
        (a single frame's finding beyond 5 mm left out of the median: 3 better, 3 worse), median
        5.32 -> 5.04 mm, 6 verified as before), mm.
    """

    segmenter: SegmenterSettings = SegmenterSettings()
    gap_mm: float = 1.5
    tip_shaft_mm: float = 25.0
    shaft_half_width_mm: float = 2.5
    entry_gap_join_mm: float = 6.0
    min_shaft_mm: float = 5.0
    max_entry_gap_mm: float = 15.0
    flank_mm: tuple = (2.5, 5.5)
    flank_share: float = 0.6
    hint_across_mm: float = 20.0
    hint_along_mm: float = 15.0
    hint_angle_deg: float = 20.0
    sd_across_mm: float = 3.0
    sd_along_mm: float = 5.0
    sd_angle_deg: float = 6.0
    ambiguity_margin: float = 4.0
    bloom_min_excess_mm: float = 1.0
    bloom_max_radius_mm: float = 5.0
    bloom_bonus: float = 4.0
    bloom_tail_mm: float = 4.0
    bloom_across_tol_mm: float = 0.75
    bloom_radius_tol_mm: float = 1.5
    darkness_ratio: float = 2.0
    bloom_mass_ratio: float = 2.0
    same_plane_mm: float = 1.0
    same_plane_deg: float = 1.0
    min_motion_mm: float = 3.0
    min_new_mm: float = 2.0
    history_planes: int = 8
    line_window_mm: float | None = 5.0
    max_artefact_offset_mm: float = 5.0
    flatten_dark_disc: bool = True


@dataclasses.dataclass(frozen=True)
class ArtefactCalibration:
    """This needle's artefact, measured once (``calibrate_artefact``).

    Attributes
    ----------
    along_mm, across_mm : the found tip minus the true tip, along the needle (towards the tip)
        and across it (the in-plane normal: the needle's direction turned by +90° in (row,
        col) mm, ``(−u_col, u_row)``), mm. Subtracted from every tip found the same way.
    tip_source : how the calibration frame's tip was found ("bloom" or "shaft end"); the
        offset applies to tips found that way only.
    bloom_radius_mm : the bloom's apparent radius (0: this needle shows no bloom).
    shaft_darkness_mm : the shaft's plateau (darkness integrated across it, mm).
    bloom_mass_mm2 : the bloom's darkness over the shaft's, integrated (mm²; a bubble at the
        end of a track is smaller).
    end_along_mm, end_across_mm : the same offset of the void's end (the tip "shaft end" would
        give), measured in every calibration frame: a frame whose tip is found another way than
        the calibration's (a bloom that shows only deeper in) takes the void's end less this
        offset (None: not measured, such a tip is left as found).
    """

    along_mm: float = 0.0
    across_mm: float = 0.0
    tip_source: str = "bloom"
    bloom_radius_mm: float | None = None
    shaft_darkness_mm: float | None = None
    bloom_mass_mm2: float | None = None
    end_along_mm: float | None = None
    end_across_mm: float | None = None

    @property
    def calibrated(self) -> bool:
        return self.bloom_radius_mm is not None

    @property
    def blooms(self) -> bool:
        """The calibrated needle shows a bloom (then a candidate without one is not it).

        Measured (lab world, tuning seeds 4000-4029, 6 calibration frames each): every lab
        needle has a 2-4 mm bloom, but this is False for 17 of 30. Either the commonest tip
        source of the frames is "shaft end" (the bloom found in 0-2 of 6 frames: 4002, 4005,
        4006, 4009, 4013, 4015, ...) or the median apparent radius is under 1.5 mm (1.1-1.4 mm:
        4000, 4004, 4020, 4024, 4026). Then check (d) is off, and after two or three
        re-insertions the finder takes an earlier insertion's track end for the tip. Seed 4020,
        third insertion: found tips 1-2 mm from an old track's end and 9-12 mm from the needle.

        Tried on lab seeds 4000-4099 (closed loop, final tip error median before: 5.32 mm, 6
        of 100 verified, none falsely):

        - the bloom taken from the frames that show one when half do, with a 1.0 mm threshold:
          4.54 mm, 5 verified;
        - with it, a rule that rejects a tip within 2.5 mm of where an earlier insertion of the
          procedure ended, unless the hint puts the tip there: 4.45 mm, 4 verified.

        The rule alone: lab 5.13 mm, but thesis seeds 1000-1199 fell from 188 to 177 of 200
        verified. Its strict form (rejecting only where the hint is more than 5 mm from the end)
        gave thesis 187 and lab 6.11 mm. None was kept: 100 seeds do not tell these medians
        apart, and the thesis world lost verifications.

        Check (d) is brittle where the bloom is small (the lab's B0-scaled bloom, 1.4-2.8 mm at
        sin θ 0.7: seed 4007 had about half of its in-plane frames with the needle 0-2 mm off
        the slice centre rejected as "no bloom at its end"), but without it the finder takes
        the tracks for the needle: check (d) off, lab seeds 4000-4099, 5.32 -> 8.25 mm, 6 -> 1
        verified (2026-12-18). Nor does check (d) waived for a candidate that moved with the
        hint since the last frame through the same plane (check (e) passed; a track or a bubble
        does not move), tried at stop 32: lab seeds 4000-4099 3.70 -> 4.10 mm (p95 13.4 -> 18.9
        mm), 10 verified either way, 31 procedures changed (11 better, 20 worse); thesis seeds
        1000-1199 184 -> 185 of 200. Not kept."""
        return self.bloom_radius_mm is not None and self.bloom_radius_mm >= 1.5


@dataclasses.dataclass(frozen=True, eq=False)
class NeedleFinding:
    """What the finder made of one frame.

    Attributes
    ----------
    status : "found", "none" (no needle in the frame) or "ambiguous" (a needle and a
        distractor it cannot be told from: nothing reported).
    reason : why, in words (for the log).
    segment : the ``NeedleSegment`` when found, else None.
    tip_source : "bloom" or "shaft end" (found only).
    bloom : the found needle has a bloom at its end.
    calibrated : the artefact offset was applied to its tip.
    candidates : one dict per elongated dark component: its tip and base (px), whether it was
        kept, and the reason when not.
    """

    status: str
    reason: str
    segment: NeedleSegment | None = None
    tip_source: str | None = None
    bloom: bool = False
    calibrated: bool = False
    candidates: tuple = ()

    @property
    def found(self) -> bool:
        return self.status == "found"

    @property
    def ambiguous(self) -> bool:
        return self.status == "ambiguous"


# ------------------------------------------------------------------------------ the image


@dataclasses.dataclass(eq=False)
class _Prep:
    sm: np.ndarray
    closed: np.ndarray
    level: float
    darkness: np.ndarray
    sigma: float
    bias: float
    labels: np.ndarray | None
    n: int


def _prepare(img, sp, st: SegmenterSettings) -> _Prep | None:
    """``segment_needle``'s darkness map: smoothing, grey closing, tissue level, darkness."""
    dark = darkness_map(img, sp, st)
    if dark is None:
        return None
    sm, closed, level, _, darkness, bias, sigma = dark
    thr = max(st.noise_k * sigma, st.min_darkness)
    n, labels = cv2.connectedComponents((darkness > thr).astype(np.uint8), connectivity=8)
    return _Prep(sm, closed, level, darkness, sigma, bias, labels, n)


def _sample(field, centre_mm, u, v, sp, t, s):
    """Bilinear samples of ``field`` on the grid centre + t·u + s·v (mm), (len(t), len(s))."""
    t = np.asarray(t, np.float32)[:, None]
    s = np.asarray(s, np.float32)[None, :]
    c0, u, v, sp = (np.asarray(a, np.float32) for a in (centre_mm, u, v, sp))
    rows = (c0[0] + t * u[0] + s * v[0]) / sp[0]
    cols = (c0[1] + t * u[1] + s * v[1]) / sp[1]
    f = field if field.dtype == np.float32 else field.astype(np.float32)
    return cv2.remap(
        f, cols, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0
    )


def _runs(mask):
    """(start, stop) index pairs of the True runs of a 1-D mask."""
    d = np.diff(np.concatenate(([0], np.asarray(mask, np.int8), [0])))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


# --------------------------------------------------------------------------- candidates


def _components(prep: _Prep, sp, st: SegmenterSettings):
    """Elongated components: (label, centroid mm, axis u, (t_lo, t_hi), pixel count)."""
    labels, n = prep.labels, prep.n
    if n <= 1:
        return []
    rr, cc = np.nonzero(labels > 0)
    lab = labels[rr, cc]
    order = np.argsort(lab, kind="stable")
    rr, cc, lab = rr[order], cc[order], lab[order]
    starts = np.searchsorted(lab, np.arange(1, n + 1))
    min_px = max(4, int(st.min_length_mm / sp.max()))
    out = []
    for k in range(1, n):
        a, b = starts[k - 1], starts[k]
        if b - a < min_px:
            continue
        pts = np.stack([rr[a:b] * sp[0], cc[a:b] * sp[1]], axis=1).astype(float)
        w = prep.darkness[rr[a:b], cc[a:b]].astype(float)
        c = (w[:, None] * pts).sum(0) / w.sum()
        evals, evecs = np.linalg.eigh(np.cov((pts - c).T, aweights=w))
        u = evecs[:, 1]
        proj = (pts - c) @ u
        length = float(proj.max() - proj.min()) + sp.min()
        width = 4.0 * np.sqrt(max(evals[0], 0.0)) + sp.min()
        if length < st.min_length_mm or length < st.min_elongation * width:
            continue
        bbox = (rr[a:b].min(), rr[a:b].max() + 1, cc[a:b].min(), cc[a:b].max() + 1)
        out.append(({k}, c, u, (float(proj.min()), float(proj.max())), float(w.sum()), bbox))
    return out


def _isolated(prep: _Prep, keep, c, u, t_lim, sp, margin):
    """The darkness with every component not in ``keep`` masked out, on a crop about the
    candidate (returns the field, the crop's origin in mm and its pixel bounds)."""
    ends = np.stack([c + (t_lim[0] - margin) * u, c + (t_lim[1] + margin) * u]) / sp
    pad = margin / sp + 2
    lo = np.maximum(np.floor(ends.min(0) - pad).astype(int), 0)
    hi = np.minimum(np.ceil(ends.max(0) + pad).astype(int) + 1, prep.darkness.shape)
    lab = prep.labels[lo[0] : hi[0], lo[1] : hi[1]]
    field = prep.darkness[lo[0] : hi[0], lo[1] : hi[1]].copy()
    others = np.ones(prep.n, bool)  # by label: a component not kept
    others[0] = False
    others[list(keep)] = False
    field[others[lab]] = 0.0
    return field, lo * sp, lo, hi


def _seg_dist(p, a, b) -> float:
    """Distance of point p from the segment a-b (2-D)."""
    ab = b - a
    t = float(np.clip((p - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - a - t * ab))


def _running_count_at_least(bits, w: int, k: int, pad: int = 0):
    """Whether at least ``k`` of each ``w`` consecutive 0/1 samples along the last axis are 1,
    the window centred (``w // 2`` samples before, the rest after; ``pad`` beyond the ends):
    with ``bits`` the samples above a threshold and ``k = w − w//2``, exactly where the
    samples' running median (the sorted window's element ``w // 2``; for an odd ``w``
    ``ndimage.median_filter(mode="constant")``) is above it, without sorting a window."""
    n = bits.shape[-1]
    half = w // 2
    dtype = np.uint8 if w < 256 else np.int32  # the count's
    p = np.pad(bits.astype(dtype), [(0, 0)] * (bits.ndim - 1) + [(half, w - 1 - half)],
               constant_values=pad)  # fmt: skip
    count = p[..., 0:n].copy()
    for i in range(1, w):
        count += p[..., i : i + n]
    return count >= k


def _hint_lines(prep: _Prep, sp, hint, st: FinderSettings):
    """Candidate lines along the hinted direction: continuity along the shaft.

    The candidate mask is resampled in the hint's frame (x along the hinted needle, y across
    it, ``grid`` mm); every line within ``hint_angle_deg`` of the hint and ``hint_across_mm``
    (+ a margin) of its tip is scored by its longest dark run (gaps of one sample bridged);
    the best lines, apart by 2.5 mm or 6°, are the candidates (a crossing track merged with
    the needle into one component no longer turns its axis)."""
    seg = st.segmenter
    ht, hb = hint[0] * sp, hint[1] * sp
    hd = ht - hb
    hl = float(np.linalg.norm(hd))
    if hl < 1e-9:
        return []
    hd = hd / hl
    hv = np.array([-hd[1], hd[0]])
    g = 1.0
    x = np.arange(-hl - 25.0, st.hint_along_mm + 10.0, g)  # from the hinted tip
    y = np.arange(-(st.hint_across_mm + 6.0), st.hint_across_mm + 6.0 + 1e-9, g)
    pts = ht + x[None, :, None] * hd + y[:, None, None] * hv
    thr = max(seg.noise_k * prep.sigma, seg.min_darkness)
    map_c = (pts[..., 1] / sp[1]).astype(np.float32)
    map_r = (pts[..., 0] / sp[0]).astype(np.float32)
    mask = (prep.labels > 0).astype(np.float32)
    rot = cv2.remap(
        mask, map_c, map_r, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0
    ) > 0.5  # (ny, nx)
    angles = np.radians(np.arange(-st.hint_angle_deg, st.hint_angle_deg + 1e-9, 2.0))
    offs = y[(y >= -st.hint_across_mm - 3.0) & (y <= st.hint_across_mm + 3.0)]
    yy = offs[None, :, None] + np.tan(angles)[:, None, None] * x[None, None, :]
    yy -= y[0]
    if g != 1.0:
        yy /= g
    # the grid row of each line's sample, -1 and len(y) for the rows beyond the grid's edges
    iy = np.clip(np.rint(yy, out=yy), -1, len(y), out=yy).astype(np.int32)
    # each line's samples as one code per sample, taken once from the resampled grid padded by
    # a row on either side (flat indices): bit 0 the candidate mask, bit 1 the darkness above
    # the line threshold, bit 2 beyond the grid (its mask 0, its darkness 0)
    code = rot.astype(np.uint8)
    med_thr = None
    if st.line_window_mm:
        # the darkness's median along each line: noise falls with the independent samples in
        # the window (one per pixel or smoothing length, σ·1.2533/√n), a line's darkness not
        rotd = cv2.remap(
            prep.darkness.astype(np.float32), map_c, map_r, cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=0.0,
        )  # fmt: skip
        n_eff = max(1.0, st.line_window_mm / (float(sp.max()) + seg.smooth_sigma_mm))
        med_thr = max(1.2533 * thr / np.sqrt(n_eff), seg.min_darkness)
        code |= (rotd > med_thr).astype(np.uint8) << 1
    edge = 4  # beyond the grid: a zero darkness, above the threshold only if it is negative
    if med_thr is not None and bool((np.zeros(1, np.float32) > med_thr)[0]):
        edge |= 2
    edge_row = np.full((1, len(x)), edge, np.uint8)
    code = np.concatenate([edge_row, code, edge_row])
    iy += 1
    iy *= len(x)
    iy += np.arange(len(x), dtype=np.int32)
    samples = code.ravel().take(iy)
    inside = samples < 4
    lines = (samples & 1).astype(bool)
    if med_thr is not None:
        # the median, not the mean: a row of bubbles with tissue between them is no line. The
        # median of w samples (zeros beyond the ends) is above the threshold exactly when at
        # least w − w//2 of them are (``_running_count_at_least``)
        w = max(1, int(round(st.line_window_mm / g)))
        above = _running_count_at_least((samples >> 1) & 1, w, w - w // 2, (edge >> 1) & 1)
        lines |= inside & above
    # bridge one-sample gaps
    lines[..., 1:-1] |= lines[..., :-2] & lines[..., 2:]
    ar = np.arange(len(x), dtype=np.int16 if len(x) < 2**15 else np.int64)  # the run lengths
    last0 = np.maximum.accumulate(np.where(lines, ar.dtype.type(-1), ar), axis=-1)
    run = ar - last0
    run[~lines] = 0
    longest = run.max(axis=-1) * g
    end = run.argmax(axis=-1)
    out = []
    min_len = seg.min_length_mm
    # the best lines, each suppressing the lines that pivot on it (midpoint within 2.5 mm)
    x1 = x[end]
    x0 = x1 - longest + g
    tn = np.tan(angles)[:, None]
    mid_x = 0.5 * (x0 + x1)
    mid_y = offs[None, :] + tn * mid_x
    alive = longest >= min_len
    for _ in range(12):  # at most 12 structures looked at, 6 kept
        if not alive.any() or len(out) >= 6:
            break
        j, i = np.unravel_index(int(np.argmax(np.where(alive, longest, -1.0))), longest.shape)
        a = np.array([x0[j, i], offs[i] + tn[j, 0] * x0[j, i]])
        b = np.array([x1[j, i], offs[i] + tn[j, 0] * x1[j, i]])
        ab = b - a
        tt = (mid_x - a[0]) * ab[0] + (mid_y - a[1]) * ab[1]
        tt = np.clip(tt / max(float(ab @ ab), 1e-12), 0, 1)
        dist = np.hypot(mid_x - a[0] - tt * ab[0], mid_y - a[1] - tt * ab[1])
        alive &= dist >= 2.5
        alive[j, i] = False
        if abs(x1[j, i]) <= st.hint_along_mm + 2.0 * st.bloom_max_radius_mm:  # can pass the gate
            out.append((offs[i], angles[j], longest[j, i], x1[j, i]))
    cands = []
    for off, ang, length, x_end in out:
        u = np.cos(ang) * hd + np.sin(ang) * hv
        u /= np.linalg.norm(u)
        # the point on the line at the run's end (x measured along hd from the hinted tip)
        p_end = ht + x_end * hd + (off + np.tan(ang) * x_end) * hv
        c = p_end - 0.5 * length / np.cos(ang) * u
        half = 0.5 * length / np.cos(ang)
        tt = np.linspace(-half, half, max(int(2 * half / g), 2))
        rc = np.rint((c + tt[:, None] * u) / sp).astype(int)
        ok = (rc[:, 0] >= 0) & (rc[:, 0] < prep.labels.shape[0]) & (rc[:, 1] >= 0) & (
            rc[:, 1] < prep.labels.shape[1]
        )
        labs = prep.labels[rc[ok, 0], rc[ok, 1]]
        keep = set(int(v) for v in np.unique(labs) if v > 0)
        total = float(prep.darkness[rc[ok, 0], rc[ok, 1]].sum())
        cands.append((keep, c, u, (-half, half), total, None))
    return cands


def _analyse(prep: _Prep, comp, sp, hint, st: FinderSettings, previous):
    """One component's shaft, void, bloom, tip and base (mm), and its checks."""
    keep, c, u, (t_lo, t_hi), total, _ = comp
    k = min(keep) if keep else 0
    seg = st.segmenter
    # orientation: towards the hinted tip, else away from the air
    if hint is not None:
        h_dir = hint[0] * sp - hint[1] * sp
        if np.linalg.norm(h_dir) > 1e-9 and u @ h_dir < 0:
            u, t_lo, t_hi = -u, -t_hi, -t_lo
    else:
        tissue = (prep.closed > 0.5 * prep.level).astype(np.uint8)
        depth = cv2.distanceTransform(tissue, cv2.DIST_L2, 3)
        ends = np.stack([c + t_lo * u, c + t_hi * u]) / sp
        d_ends = ndimage.map_coordinates(depth, ends.T, order=1)
        if d_ends[0] > d_ends[1]:
            u, t_lo, t_hi = -u, -t_hi, -t_lo
    v = np.array([-u[1], u[0]])
    half = seg.band_half_width_mm
    margin = half + 4.0
    field, origin, lo, hi = _isolated(prep, keep, c, u, (t_lo, t_hi), sp, margin + half)
    cl = c - origin
    step = 0.25 * float(sp.min())
    t = np.arange(t_lo - margin, t_hi + margin, step)
    s = np.arange(-half, half + 1e-9, step)
    # the closing's noise bias off (a closing of noise is above the noise's median)
    strip = np.clip(_sample(field, cl, u, v, sp, t, s) - prep.bias, 0.0, None)
    prof = strip.sum(axis=1) * step
    narrow = np.abs(s) <= st.shaft_half_width_mm
    prof_n = ndimage.uniform_filter1d(strip[:, narrow].sum(axis=1) * step, max(1, int(1.0 / step)))
    inner = (t > t_lo) & (t < t_hi)
    shaft = float(np.median(prof[inner])) if inner.any() else float(prof.max())
    shaft_n = float(np.median(prof_n[inner])) if inner.any() else float(prof_n.max())
    out = {"label": k, "total": total, "plateau": shaft, "reason": ""}
    if shaft <= 0 or shaft_n <= 0:
        out["reason"] = "no shaft"
        return out
    # the contiguous void on the shaft's own band: runs above half its plateau, gaps bridged
    gap = int(round(st.gap_mm / step))
    runs = []
    for a, b in _runs(prof_n > 0.5 * shaft_n):  # gaps of up to gap_mm bridged
        if runs and a - runs[-1][1] <= gap:
            runs[-1] = (runs[-1][0], b)
        else:
            runs.append((a, b))
    if not runs:
        out["reason"] = "no void"
        return out
    i_mid = int(np.argmin(np.abs(t - 0.5 * (t_lo + t_hi))))
    j = max(
        range(len(runs)),
        key=lambda q: (runs[q][0] <= i_mid < runs[q][1], runs[q][1] - runs[q][0]),
    )
    # towards the entry: runs joined over gaps up to entry_gap_join_mm (a noisy shaft)
    j0 = j
    join = int(round(st.entry_gap_join_mm / step))
    while j0 > 0 and runs[j0][0] - runs[j0 - 1][1] <= join:
        j0 -= 1
    i0, i1 = runs[j0][0], runs[j][1] - 1
    t_start, t_end = float(t[i0]), float(t[i1])
    if i1 + 1 < len(t):
        p0, p1 = prof_n[i1], prof_n[i1 + 1]
        t_end += step * (p0 - 0.5 * shaft_n) / max(p0 - p1, 1e-12)
    # the bloom: a bump of the profile at the void's end (beyond it at most a bubble's worth
    # of void, ``bloom_tail_mm``); a bump followed by more shaft is not a bloom
    excess = np.clip(prof - shaft, 0.0, None)
    window = (t > t_end - 2.0 * st.bloom_max_radius_mm - st.bloom_tail_mm) & (t <= t_end + step)
    bloom, t_b, r_b, mass_b = False, t_end, 0.0, 0.0
    best_mass = st.bloom_min_excess_mm * shaft
    for a, b in _runs((excess > 0.3 * shaft) & window):
        if t_end - t[b - 1] > st.bloom_tail_mm:
            continue
        bump = excess[a:b]
        mass = float(bump.sum() * step)
        if mass <= best_mass:
            continue
        top = np.where(bump > 0.5 * bump.max(), bump - 0.5 * bump.max(), 0.0)
        tb = float((top * t[a:b]).sum() / top.sum())
        far = min(float(t[b - 1]) + 0.5 * step, t_end)
        if far - tb <= st.bloom_max_radius_mm:
            bloom, t_b, r_b, best_mass = True, tb, max(far - tb, 0.0), mass
            mass_b = mass
    # the shaft's axis: across-centroids of the void outside the bloom
    t_shaft_end = (t_b - r_b - 0.5) if bloom else (t_end - 1.0)
    # (within the shaft's band about this line: a line beside it, merged into one component,
    # does not pull the axis over)
    sn = strip[:, narrow]
    cen = (sn * s[None, narrow]).sum(axis=1) / np.maximum(sn.sum(axis=1), 1e-12)
    sel = (t >= t_start) & (t <= t_shaft_end) & (prof > 0.5 * shaft)
    sel &= t >= t_shaft_end - st.tip_shaft_mm  # the part near the tip (a bending needle)
    if sel.sum() * step < 4.0:
        sel = (t >= t_start) & (t <= t_end) & (prof > 0.5 * shaft)
    c_fit = 0.0  # the shaft's bend: cen = a + b·t + c·(t − t_ref)², fitted when long enough
    if sel.sum() >= 3:  # weighted least squares: cen = a + b·t
        ww, tw, cw = prof[sel], t[sel], cen[sel]
        sw = ww.sum()
        tm, cm = (ww * tw).sum() / sw, (ww * cw).sum() / sw
        var = (ww * (tw - tm) ** 2).sum()
        b_fit = float((ww * (tw - tm) * (cw - cm)).sum() / var) if var > 1e-12 else 0.0
        a_fit = float(cm - b_fit * tm)
        if (tw.max() - tw.min()) >= 15.0:
            sq = np.sqrt(ww)
            A = np.stack([np.ones_like(tw), tw - tm, (tw - tm) ** 2], 1) * sq[:, None]
            coef = np.linalg.lstsq(A, cw * sq, rcond=None)[0]
            c_fit = float(coef[2])
            t_ref = tm
    else:
        a_fit, b_fit = 0.0, 0.0
    u2 = u + b_fit * v
    u2 /= np.linalg.norm(u2)
    v2 = np.array([-u2[1], u2[0]])
    p_axis = c + a_fit * v  # on the fitted axis (at t = 0)
    t_tip = t_b if bloom else t_end
    s_tip = a_fit + b_fit * t_tip  # the shaft's across position at the tip
    if c_fit != 0.0:  # a bent shaft's own
        s_tip = float(coef @ np.array([1.0, t_tip - t_ref, (t_tip - t_ref) ** 2]))
        slope = float(coef[1] + 2.0 * coef[2] * (t_tip - t_ref))
        u2 = u + slope * v
        u2 /= np.linalg.norm(u2)
        v2 = np.array([-u2[1], u2[0]])
    bloom_across = 0.0
    if bloom:  # the ball's own across centroid (wide band) about the shaft's line
        near = (t > t_b - 1.0) & (t < t_b + 1.0)
        wb = strip[near]
        s_b = float((wb * s[None, :]).sum() / max(wb.sum(), 1e-12))
        bloom_across = s_b - s_tip
        if abs(bloom_across) <= st.bloom_across_tol_mm:  # bloom and shaft agree: the ball
            s_tip = s_b  # is the tip's most direct evidence (a bending shaft's extrapolation
            # is not); off the shaft by more, the bloom is off the needle and the shaft decides
    tip = c + t_tip * u + s_tip * v
    # the void's end on the shaft's line, whatever the tip's source: the calibrated fallback of a
    # frame whose tip source is not the calibration's (a bloom seen deep, not at the calibration)
    s_end = a_fit + b_fit * t_end
    if c_fit != 0.0:
        s_end = float(coef @ np.array([1.0, t_end - t_ref, (t_end - t_ref) ** 2]))
    out["tip_end_mm"] = c + t_end * u + s_end * v
    out["moved_axis"] = abs(b_fit) > 0.02 or abs(a_fit + b_fit * 0.5 * (t_start + t_end)) > 0.3
    t_mid = 0.5 * (t_start + t_end)
    out["axis"] = (p_axis + t_mid * u + b_fit * t_mid * v, u2, (t_start - t_mid, t_end - t_mid))
    out.update(
        u=u2,
        v=v2,
        tip_mm=tip,
        bloom=bloom,
        bloom_radius_mm=r_b,
        bloom_mass=mass_b,
        bloom_across_mm=bloom_across,
        tip_source="bloom" if bloom else "shaft end",
        length_mm=t_end - t_start,
        cnr=shaft / (2 * half) / prep.sigma,
    )
    # base: from the tip back along the axis, where the tissue signal halves
    tb_ = np.arange(0.0, (t_tip - t_lo) + 60.0, step)
    line = _sample(prep.closed, tip, -u2, v2, sp, tb_, np.zeros(1))[:, 0] / prep.level
    below = np.flatnonzero(line < 0.5)
    if len(below) and below[0] > 0:
        j = int(below[0])
        f0, f1 = line[j - 1], line[j]
        back = float(tb_[j - 1] + step * (f0 - 0.5) / max(f0 - f1, 1e-12))
    else:
        back = float(tb_[-1])
    out["base_mm"] = tip - back * u2
    # continuity along the shaft from the entry: the void starts near the entry
    entry_gap = t_start - (t_tip - back)  # from the entry (along u) to the void's start
    out["entry_gap_mm"] = float(entry_gap)
    shaft_seen = (t_b - r_b if bloom else t_end) - t_start
    if entry_gap > st.max_entry_gap_mm and not (bloom and shaft_seen >= st.min_shaft_mm):
        # a needle tilted out of the slice shows only near its tip, and there its bloom (a
        # ball wider than the shaft is seen farther off the slice); a piece of a track or a
        # row of bubbles has none
        out["reason"] = (
            f"void starts {entry_gap:.0f} mm inside the tissue, and it is not {st.min_shaft_mm:.0f}"
            " mm of shaft ending in a bloom"
        )
        return out
    # tissue on both sides of the shaft
    ts = t[sel] if sel.any() else t[(t >= t_start) & (t <= t_end)]
    if len(ts):
        sf = np.linspace(st.flank_mm[0], st.flank_mm[1], 4)
        sides = []
        for sign in (-1.0, 1.0):
            vals = _sample(prep.sm, p_axis, u, v, sp, ts, sign * sf + 0.0)
            sides.append(vals.max(axis=1) > 0.5 * prep.level)
        share = float(np.mean(sides[0] & sides[1]))
        if share < st.flank_share:
            out["reason"] = f"tissue on both sides along {share:.0%} of it (an edge?)"
            return out
    # what changed since the previous frame through this plane
    if previous is not None and previous.get("moved"):
        prev = previous["darkness"][lo[0] : hi[0], lo[1] : hi[1]].copy()
        lab = prep.labels[lo[0] : hi[0], lo[1] : hi[1]]
        prev[(lab != 0) & ~np.isin(lab, list(keep))] = 0.0  # masked as the field is
        # darkness come or gone along it: the needle's advanced part, or where its tip (and
        # bloom) was before a retraction; a bubble or a track has neither
        now = _sample(field, cl, u, v, sp, t, s[narrow]).sum(axis=1)
        was = _sample(prev, cl, u, v, sp, t, s[narrow]).sum(axis=1)
        prof_new = ndimage.uniform_filter1d(np.abs(now - was) * step, max(1, int(1.0 / step)))
        run = (prof_new > 0.5 * shaft_n) & (t >= t_start - 1.0) & (t <= t_end + 10.0)
        new_mm = max([(b - a) * step for a, b in _runs(run)], default=0.0)  # contiguous
        out["new_mm"] = new_mm
        if new_mm < st.min_new_mm:
            out["reason"] = "static since the last frame through this plane (the hint moved)"
            return out
    out["ok"] = True
    return out


def _to_px(mm, sp):
    return np.asarray(mm, float) / sp


def _decide(cands, sp, hint, artefact: ArtefactCalibration | None, st: FinderSettings, previous):
    """Apply the calibration and the hint; pick, or say none / ambiguous."""
    kept = []
    for cd in cands:
        if not cd.get("ok"):
            continue
        tip = cd["tip_mm"].copy()
        applied = False
        if (
            artefact is not None
            and artefact.tip_source == cd["tip_source"]
            and (cd["tip_source"] == "shaft end" or artefact.blooms)  # not a noise bump's
        ):
            tip = tip - artefact.along_mm * cd["u"] - artefact.across_mm * cd["v"]
            applied = True
        elif artefact is not None and artefact.end_along_mm is not None:
            tip = cd["tip_end_mm"] - artefact.end_along_mm * cd["u"]
            tip = tip - artefact.end_across_mm * cd["v"]
            applied = True
        cd["tip_corrected_mm"], cd["calibrated"] = tip, applied
        if artefact is not None and artefact.calibrated:
            if artefact.blooms:
                if not cd["bloom"]:
                    cd["reason"] = "no bloom at its end (this needle blooms): a track?"
                    continue
                ref_m = artefact.bloom_mass_mm2
                r_m = st.bloom_mass_ratio
                if ref_m and not (ref_m / r_m <= cd["bloom_mass"] <= ref_m * r_m):
                    cd["reason"] = (
                        f"bloom of {cd['bloom_mass']:.1f} mm² darkness, this needle's is "
                        f"{ref_m:.1f}"
                    )
                    continue
                if abs(cd["bloom_radius_mm"] - artefact.bloom_radius_mm) > st.bloom_radius_tol_mm:
                    cd["reason"] = (
                        f"bloom of {cd['bloom_radius_mm']:.1f} mm, this needle's is "
                        f"{artefact.bloom_radius_mm:.1f} mm"
                    )
                    continue
            ref = artefact.shaft_darkness_mm
            if ref and not (ref / st.darkness_ratio <= cd["plateau"] <= ref * st.darkness_ratio):
                cd["reason"] = f"shaft darkness {cd['plateau']:.2f} vs this needle's {ref:.2f}"
                continue
        cost = 0.0
        if hint is not None:
            ht, hb = hint[0] * sp, hint[1] * sp
            hd = ht - hb
            hl = np.linalg.norm(hd)
            if hl > 1e-9:
                hd = hd / hl
                rel = tip - ht
                along = float(rel @ hd)
                across = float(abs(rel[0] * hd[1] - rel[1] * hd[0]))
                angle = float(np.degrees(np.arccos(min(1.0, abs(float(cd["u"] @ hd))))))
                cd.update(hint_along_mm=along, hint_across_mm=across, hint_angle_deg=angle)
                if angle > st.hint_angle_deg:
                    cd["reason"] = f"turned {angle:.0f}° from the hint"
                    continue
                if across > st.hint_across_mm:
                    cd["reason"] = f"tip {across:.1f} mm across the hinted line"
                    continue
                if abs(along) > st.hint_along_mm:
                    cd["reason"] = f"tip {along:+.1f} mm along the hinted needle from its tip"
                    continue
                cost = (
                    (across / st.sd_across_mm) ** 2
                    + (along / st.sd_along_mm) ** 2
                    + (angle / st.sd_angle_deg) ** 2
                )
        else:
            cost = -4.0 / np.log(2.0) * np.log(max(cd["total"], 1e-9))  # ×2 darker: 4 lower
        if cd["bloom"]:
            cost -= st.bloom_bonus
        still = previous is not None and not previous.get("moved")
        if still and previous.get("tip_mm") is not None:
            # the needle stood still: the one found there last time is the needle again
            if np.linalg.norm(tip - previous["tip_mm"]) < 2.5:
                cost -= 2.0 * st.ambiguity_margin
        cd["cost"] = cost
        kept.append(cd)
    if not kept:
        summary = tuple(
            {"tip_px": _to_px(cd["tip_mm"], sp) if "tip_mm" in cd else None, "kept": False,
             "reason": cd.get("reason", ""), "bloom": cd.get("bloom", False)}
            for cd in cands
        )
        if not cands:
            return NeedleFinding("none", "no elongated dark structure", candidates=summary)
        reasons = "; ".join(sorted({cd.get("reason", "") for cd in cands if cd.get("reason")}))
        return NeedleFinding("none", f"no candidate is the needle ({reasons})", candidates=summary)
    # one structure seen along several lines: the longest void (with a bloom) stands for it
    unique = []
    for cd in sorted(kept, key=lambda cd: (not cd["bloom"], -cd["length_mm"])):
        if any(
            (
                np.linalg.norm(cd["tip_mm"] - o["tip_mm"]) < 3.0
                and abs(float(cd["u"] @ o["u"])) > np.cos(np.radians(15.0))
            )
            or (  # contained in a longer one
                _seg_dist(cd["tip_mm"], o["base_mm"], o["tip_mm"]) < 2.5
                and _seg_dist(cd["base_mm"], o["base_mm"], o["tip_mm"]) < 2.5
            )
            for o in unique
        ):
            cd["reason"] = "the same structure as a longer candidate"
            continue
        unique.append(cd)
    kept = sorted(unique, key=lambda cd: cd["cost"])
    summary = tuple(
        {
            "tip_px": _to_px(cd["tip_mm"], sp) if "tip_mm" in cd else None,
            "base_px": _to_px(cd["base_mm"], sp) if "base_mm" in cd else None,
            "kept": any(cd is k for k in kept),
            "reason": cd.get("reason", ""),
            "cost": cd.get("cost"),
            "bloom": cd.get("bloom", False),
        }
        for cd in cands
    )
    if len(kept) > 1 and kept[1]["cost"] - kept[0]["cost"] < st.ambiguity_margin:
        return NeedleFinding(
            "ambiguous",
            f"{len(kept)} candidates fit (costs {kept[0]['cost']:.1f}, {kept[1]['cost']:.1f}): "
            "the needle cannot be told from a distractor",
            candidates=summary,
        )
    best = kept[0]
    best["chosen"] = True
    segment = NeedleSegment(
        tip_px=_to_px(best["tip_corrected_mm"], sp),
        base_px=_to_px(best["base_mm"], sp),
        confidence=float(1.0 - np.exp(-best["cnr"] / 10.0)),
    )
    return NeedleFinding(
        "found",
        f"tip from the {best['tip_source']}"
        + (" (artefact offset applied)" if best["calibrated"] else ""),
        segment,
        best["tip_source"],
        bool(best["bloom"]),
        bool(best["calibrated"]),
        summary,
    )


def _candidates(prep, sp, hint, st, previous):
    """Every candidate analysed twice: the second time along the axis the first one fitted
    (so the lines of one structure agree on its axis, tip and bloom)."""
    comps = _components(prep, sp, st.segmenter) if hint is None else _hint_lines(prep, sp, hint, st)
    out = []
    for comp in comps:
        cd = _analyse(prep, comp, sp, hint, st, previous)
        if "axis" in cd and cd.get("moved_axis", True):
            c, u, (a, b) = cd["axis"]
            cd2 = _analyse(prep, (comp[0], c, u, (a, b), comp[4], None), sp, hint, st, previous)
            cd = cd2 if "axis" in cd2 else cd
        out.append(cd)
    return out


def _find(prep, sp, hint, artefact, st, previous):
    if prep is None:
        return NeedleFinding("none", "no tissue in the frame")
    cands = _candidates(prep, sp, hint, st, previous)
    return _decide(cands, sp, hint, artefact, st, previous)


def find_needle(
    pixels,
    spacing_mm,
    hint=None,
    *,
    artefact: ArtefactCalibration | None = None,
    settings: FinderSettings = FinderSettings(),
    dark_disc=None,
) -> NeedleFinding:
    """The needle in one real-time slice (module docstring), without history.

    Parameters
    ----------
    pixels : (rows, cols) magnitude image.
    spacing_mm : (Δrow, Δcol) mm, or one number.
    hint : optional ``(tip_px, base_px)`` (row, col): the expected needle.
    artefact : this needle's ``ArtefactCalibration`` (None: not calibrated).
    settings : ``FinderSettings``.
    dark_disc : a known dark structure's ``(centre_px, radius_mm, signal)`` in the slice (a
        dark lesion), brought to the tissue's level first (``flatten_dark_disc``); None: none.

    Returns
    -------
    NeedleFinding (``.segment`` is a ``NeedleSegment`` when ``.status == "found"``).
    """
    img, sp = check_frame(pixels, spacing_mm)
    h = check_hint(hint)
    if dark_disc is not None and settings.flatten_dark_disc:
        img = flatten_dark_disc(img, sp, dark_disc)
    return _find(_prepare(img, sp, settings.segmenter), sp, h, artefact, settings, None)


def flatten_dark_disc(img, sp, disc):
    """``img`` with a known dark disc brought to the tissue's level: ``disc`` = ``(centre_px,
    radius_mm, signal)``, a hypo-intense lesion cut by the slice and its signal relative to the
    tissue (``LesionWatch.dark_disc``: from the lesion's own sightings, with the needle's void
    masked), the disc divided by ``signal`` with an edge a pixel soft. A dark lesion as large
    as a bloom, ahead of the shaft, is otherwise the bloom at the void's end, and the tip is
    found at the lesion's far side (the thesis world with the lab's B0-scaled artefact, tuning
    seeds 1000-1029: all 7 procedures aimed at the phantom's dark lesion unverified, tips
    found 2-9 mm ahead of the needle). Inside the lesion the needle's void stays as dark
    against it as against the tissue. ``img`` itself for a ``signal`` of 0.9 or more."""
    try:
        (r0, c0), rad, signal = (
            np.asarray(disc[0], float).reshape(2),
            float(disc[1]),
            float(disc[2]),
        )
    except (TypeError, ValueError, IndexError) as e:
        raise FeedbackError(
            f"dark_disc: expected (centre_px (2,), radius_mm, signal), got {disc!r}"
        ) from e
    if not np.all(np.isfinite([r0, c0, rad, signal])) or rad < 0 or signal <= 0:
        raise FeedbackError(f"dark_disc: a finite centre, radius >= 0, signal > 0; got {disc!r}")
    if signal >= 0.9 or rad == 0:
        return img
    reach = rad + 2.0 * float(np.max(sp))
    lo = np.maximum(np.floor([r0 - reach / sp[0], c0 - reach / sp[1]]).astype(int), 0)
    hi = np.minimum(np.ceil([r0 + reach / sp[0], c0 + reach / sp[1]]).astype(int) + 1,
                    img.shape)  # fmt: skip
    if np.any(hi <= lo):
        return img
    rr = (np.arange(lo[0], hi[0], dtype=float)[:, None] - r0) * sp[0]
    cc = (np.arange(lo[1], hi[1], dtype=float)[None, :] - c0) * sp[1]
    mask = np.clip((rad - np.hypot(rr, cc)) / float(np.max(sp)) + 0.5, 0.0, 1.0)
    out = img.copy()
    out[lo[0] : hi[0], lo[1] : hi[1]] *= (1.0 + (1.0 / signal - 1.0) * mask).astype(img.dtype)
    return out


# --------------------------------------------------------------------------- calibration


def calibrate_artefact(
    pixels,
    spacing_mm,
    true_tip_px,
    hint=None,
    *,
    settings: FinderSettings = FinderSettings(),
) -> ArtefactCalibration:
    """This needle's artefact offset from one frame of it at a known depth in air-free tissue.

    Parameters
    ----------
    pixels, spacing_mm : the frame (e.g. ``frame.pixels``, ``frame.plane.pixel_spacing_mm``).
    true_tip_px : (2,) the physical tip in this frame (row, col) (e.g. the known depth along
        the known needle line, through ``ScanPlane.pixel_from_pcs``).
    hint : optional ``(tip_px, base_px)``; default: the true tip and nothing else known (the
        needle found without a hint).

    Returns
    -------
    ArtefactCalibration: the found tip minus the true one along / across the needle, the tip's
    source, the bloom's radius (0 without a bloom) and the shaft's darkness.

    Raises
    ------
    FeedbackError
        when the needle is not found (or ambiguous) in the calibration frame, or found farther
        than ``max_artefact_offset_mm`` from the true tip.
    """
    img, sp = check_frame(pixels, spacing_mm)
    true_tip = np.asarray(true_tip_px, dtype=float).reshape(2)
    h = check_hint(hint)
    prep = _prepare(img, sp, settings.segmenter)
    if prep is None:
        raise FeedbackError("calibration frame: no tissue in it")
    cands = _candidates(prep, sp, h, settings, None)
    finding = _decide(cands, sp, h, None, settings, None)
    if not finding.found:
        raise FeedbackError(
            f"calibration frame: the needle was not found ({finding.status}: {finding.reason}); "
            "image the needle in air-free tissue, in the slice"
        )
    best = next(cd for cd in cands if cd.get("chosen"))
    d = best["tip_mm"] - true_tip * sp
    d_end = best["tip_end_mm"] - true_tip * sp
    off = float(np.linalg.norm(d))
    if off > settings.max_artefact_offset_mm:
        raise FeedbackError(
            f"calibration frame: the tip found is {off:.1f} mm from where the needle is held "
            f"(more than max_artefact_offset_mm = {settings.max_artefact_offset_mm:g} mm): not "
            "this needle's artefact; image the needle in air-free tissue, in the slice"
        )
    return ArtefactCalibration(
        along_mm=float(d @ best["u"]),
        across_mm=float(d @ best["v"]),
        tip_source=best["tip_source"],
        bloom_radius_mm=float(best["bloom_radius_mm"]) if best["bloom"] else 0.0,
        shaft_darkness_mm=float(best["plateau"]),
        bloom_mass_mm2=float(best["bloom_mass"]) if best["bloom"] else None,
        end_along_mm=float(d_end @ best["u"]),
        end_across_mm=float(d_end @ best["v"]),
    )


def combine_calibrations(calibrations) -> ArtefactCalibration:
    """One ``ArtefactCalibration`` from several frames' (medians; the commonest tip source):
    a single noisy frame's offset carries its own scatter (≈ 0.1–0.3 mm at SNR 6–10)."""
    cals = list(calibrations)
    if not cals:
        raise FeedbackError("calibrations: expected at least one ArtefactCalibration")
    source = collections.Counter(c.tip_source for c in cals).most_common(1)[0][0]
    same = [c for c in cals if c.tip_source == source]

    def med(name, of=same):
        vals = [getattr(c, name) for c in of if getattr(c, name) is not None]
        return float(np.median(vals)) if vals else None

    return ArtefactCalibration(
        along_mm=med("along_mm"),
        across_mm=med("across_mm"),
        tip_source=source,
        bloom_radius_mm=med("bloom_radius_mm"),
        shaft_darkness_mm=med("shaft_darkness_mm"),
        bloom_mass_mm2=med("bloom_mass_mm2"),
        end_along_mm=med("end_along_mm", cals),  # the void's end: every frame has one
        end_across_mm=med("end_across_mm", cals),
    )


# --------------------------------------------------------------------------- the loop's finder


class NeedleFinder:
    """The loop's segmenter with memory: ``finder(frame, hint=...) -> NeedleSegment | None``.

    A drop-in for ``classical_segmenter`` (``frame.pixels``, ``frame.plane`` a ``ScanPlane``).
    It keeps, per plane (two frames are through the same plane when their normals are within
    ``same_plane_deg`` and their offsets along it within ``same_plane_mm``), the last frame's
    darkness map, hint and result, so that a candidate that did not change while the hint moved
    is taken for what it is (a bubble, a track), and a still needle is the one found there
    before. Ambiguous frames give None like frames with no needle; ``counts`` tells them apart
    (``"found"``, ``"none"``, ``"ambiguous"``) and ``last`` is the last ``NeedleFinding``.

    Parameters
    ----------
    artefact : this needle's ``ArtefactCalibration`` (``calibrate_artefact``; None: none).
    settings : ``FinderSettings``.
    """

    #: the loop may pass ``dark_disc`` (``LesionWatch.dark_disc``) with each frame
    takes_dark_disc = True

    #: what it answers depends on the frames it saw before (a resumed session shows it the
    #: replayed ones: ``session.devices.Replayer``)
    remembers_frames = True

    def __init__(
        self,
        artefact: ArtefactCalibration | None = None,
        settings: FinderSettings = FinderSettings(),  # noqa: B008 (frozen)
    ):
        self.artefact = artefact
        self.settings = settings
        self.counts: collections.Counter = collections.Counter()
        self.last: NeedleFinding | None = None
        self._planes: collections.OrderedDict = collections.OrderedDict()
        self._key = 0

    def reset(self) -> None:
        """Forget the planes seen (a new procedure)."""
        self._planes.clear()
        self.counts.clear()
        self.last = None

    def calibrate(self, frame, true_tip_pcs_mm, hint=None) -> ArtefactCalibration:
        """``calibrate_artefact`` on a frame with the true tip in PCS; kept as ``artefact``.
        ``frame`` may be a list of frames of the still needle (then ``hint`` one hint or a
        list): their calibrations are combined (``combine_calibrations``), a frame the finder
        cannot read (no needle, ambiguous) left out, not guessed. Raises ``FeedbackError`` (and
        keeps the artefact it had) when no frame can be read."""
        many = isinstance(frame, (list, tuple))
        frames_ = list(frame) if many else [frame]
        hints = hint if (many and isinstance(hint, list)) else [hint] * len(frames_)
        cals, why = [], None
        for f, h in zip(frames_, hints, strict=True):
            plane: ScanPlane = f.plane
            rc, _ = plane.pixel_from_pcs(np.asarray(true_tip_pcs_mm, float))
            try:
                cals.append(calibrate_artefact(
                    f.pixels, plane.pixel_spacing_mm, rc, h, settings=self.settings
                ))  # fmt: skip
            except FeedbackError as exc:
                why = exc
        if not cals:
            raise why
        self.artefact = cals[0] if len(cals) == 1 else combine_calibrations(cals)
        return self.artefact

    def _same_plane(self, plane: ScanPlane):
        cos = np.cos(np.radians(self.settings.same_plane_deg))
        for key, rec in reversed(self._planes.items()):
            p = rec["plane"]
            if abs(float(p.normal @ plane.normal)) < cos:
                continue
            offset = abs(float((plane.centre_pcs_mm - p.centre_pcs_mm) @ p.normal))
            if offset > self.settings.same_plane_mm:
                continue
            return key, rec
        return None, None

    @staticmethod
    def _warp(rec, plane: ScanPlane):
        """The previous frame's darkness on this frame's pixel grid (through PCS)."""
        src = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]])  # (row, col): origin, +col, +row
        q, _ = rec["plane"].pixel_from_pcs(plane.pcs_from_pixel(src))
        m = np.array(
            [
                [q[1, 1] - q[0, 1], q[2, 1] - q[0, 1], q[0, 1]],
                [q[1, 0] - q[0, 0], q[2, 0] - q[0, 0], q[0, 0]],
            ]
        )
        rows, cols = plane.shape
        return cv2.warpAffine(
            rec["darkness"], m, (cols, rows), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT, borderValue=0.0,
        )

    def find(self, frame, hint=None, dark_disc=None) -> NeedleFinding:
        """The full ``NeedleFinding`` of one frame (and it is remembered for the next);
        ``dark_disc`` a known dark structure's ``(centre_px, radius_mm, signal)`` in it (a dark
        lesion: ``LesionWatch.dark_disc``), brought to the tissue's level first
        (``flatten_dark_disc``)."""
        plane: ScanPlane = frame.plane
        img, sp = check_frame(frame.pixels, plane.pixel_spacing_mm)
        h = check_hint(hint)
        st = self.settings
        if dark_disc is not None and st.flatten_dark_disc:
            img = flatten_dark_disc(img, sp, dark_disc)
        prep = _prepare(img, sp, st.segmenter)
        key, rec = self._same_plane(plane)
        previous = None
        hint_pcs = None if h is None else plane.pcs_from_pixel(h[0])
        if rec is not None and prep is not None:
            moved = (
                hint_pcs is not None
                and rec["hint_pcs"] is not None
                and float(np.linalg.norm(hint_pcs - rec["hint_pcs"])) >= st.min_motion_mm
            )
            tip_prev = None
            if rec["tip_pcs"] is not None:
                rc, _ = plane.pixel_from_pcs(rec["tip_pcs"])
                tip_prev = rc * sp
            previous = {"darkness": self._warp(rec, plane), "moved": moved, "tip_mm": tip_prev}
        finding = _find(prep, sp, h, self.artefact, st, previous)
        if prep is not None:
            if key is None:
                key, self._key = self._key, self._key + 1
            tip_pcs = (
                plane.pcs_from_pixel(finding.segment.tip_px) if finding.found else None
            )
            self._planes[key] = {
                "plane": plane,
                "darkness": prep.darkness,
                "hint_pcs": hint_pcs,
                "tip_pcs": tip_pcs,
            }
            self._planes.move_to_end(key)
            while len(self._planes) > st.history_planes:
                self._planes.popitem(last=False)
        self.counts[finding.status] += 1
        self.last = finding
        return finding

    def __call__(self, frame, hint=None, dark_disc=None) -> NeedleSegment | None:
        """The loop's segmenter call: the needle, or None (no needle, or ambiguous: ``last``)."""
        return self.find(frame, hint, dark_disc).segment
