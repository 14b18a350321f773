"""Needle segmentation in one real-time slice: tip and base (entry into tissue), eq. 24.

A classical segmenter (opencv for the image operations, scipy for sub-pixel sampling), with
fixed settings and no tuning per frame. A titanium needle shows on MRI as a *dark* band where
tissue surrounds it (its susceptibility void) with a bloom at the tip; it is invisible in air.
The steps, all in mm so anisotropic pixels are handled:

1. **Tissue.** Gaussian smoothing (``smooth_sigma_mm``); a grey closing with a disc larger
   than the band (``closing_diameter_mm``) fills the band and gives the local tissue signal
   ``B``; the tissue level is the median of ``B`` above Otsu's threshold; tissue is where
   ``B`` exceeds half of it.
2. **Darkness.** ``D = (B − I) / level`` inside the tissue (a black top-hat, normalised); its
   noise σ from the median absolute deviation over the tissue.
3. **Candidates.** ``D > max(k·σ, min_darkness)``; connected components; each is kept when
   it is elongated (principal length ≥ ``min_length_mm`` and ≥ 1.6 × its width: a short
   band seen slightly off-plane is little more than its Ø 6 mm bloom). With a
   ``hint`` (the expected tip and base from the plan, as the thesis gives its segmenter) only
   components near the hinted line and within ``hint_angle_deg`` of its direction count, and
   the nearest wins; otherwise the one with the largest integrated darkness.
4. **Axis.** Darkness-weighted principal axis of the component; the tip end is the one
   farther from the air (distance transform of the tissue mask) or, with a hint, the hinted
   one.
5. **Tip.** The darkness profile along the axis, integrated across the band: the shaft gives a
   plateau, the bloom a bump. The tip is the centroid of the bump above the plateau (the
   ball's centre: its profile is symmetric about the tip); without a bump, where the profile
   falls to half the plateau.
6. **Base.** From the shaft towards the air, where the tissue signal ``B`` along the axis
   falls to half the tissue level: the entry into tissue.

Returns None when no elongated dark structure is found: no needle, or a needle in air.
Accuracy is measured against the *physical* needle of the twin (``studies.path_execution``),
not against its artefact.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import cv2
import numpy as np
from scipy import ndimage

from .. import frames
from ..errors import FeedbackError
from .scanplane import ScanPlane

__all__ = [
    "NeedleSegment",
    "SegmenterSettings",
    "segment_needle",
    "classical_segmenter",
    "check_frame",
    "check_hint",
    "tissue_background",
    "darkness_map",
    "DarknessMap",
]


@dataclasses.dataclass(frozen=True)
class SegmenterSettings:
    """Fixed settings of the classical segmenter (no per-frame tuning).

    Attributes
    ----------
    smooth_sigma_mm : Gaussian smoothing before everything, mm.
    closing_diameter_mm : disc of the grey closing that fills the needle band, mm (> the band).
    noise_k : candidate threshold in units of the darkness noise σ.
    min_darkness : candidate threshold floor (fraction of the tissue level).
    min_length_mm : shortest dark line that counts as a needle, mm (the thesis starts feedback
        10 mm into tissue).
    min_elongation : principal length over width.
    hint_radius_mm : with a hint, components farther than this from the hinted line are
        ignored, mm.
    hint_angle_deg : with a hint, components turned more than this from it are ignored.
    band_half_width_mm : half width of the strip integrated across the axis for the profile.
    """

    smooth_sigma_mm: float = 0.8
    closing_diameter_mm: float = 11.0
    noise_k: float = 4.0
    min_darkness: float = 0.15
    min_length_mm: float = 6.0
    min_elongation: float = 1.6
    hint_radius_mm: float = 25.0
    hint_angle_deg: float = 30.0
    band_half_width_mm: float = 5.0


@dataclasses.dataclass(frozen=True, eq=False)
class NeedleSegment:
    """A needle found in one slice, in fractional pixels (row, col).

    Attributes
    ----------
    tip_px : (2,) needle tip (row, col).
    base_px : (2,) entry of the needle into tissue (row, col).
    confidence : in [0, 1]: the band's contrast over the noise, 1 − exp(−CNR / 10).
    """

    tip_px: np.ndarray
    base_px: np.ndarray
    confidence: float

    def to_pcs(self, plane: ScanPlane) -> tuple[np.ndarray, np.ndarray]:
        """``(tip_pcs_mm, base_pcs_mm)`` (3,), (3,) through the plane's ``pcs_from_ics``."""
        pts = plane.pcs_from_pixel(np.stack([self.tip_px, self.base_px]))
        return pts[0], pts[1]

    def to_rbf(self, plane: ScanPlane, rbf_from_pcs) -> tuple[np.ndarray, np.ndarray]:
        """``(tip_rbf_mm, base_rbf_mm)`` through the plane and the calibration."""
        tip, base = self.to_pcs(plane)
        t = frames.check_transform(rbf_from_pcs, "rbf_from_pcs")
        return frames.apply(t, tip), frames.apply(t, base)

    def direction_rbf(self, plane: ScanPlane, rbf_from_pcs) -> np.ndarray:
        """(3,) unit needle direction in RBF, eq. 24: o = p_tip − p_base."""
        tip, base = self.to_rbf(plane, rbf_from_pcs)
        d = tip - base
        return d / np.linalg.norm(d)

    @property
    def length_px(self) -> float:
        return float(np.linalg.norm(self.tip_px - self.base_px))


def check_frame(pixels, spacing_mm):
    """``(pixels as float32, (Δrow, Δcol) mm)`` of one slice, or ``FeedbackError`` naming what
    is wrong (not 2D, fewer than 8 × 8 pixels, not finite, a spacing that is not positive)."""
    img = np.asarray(pixels)
    if img.ndim != 2:
        raise FeedbackError(
            f"pixels: expected a 2D slice (rows, columns), got an array of shape {img.shape}; "
            "pass one frame"
        )
    if min(img.shape) < 8:
        raise FeedbackError(f"pixels: expected at least 8 × 8 pixels, got {img.shape}")
    if not np.issubdtype(img.dtype, np.number) or not np.all(np.isfinite(img)):
        raise FeedbackError("pixels: expected finite numbers (no NaN or inf)")
    sp = np.asarray(spacing_mm, dtype=float).reshape(-1)
    if sp.size == 1:
        sp = np.repeat(sp, 2)
    if sp.shape != (2,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise FeedbackError(
            f"spacing_mm: expected a positive (Δrow, Δcol) in mm, got {np.asarray(spacing_mm)!r}"
        )
    return img.astype(np.float32, copy=False), sp


def _ellipse_kernel(diameter_mm, sp):
    ky = max(3, int(2 * round(diameter_mm / sp[0] / 2) + 1))
    kx = max(3, int(2 * round(diameter_mm / sp[1] / 2) + 1))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kx, ky))


def check_hint(hint):
    """``(tip_px, base_px)`` of a hint, each (2,) (row, col), or None without one; a
    malformed or non-finite hint is a ``FeedbackError`` naming it."""
    if hint is None:
        return None
    try:
        tip, base = (np.asarray(h, dtype=float).reshape(2) for h in hint)
    except (TypeError, ValueError) as err:
        raise FeedbackError(
            f"hint: expected (tip_px, base_px), each (row, col); got {hint!r}"
        ) from err
    if not (np.all(np.isfinite(tip)) and np.all(np.isfinite(base))):
        raise FeedbackError(f"hint: expected finite pixels, got {hint!r}")
    return tip, base


def tissue_background(img, sp, settings: SegmenterSettings):
    """Steps 1 of the module docstring: ``(smoothed, closed, tissue level)`` of a checked
    slice (``check_frame``), or None when it holds no tissue: the Gaussian-smoothed image, its
    grey closing with a disc wider than the needle's band (the tissue signal ``B``) and the
    tissue level, the median of ``B`` above Otsu's threshold (8-bit histogram)."""
    st = settings
    sm = cv2.GaussianBlur(
        img, (0, 0), st.smooth_sigma_mm / sp[1], sigmaY=st.smooth_sigma_mm / sp[0]
    )
    closed = cv2.morphologyEx(sm, cv2.MORPH_CLOSE, _ellipse_kernel(st.closing_diameter_mm, sp))
    top = float(np.percentile(closed, 99.5))
    if top <= 0:
        return None
    img8 = np.clip(closed / top * 255.0, 0, 255).astype(np.uint8)
    otsu, _ = cv2.threshold(img8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    fg = img8 > otsu
    if fg.sum() < 16:
        return None
    return sm, closed, float(np.median(closed[fg]))


class DarknessMap(NamedTuple):
    """Steps 1-2 of the module docstring on one slice (``darkness_map``)."""

    smoothed: np.ndarray
    closed: np.ndarray
    level: float
    tissue: np.ndarray
    darkness: np.ndarray
    bias: float
    sigma: float


def darkness_map(img, sp, settings: SegmenterSettings) -> DarknessMap | None:
    """Steps 1-2 of the module docstring (``tissue_background``, then ``D = (B − I) / level``
    inside the tissue, its median and its noise σ from the median absolute deviation), or None
    when the slice holds no tissue."""
    background = tissue_background(img, sp, settings)
    if background is None:
        return None
    sm, closed, level = background
    tissue = closed > 0.5 * level
    darkness = np.where(tissue, (closed - sm) / level, 0.0).astype(np.float32)
    d_t = darkness[tissue]
    bias = float(np.median(d_t))
    sigma = 1.4826 * float(np.median(np.abs(d_t - bias))) + 1e-6
    return DarknessMap(sm, closed, level, tissue, darkness, bias, sigma)


def _profile(field, centre_mm, u, v, sp, t, s):
    """Samples of ``field`` on the grid centre + t·u + s·v (mm), shape (len(t), len(s))."""
    pts = centre_mm + t[:, None, None] * u + s[None, :, None] * v
    coords = np.stack([pts[..., 0] / sp[0], pts[..., 1] / sp[1]])
    return ndimage.map_coordinates(field, coords, order=1, mode="constant", cval=0.0)


def segment_needle(
    pixels,
    spacing_mm,
    *,
    hint=None,
    settings: SegmenterSettings = SegmenterSettings(),
) -> NeedleSegment | None:
    """Tip and base of the needle in one real-time slice, or None when it holds none.

    Parameters
    ----------
    pixels : (rows, cols) magnitude image.
    spacing_mm : (Δrow, Δcol) mm, or one number for square pixels.
    hint : optional ``(tip_px, base_px)``, each (2,) (row, col): the expected needle from the
        plan (FK and the calibration projected into the plane).
    settings : ``SegmenterSettings``.

    Returns
    -------
    NeedleSegment or None

    Raises
    ------
    FeedbackError
        ``pixels`` not 2D or not finite, ``spacing_mm`` not positive, a malformed hint.
    """
    img, sp = check_frame(pixels, spacing_mm)
    hint_tip, hint_base = check_hint(hint) or (None, None)
    st = settings
    dark = darkness_map(img, sp, st)
    if dark is None:
        return None
    sm, closed, level, tissue, darkness, _, sigma = dark
    thr = max(st.noise_k * sigma, st.min_darkness)
    cand = (darkness > thr).astype(np.uint8)
    n, labels = cv2.connectedComponents(cand, connectivity=8)
    if n <= 1:
        return None
    rr, cc = np.nonzero(labels > 0)
    lab = labels[rr, cc]
    order = np.argsort(lab, kind="stable")
    rr, cc, lab = rr[order], cc[order], lab[order]
    starts = np.searchsorted(lab, np.arange(1, n + 1))
    if hint_tip is not None:
        h_base_mm, h_tip_mm = hint_base * sp, hint_tip * sp
        h_dir = h_tip_mm - h_base_mm
        h_len = np.linalg.norm(h_dir)
        h_dir = h_dir / h_len if h_len > 1e-9 else None
    best, best_score = None, -np.inf
    min_px = max(4, int(st.min_length_mm / sp.max()))
    for k in range(1, n):
        a, b = starts[k - 1], starts[k]
        if b - a < min_px:  # small, or dropped by the hysteresis
            continue
        pts = np.stack([rr[a:b] * sp[0], cc[a:b] * sp[1]], axis=1).astype(float)
        w = darkness[rr[a:b], cc[a:b]].astype(float)
        c = (w[:, None] * pts).sum(0) / w.sum()
        cov = np.cov((pts - c).T, aweights=w)
        evals, evecs = np.linalg.eigh(cov)
        u = evecs[:, 1]
        proj = (pts - c) @ u
        length = float(proj.max() - proj.min()) + sp.min()
        width = 4.0 * np.sqrt(max(evals[0], 0.0)) + sp.min()
        if length < st.min_length_mm or length < st.min_elongation * width:
            continue
        score = float(w.sum())
        if hint_tip is not None and h_dir is not None:
            rel = c - h_base_mm
            dist = abs(rel[0] * h_dir[1] - rel[1] * h_dir[0])
            angle = np.degrees(np.arccos(min(1.0, abs(float(u @ h_dir)))))
            if dist > st.hint_radius_mm or angle > st.hint_angle_deg:
                continue
            score = score / (1.0 + dist)
        if score > best_score:
            best, best_score = (c, u, proj, w), score
    if best is None:
        return None
    c, u, proj, w = best
    v = np.array([-u[1], u[0]])
    # orientation: tip end away from the air, or towards the hinted tip
    t_lo, t_hi = float(proj.min()), float(proj.max())
    if hint_tip is not None and h_dir is not None:
        if u @ h_dir < 0:
            u, t_lo, t_hi = -u, -t_hi, -t_lo
    else:
        depth = cv2.distanceTransform(tissue.astype(np.uint8), cv2.DIST_L2, 3)
        ends = np.stack([c + t_lo * u, c + t_hi * u]) / sp
        d_ends = ndimage.map_coordinates(depth, ends.T, order=1)
        if d_ends[0] > d_ends[1]:
            u, t_lo, t_hi = -u, -t_hi, -t_lo
    v = np.array([-u[1], u[0]])
    step = 0.25 * float(sp.min())
    margin = st.band_half_width_mm + 4.0
    t = np.arange(t_lo - margin, t_hi + margin, step)
    s = np.arange(-st.band_half_width_mm, st.band_half_width_mm + 1e-9, step)
    prof = np.clip(_profile(darkness, c, u, v, sp, t, s), 0.0, None).sum(axis=1) * step
    # re-centre the axis across the band (darkness-weighted offset along v)
    inner = (t > t_lo) & (t < t_hi)
    shaft = float(np.median(prof[inner])) if inner.any() else float(prof.max())
    if shaft <= 0:
        return None
    # tip: the last point of the profile above half the plateau, then the bloom's centroid
    above = np.flatnonzero(prof > 0.5 * shaft)
    i_end = int(above[-1])
    t_end = float(t[i_end])
    if i_end + 1 < len(t):  # sub-sample crossing
        p0, p1 = prof[i_end], prof[i_end + 1]
        t_end += step * (p0 - 0.5 * shaft) / max(p0 - p1, 1e-12)
    excess = np.clip(prof - shaft, 0.0, None)
    window = (t > t_end - 4.0 * st.band_half_width_mm) & (t <= t_end + step)
    bump = excess * window
    # a bloom is a bump worth at least 1 mm of the plateau
    if bump.sum() * step > 1.0 * shaft:
        # the top half of the bump: there the ball alone sets the profile, symmetric about
        # its centre (lower down, the shaft adds to the base side only)
        top = np.where(bump > 0.5 * bump.max(), bump - 0.5 * bump.max(), 0.0)
        t_tip = float((top * t).sum() / top.sum())
    else:
        t_tip = t_end
    # base: along the axis from the shaft towards the air, where the tissue signal halves
    tb = np.arange(t_tip, t_lo - 60.0, -step)
    tissue_line = _profile(closed, c, u, v, sp, tb, np.zeros(1))[:, 0] / level
    below = np.flatnonzero(tissue_line < 0.5)
    if len(below):
        j = int(below[0])
        f0, f1 = tissue_line[j - 1], tissue_line[j]
        t_base = float(tb[j - 1] - step * (f0 - 0.5) / max(f0 - f1, 1e-12))
    else:
        t_base = float(tb[-1])
    cnr = shaft / (2 * st.band_half_width_mm) / sigma
    tip_mm, base_mm = c + t_tip * u, c + t_base * u
    return NeedleSegment(
        tip_px=tip_mm / sp,
        base_px=base_mm / sp,
        confidence=float(1.0 - np.exp(-cnr / 10.0)),
    )


def classical_segmenter(frame, hint=None) -> NeedleSegment | None:
    """``segment_needle`` over a real-time frame (its pixels and its plane's spacing), with the
    hint: the closed loop's segmenter call (``procedure.intraop``); the segmentation service's
    client fits behind the same call."""
    return segment_needle(frame.pixels, frame.plane.pixel_spacing_mm, hint=hint)
