"""The lesion in the live frames: found in each real-time slice, filtered, aimed at (issue 19.3).

Thesis IV (last paragraphs): segmentation during insertion also gives the lesion's position,
"possibly dealing with movement of the lesion due to deformation and compression of the
breast". The slices the loop already takes through the needle show the lesion ahead of the tip
(and around it at the target): in the twin a sphere of signal ``Lesions.signals`` (1.25, 0.7,
1.12 of the PVC's 1: brighter or darker), in the lab the contrast-enhanced lesion of the
planning scan.

``find_lesion`` (one slice)
---------------------------
A sphere of radius ``r`` cut by a slice at distance ``h`` from its centre shows a disc of
radius ``ρ = sqrt(r² − h²)`` centred on the centre's projection into the plane. The steps, in mm:

1. **Window** about the expected position's projection (``expected_pcs_mm``), half-size
   ``r + search_radius_mm + ring``; the tissue level ``B`` is the window's median.
2. **Void mask.** Pixels darker than ``void_level · B`` after a light smoothing (the needle's
   void and bloom, air bubbles, air outside the breast), dilated by ``void_margin_mm`` (the
   void's soft edge), plus, when given, every pixel within ``needle_clearance_mm`` of the
   needle's segment in the frame (``needle_px``). Masked pixels are left out, not filled in.
3. **Detection.** Mask-aware means over a disc (``0.8 r``) and a ring about it (normalised
   convolution, opencv); the contrast over its noise at every pixel within
   ``search_radius_mm`` of the expected position; the best of the requested ``polarity``.
4. **Fit.** ``I = b + a · Φ((ρ − |x − c|) / s)`` (a disc blurred by the point spread ``s``) by
   Levenberg-Marquardt over the unmasked pixels about the detection, with Huber weights
   (a faded void, a bubble's rim, a partial-volume edge weigh little): the centre ``c``
   (sub-pixel), ``ρ``, the contrast ``a`` and the level ``b``; the centre's 2 × 2 covariance
   from ``σ² (Jᵀ W J)⁻¹`` (floored at ``min_sd_mm``).
5. **Checks**, each a named reason when it fails (``search_lesion`` gives it; ``find_lesion``
   returns None): the contrast below ``min_cnr`` times its SD, the disc smaller than
   ``min_radius_fraction · r`` (the slice grazes the sphere: its centre is ill-defined),
   larger than ``r + radius_tolerance_mm`` (not this lesion), less than ``min_visible`` of
   it unmasked, the centre beyond the search radius, the window outside the frame or out of
   tissue.

**What a slice measures.** The in-plane centre (2 coordinates, in the plane's read and phase
axes). ``ρ`` also says ``|h| = sqrt(r² − ρ²)``, but not its sign, and poorly near ``h = 0``
(``dh/dρ = −ρ/h``); the sighting reports it (``offset_mm``, ``offset_sd_mm``) and the tracker
does not use it as a measurement: across the slice the estimate is what the prior and the
other slice orientations say (issue 19.2: a slice measures only in its plane). The twin
renders the tissue at the slice's mid-plane (no averaging over the slab), so ρ is exactly
``sqrt(r² − h²)`` there; a scanner's slab averages the sphere over its thickness and makes the
disc's edge softer and ρ a little larger, which the fitted edge width absorbs in part.

``LesionTracker`` (over slices)
-------------------------------
A 3-state Kalman filter on filterpy (as ``NeedleTracker``): the lesion's centre in RBF, mm.

* prior: the planned target with ``prior_sd_mm`` per axis (the pick's scatter, the table
  shift, the lesion's expected motion);
* predict: a random walk, ``Q = (drift_variance_mm2 + advance_variance_mm2_per_mm · |advance|)
  I`` (the lesion moves with the deformation the needle's advance causes, little otherwise);
* update, one per sighting: ``z = H c_found`` with ``H`` (2, 3) the slice's read and phase in
  RBF (through the calibration's rotation), ``R`` the sighting's 2 × 2 covariance: only the
  in-plane components move, the across-slice one keeps its variance;
* gate: ``d² = vᵀ S⁻¹ v`` above the χ²₂ quantile (``gate_probability``) rejects the sighting;
  ``reacquire_after`` consecutive rejections that agree with one another (the lesion really
  moved further than P allowed) re-open the filter: P grows by the prior's covariance and the
  last sighting is used (action ``"reacquired"``);
* history in filterpy's ``Saver``; ``estimate``, ``P``, ``displacement_mm`` from the plan.

``aim_target(setup_target, tracker)`` is the target the loop's decisions should use instead of
the fixed ``setup.target_tip``: the planned tip moved by the lesion's measured displacement
(only once a sighting has been used; clipped to ``max_shift_mm``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal

import cv2
import numpy as np
from filterpy.common import Saver
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update
from scipy.special import ndtr
from scipy.stats import chi2

from .. import frames
from ..errors import FeedbackError
from .scanplane import ScanPlane

__all__ = [
    "LesionSettings",
    "LesionSighting",
    "LesionSearch",
    "LesionTrackerSettings",
    "LesionUpdate",
    "LesionTracker",
    "find_lesion",
    "search_lesion",
    "aim_target",
    "LesionSpec",
    "LesionWatch",
    "REASONS",
]

#: why ``search_lesion`` found no lesion (``LesionSearch.reason``)
REASONS = {
    "outside_frame": "the expected position's window lies outside the frame",
    "no_tissue": "too little tissue about the expected position (air, or all masked)",
    "not_found": "no disc of the lesion's contrast above the noise near the expected position",
    "too_small": "the disc is too small: the slice grazes the lesion, its centre is ill-defined",
    "too_large": "the disc is larger than the lesion: not this lesion (or a wrong radius)",
    "occluded": "too little of the disc is unmasked (the needle's void or a bubble over it)",
    "too_far": "the fitted centre lies beyond the search radius",
    "no_fit": "the disc fit did not converge",
}



@dataclasses.dataclass(frozen=True)
class LesionSettings:
    """Fixed settings of ``find_lesion`` (no per-frame tuning).

    Attributes
    ----------
    search_radius_mm : how far from the expected position (in-plane) the centre is searched.
    ring_mm : width of the background ring about the disc (detection and fit), mm.
    void_level : pixels below this fraction of the tissue level are void, bubble or air.
    void_margin_mm : the void mask is dilated by this much (the void's soft edge), mm.
    needle_clearance_mm : with ``needle_px``, pixels this close to the needle's segment are
        left out (the void's half width 1.5 mm, the bloom 3 mm, plus a margin), mm.
    smooth_sigma_mm : smoothing for the void mask and the detection only (the fit uses the
        raw pixels), mm.
    edge_sigma_mm : the disc edge's blur ``s`` in the fit (the twin's PSF 0.6 px ≈ 0.7 mm), mm.
    min_cnr : the disc's significance (``LesionSighting.cnr``, a √Δχ² over "tissue only")
        must exceed this.
    min_radius_fraction : the disc must be at least this fraction of ``r``.
    radius_tolerance_mm : the disc may exceed ``r`` by this much.
    min_visible : fraction of the fitted disc that must be unmasked.
    min_sd_mm : floor of the centre's SD per axis (model error: pixels, partial volume), mm.
    huber_k : Huber threshold of the fit's weights, in residual SDs.
    max_iterations : Levenberg-Marquardt iterations.
    """

    search_radius_mm: float = 8.0
    ring_mm: float = 4.0
    void_level: float = 0.5
    void_margin_mm: float = 1.2
    needle_clearance_mm: float = 2.5
    smooth_sigma_mm: float = 0.8
    edge_sigma_mm: float = 0.8
    min_cnr: float = 5.0
    min_radius_fraction: float = 0.35
    radius_tolerance_mm: float = 1.5
    min_visible: float = 0.3
    min_sd_mm: float = 0.15
    huber_k: float = 2.0
    max_iterations: int = 20

    def __post_init__(self):
        for name in (
            "search_radius_mm",
            "ring_mm",
            "void_level",
            "smooth_sigma_mm",
            "edge_sigma_mm",
            "min_cnr",
            "huber_k",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise FeedbackError(f"LesionSettings.{name}: expected a number > 0, got {v!r}")
        for name in ("void_margin_mm", "needle_clearance_mm", "radius_tolerance_mm", "min_sd_mm"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise FeedbackError(f"LesionSettings.{name}: expected a number ≥ 0, got {v!r}")
        for name in ("min_radius_fraction", "min_visible"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v < 1.0):
                raise FeedbackError(f"LesionSettings.{name}: expected a fraction in [0, 1), {v!r}")
        if not (isinstance(self.max_iterations, int) and self.max_iterations >= 1):
            raise FeedbackError(
                f"LesionSettings.max_iterations: expected an integer ≥ 1, {self.max_iterations!r}"
            )


@dataclasses.dataclass(frozen=True, eq=False)
class LesionSighting:
    """The lesion found in one slice: what the slice measures of it.

    Attributes
    ----------
    centre_pcs_mm : (3,) the disc's centre, PCS mm: the lesion centre's projection into the
        plane (the plane's ``pcs_from_pixel``).
    centre_px : (2,) the same as a fractional pixel (row, col).
    cov_mm2 : (2, 2) covariance of the centre along the plane's (read, phase), mm².
    radius_mm : the disc's fitted radius ρ, mm; ``radius_sd_mm`` its SD.
    offset_mm : ``|h| = sqrt(r² − ρ²)``, the centre's distance from the plane (sign unknown;
        reported, not used by the tracker), mm; ``offset_sd_mm`` its SD (capped at r).
    contrast : the disc's signal over the tissue's minus 1 (+0.25: 25 % brighter).
    cnr : the disc's significance: ``sqrt(2 Δ)/σ`` with Δ the Huber loss the disc removes
        from "tissue only" and σ the pixels' noise (a √Δχ² of the detection).
    visible : the fraction of the disc that was unmasked.
    plane : the ``ScanPlane`` it was measured in (the frame's reported plane).
    """

    centre_pcs_mm: np.ndarray
    centre_px: np.ndarray
    cov_mm2: np.ndarray
    radius_mm: float
    radius_sd_mm: float
    offset_mm: float
    offset_sd_mm: float
    contrast: float
    cnr: float
    visible: float
    plane: ScanPlane

    @property
    def sd_mm(self) -> np.ndarray:
        """(2,) SD of the centre along (read, phase), mm."""
        return np.sqrt(np.diag(self.cov_mm2))

    def axes_rbf(self, rbf_from_pcs) -> np.ndarray:
        """(2, 3): the plane's read and phase in RBF (unit rows) through the calibration."""
        t = frames.check_transform(rbf_from_pcs, "rbf_from_pcs")
        p = self.plane
        return np.stack([frames.apply_direction(t, p.read), frames.apply_direction(t, p.phase)])

    def to_rbf(self, rbf_from_pcs) -> np.ndarray:
        """(3,) the in-plane centre in RBF mm (its across-slice coordinate is the plane's own)."""
        t = frames.check_transform(rbf_from_pcs, "rbf_from_pcs")
        return frames.apply(t, self.centre_pcs_mm)

    def measurement(self, rbf_from_pcs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(z, H, R)``: the in-plane measurement of the centre ``x`` (RBF mm): ``z = H c``
        (2,) with ``H`` (2, 3) the slice's read and phase in RBF, ``R`` (2, 2) mm²; the
        slice says nothing along its normal."""
        H = self.axes_rbf(rbf_from_pcs)
        return H @ self.to_rbf(rbf_from_pcs), H, np.array(self.cov_mm2, dtype=float)


@dataclasses.dataclass(frozen=True, eq=False)
class LesionSearch:
    """What ``search_lesion`` did in one slice.

    Attributes
    ----------
    sighting : the ``LesionSighting`` or None.
    reason : None when found, else a key of ``REASONS``.
    detail : one sentence for a log.
    expected_px : (2,) the expected position's projection (row, col).
    expected_offset_mm : its distance from the plane along the normal, mm.
    """

    sighting: LesionSighting | None
    reason: str | None
    detail: str
    expected_px: np.ndarray
    expected_offset_mm: float

    @property
    def found(self) -> bool:
        return self.sighting is not None


@functools.lru_cache(maxsize=64)
def _disc_kernels(r_in_px: tuple, r_out_px: tuple, ring_px: tuple):
    """(inner disc, ring) float32 kernels for radii in px per axis (row, col)."""
    hr = int(math.ceil(r_out_px[0] + ring_px[0]))
    hc = int(math.ceil(r_out_px[1] + ring_px[1]))
    rr, cc = np.mgrid[-hr : hr + 1, -hc : hc + 1].astype(float)
    d_in = np.hypot(rr / r_in_px[0], cc / r_in_px[1])
    d_out = np.hypot(rr / r_out_px[0], cc / r_out_px[1])
    d_ring = np.hypot(rr / (r_out_px[0] + ring_px[0]), cc / (r_out_px[1] + ring_px[1]))
    inner = (d_in <= 1.0).astype(np.float32)
    ring = ((d_out > 1.0) & (d_ring <= 1.0)).astype(np.float32)
    return inner, ring


_normal_cdf = ndtr


def _fit_disc(y, pos, theta, s, noise, huber_k, iterations):
    """Levenberg-Marquardt with Huber weights of ``y = b + a Φ((ρ − |pos − c|)/s)``.

    ``pos`` (n, 2) mm, ``theta = (c_r, c_c, ρ, a, b)``, ``noise`` the pixels' SD (the Huber
    scale). Returns (theta, covariance (5, 5), residual SD) or None when it fails."""
    theta = np.array(theta, dtype=float)
    lam = 1e-3
    scale = huber_k * noise

    def model(t):
        dr, dc = pos[:, 0] - t[0], pos[:, 1] - t[1]
        d = np.sqrt(dr * dr + dc * dc) + 1e-9
        u = (t[2] - d) / s
        phi = _normal_cdf(u)
        return dr, dc, d, u, phi, t[4] + t[3] * phi

    def jac(t, dr, dc, d, u):
        g = np.exp(-0.5 * u * u) / math.sqrt(2 * math.pi) / s * t[3]
        return np.stack([g * dr / d, g * dc / d, g, _normal_cdf(u), np.ones_like(u)], axis=1)

    dr, dc, d, u, phi, m = model(theta)
    r = y - m
    w = np.ones(len(y))
    for _ in range(iterations):
        a = np.abs(r) / scale
        w = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
        J = jac(theta, dr, dc, d, u)
        JW = J * w[:, None]
        A = J.T @ JW
        g = JW.T @ r
        cost = float(np.sum(w * r * r))
        improved = False
        for _ in range(8):
            try:
                step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            except np.linalg.LinAlgError:
                return None
            t_new = theta + step
            t_new[2] = max(t_new[2], 0.3)
            dr2, dc2, d2, u2, phi2, m2 = model(t_new)
            r2 = y - m2
            if float(np.sum(w * r2 * r2)) < cost:
                theta, dr, dc, d, u, r = t_new, dr2, dc2, d2, u2, r2
                lam = max(lam / 3.0, 1e-7)
                improved = True
                break
            lam *= 4.0
        if not improved or float(np.max(np.abs(step[:3]))) < 3e-3:
            break
    J = jac(theta, dr, dc, d, u)
    A = J.T @ (J * w[:, None])
    try:
        cov = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return None
    resid_sd = math.sqrt(float(np.sum(w * r * r)) / max(float(np.sum(w)) - 5.0, 1.0))
    # the detection's significance: the Huber loss of "tissue only" (b alone) over the disc's
    r0 = y - float(np.median(y))
    r0 = r0 - float(np.mean(np.clip(r0, -scale, scale)))
    gain = float(np.sum(_huber(r0, scale)) - np.sum(_huber(r, scale)))
    significance = math.sqrt(max(2.0 * gain, 0.0)) / noise
    return theta, cov * resid_sd**2, resid_sd, significance


def _huber(r, k):
    a = np.abs(r)
    return np.where(a <= k, 0.5 * r * r, k * a - 0.5 * k * k)


def _check_search(pixels, plane, expected_pcs_mm, radius_mm, polarity, needle_px, settings):
    img = np.asarray(pixels)
    if img.ndim != 2:
        raise FeedbackError(f"pixels: expected a 2D slice (rows, columns), got shape {img.shape}")
    if not isinstance(plane, ScanPlane):
        raise FeedbackError(f"plane: expected a ScanPlane, got {type(plane).__name__}")
    if tuple(img.shape) != tuple(plane.shape):
        raise FeedbackError(f"pixels: shape {img.shape} differs from the plane's {plane.shape}")
    e = np.asarray(expected_pcs_mm, dtype=float)
    if e.shape != (3,) or not np.all(np.isfinite(e)):
        raise FeedbackError(f"expected_pcs_mm: expected one PCS point (3,), got {e.shape}")
    if not (isinstance(radius_mm, int | float) and math.isfinite(radius_mm) and radius_mm > 0):
        raise FeedbackError(f"radius_mm: expected the lesion's radius > 0 mm, got {radius_mm!r}")
    if needle_px is not None:
        try:
            pts = np.asarray([np.asarray(p, dtype=float) for p in needle_px], dtype=float)
        except (TypeError, ValueError):
            pts = np.zeros(0)
        if pts.shape != (2, 2) or not np.all(np.isfinite(pts)):
            raise FeedbackError(
                "needle_px: expected (tip_px, base_px), two fractional pixels (row, col), or "
                f"None; got {needle_px!r}"
            )
    if polarity not in ("bright", "dark", "either"):
        raise FeedbackError(f"polarity: expected 'bright', 'dark' or 'either', got {polarity!r}")
    if not isinstance(settings, LesionSettings):
        raise FeedbackError(f"settings: expected LesionSettings, got {type(settings).__name__}")
    return img, e


def search_lesion(
    pixels,
    plane: ScanPlane,
    expected_pcs_mm,
    radius_mm: float,
    *,
    polarity: Literal["bright", "dark", "either"] = "either",
    needle_px=None,
    settings: LesionSettings = LesionSettings(),  # noqa: B008 (frozen, immutable)
    check: bool = True,
) -> LesionSearch:
    """The lesion in one real-time slice near its expected position, or why not (module doc).

    Parameters
    ----------
    pixels : (rows, cols) magnitude image (tissue ≈ 1 or any scale).
    plane : the slice the frame was acquired at, as the scanner reports it.
    expected_pcs_mm : (3,) where the lesion's centre is expected, PCS mm (the tracker's
        estimate through the inverse calibration).
    radius_mm : the lesion's radius, mm (from the planning scan).
    polarity : "bright" (contrast-enhanced: brighter than the tissue), "dark", or "either".
    needle_px : optional ``(tip_px, base_px)`` (2,), (2,) of the needle in this frame (the
        segmenter's or the loop's hint): pixels near it are left out of the search and the fit.
    settings : ``LesionSettings``.
    check : validate the inputs (False in hot loops that did).

    Returns
    -------
    LesionSearch
    """
    if check:
        img, exp = _check_search(
            pixels, plane, expected_pcs_mm, radius_mm, polarity, needle_px, settings
        )
    else:
        img, exp = np.asarray(pixels), np.asarray(expected_pcs_mm, dtype=float)
    cfg = settings
    r = float(radius_mm)
    sp = np.asarray(plane.pixel_spacing_mm, dtype=float)
    rc0, off0 = plane.pixel_from_pcs(exp)
    off0 = float(off0)

    def fail(reason, detail=""):
        text = REASONS[reason] + (f" ({detail})" if detail else "")
        return LesionSearch(None, reason, text, rc0, off0)

    half_mm = r + cfg.search_radius_mm + cfg.ring_mm + 1.0
    half = np.ceil(half_mm / sp).astype(int)
    lo = np.floor(rc0).astype(int) - half
    hi = np.floor(rc0).astype(int) + half + 1
    rows, cols = img.shape
    lo_c, hi_c = np.maximum(lo, 0), np.minimum(hi, [rows, cols])
    if np.any(hi_c - lo_c < 2 * np.ceil(r / sp)):
        return fail("outside_frame", f"expected at pixel {np.round(rc0, 1).tolist()}")
    win = np.ascontiguousarray(img[lo_c[0] : hi_c[0], lo_c[1] : hi_c[1]], dtype=np.float32)

    # 2. the void mask: void, bloom, bubbles, air; the needle's segment when given
    sig_px = cfg.smooth_sigma_mm / sp
    smooth = cv2.GaussianBlur(win, (0, 0), sigmaX=float(sig_px[1]), sigmaY=float(sig_px[0]))
    level = float(np.median(smooth))
    if not level > 0:
        return fail("no_tissue", "the window's median signal is 0")
    dark = (smooth < cfg.void_level * level).astype(np.uint8)
    if cfg.void_margin_mm > 0:
        m = np.maximum(np.round(cfg.void_margin_mm / sp).astype(int), 1)
        size = (2 * int(m[1]) + 1, 2 * int(m[0]) + 1)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, size)
        dark = cv2.dilate(dark, kernel)
    valid = dark == 0
    grid_r = (np.arange(lo_c[0], hi_c[0], dtype=float) * sp[0])[:, None]
    grid_c = (np.arange(lo_c[1], hi_c[1], dtype=float) * sp[1])[None, :]
    if needle_px is not None:
        tip, base = (np.asarray(p, dtype=float).reshape(2) * sp for p in needle_px)
        seg = tip - base
        L2 = float(seg @ seg)
        t = ((grid_r - base[0]) * seg[0] + (grid_c - base[1]) * seg[1]) / max(L2, 1e-12)
        t = np.clip(t, 0.0, 1.0)
        dist = np.hypot(grid_r - (base[0] + t * seg[0]), grid_c - (base[1] + t * seg[1]))
        valid &= dist > cfg.needle_clearance_mm
    # the noise of the raw pixels, robustly: the MAD of neighbours' differences
    raw_valid = win[valid]
    lap = np.diff(win, axis=1)[valid[:, 1:] & valid[:, :-1]]
    if lap.size < 10:
        return fail("no_tissue", "all of the window is masked")
    noise = 1.4826 * float(np.median(np.abs(lap - np.median(lap)))) / math.sqrt(2.0) + 1e-9
    if level < 3.0 * noise:
        return fail("no_tissue", f"median {level:.3g}, {level / noise:.1f} × the noise")
    if valid.mean() < 0.2:
        return fail("no_tissue", f"{valid.mean():.0%} of the window is tissue")

    # 3. detection: mask-aware means over a disc and a ring about it
    r_in = 0.8 * r
    inner, ring = _disc_kernels(
        tuple(r_in / sp), tuple((r + 1.0) / sp), tuple(cfg.ring_mm / sp)
    )
    vf = valid.astype(np.float32)
    both = cv2.merge([vf, smooth * vf])  # (count, sum) as two channels: one pass per kernel
    n_in, s_in = cv2.split(cv2.filter2D(both, -1, inner, borderType=cv2.BORDER_CONSTANT))
    n_out, s_out = cv2.split(cv2.filter2D(both, -1, ring, borderType=cv2.BORDER_CONSTANT))
    ok = (n_in > cfg.min_visible * inner.sum()) & (n_out > 0.3 * ring.sum())
    diff = s_in / np.maximum(n_in, 1.0) - s_out / np.maximum(n_out, 1.0)
    score = diff / (noise * np.sqrt(1.0 / np.maximum(n_in, 1.0) + 1.0 / np.maximum(n_out, 1.0)))
    near = np.hypot(grid_r - rc0[0] * sp[0], grid_c - rc0[1] * sp[1]) <= cfg.search_radius_mm
    ok &= near
    if polarity == "bright":
        signed = score
    elif polarity == "dark":
        signed = -score
    else:
        signed = np.abs(score)
    signed = np.where(ok, signed, -np.inf)
    best = int(np.argmax(signed))
    if not np.isfinite(signed.flat[best]) or signed.flat[best] < 0.5 * cfg.min_cnr:
        top = float(signed.flat[best]) if np.isfinite(signed.flat[best]) else float("nan")
        return fail("not_found", f"best detection score {top:.1f}")
    br, bc = np.unravel_index(best, signed.shape)
    start = np.array([grid_r[br, 0], grid_c[0, bc]])
    a0 = float(diff[br, bc])

    # 4. the fit over the unmasked pixels about the detection
    fit_r = r + cfg.ring_mm
    dist0 = np.hypot(grid_r - start[0], grid_c - start[1])
    use = valid & (dist0 <= fit_r)
    if use.sum() < 12:
        return fail("no_tissue", f"{int(use.sum())} unmasked pixels about the detection")
    pos = np.stack(np.broadcast_arrays(grid_r, grid_c), axis=-1)[use]
    y = win[use].astype(float)
    b0 = float(np.median(raw_valid))
    fit = _fit_disc(
        y, pos, (start[0], start[1], 0.9 * r, a0, b0 - 0.0), cfg.edge_sigma_mm, noise, cfg.huber_k,
        cfg.max_iterations,
    )  # fmt: skip
    if fit is None:
        return fail("no_fit")
    theta, cov, resid_sd, significance = fit
    c_r, c_c, rho, a, b = theta
    if not np.all(np.isfinite(theta)) or not np.all(np.isfinite(cov)) or b <= 0:
        return fail("no_fit", "non-finite parameters")
    cnr = significance
    sign_ok = polarity == "either" or (a > 0) == (polarity == "bright")
    if cnr < cfg.min_cnr or not sign_ok:
        return fail("not_found", f"contrast {a / b:+.2f}, significance {cnr:.1f}")
    if rho < cfg.min_radius_fraction * r:
        return fail("too_small", f"ρ = {rho:.1f} mm of r = {r:.1f} mm")
    if rho > r + cfg.radius_tolerance_mm:
        return fail("too_large", f"ρ = {rho:.1f} mm for r = {r:.1f} mm")
    centre_rel = np.array([c_r, c_c])
    if np.hypot(*(centre_rel - rc0 * sp)) > cfg.search_radius_mm + 1.0:
        return fail("too_far", f"{np.hypot(*(centre_rel - rc0 * sp)):.1f} mm from the expected")
    in_disc = np.hypot(grid_r - c_r, grid_c - c_c) <= rho
    n_disc = int(in_disc.sum())
    visible = float((in_disc & valid).sum()) / max(n_disc, 1)
    if visible < cfg.min_visible:
        return fail("occluded", f"{visible:.0%} of the disc visible")

    # 5. the sighting: pixel (row, col) -> PCS; the covariance in (read, phase) = (col, row)
    centre_px = centre_rel / sp
    c2 = cov[:2, :2][::-1, ::-1]  # (row, col) -> (col, row) = (read, phase)
    c2 = 0.5 * (c2 + c2.T) + cfg.min_sd_mm**2 * np.eye(2)
    rho_sd = math.sqrt(max(cov[2, 2], 0.0))
    h = math.sqrt(max(r * r - rho * rho, 0.0))
    h_sd = min(r, rho * rho_sd / h) if h > 1e-6 else min(r, math.sqrt(2.0 * r * rho_sd))
    sighting = LesionSighting(
        centre_pcs_mm=plane.pcs_from_pixel(centre_px),
        centre_px=centre_px,
        cov_mm2=c2,
        radius_mm=float(rho),
        radius_sd_mm=rho_sd,
        offset_mm=h,
        offset_sd_mm=float(h_sd),
        contrast=float(a / b),
        cnr=float(cnr),
        visible=visible,
        plane=plane,
    )
    return LesionSearch(sighting, None, f"found at {cnr:.0f} SD, ρ = {rho:.1f} mm", rc0, off0)


def find_lesion(
    pixels,
    plane: ScanPlane,
    expected_pcs_mm,
    radius_mm: float,
    **kwargs,
) -> LesionSighting | None:
    """The lesion's in-plane centre in one slice, or None (``search_lesion`` says why).

    Parameters as ``search_lesion`` (``polarity``, ``needle_px``, ``settings``, ``check``).

    Examples
    --------
    >>> import numpy as np
    >>> from sunram_lab.feedback import ScanPlane
    >>> plane = ScanPlane([0, 0, 0], read=[0, 0, -1], phase=[0, 1, 0], normal=[1, 0, 0],
    ...                   pixel_spacing_mm=(1.0, 1.0), shape=(64, 64))
    >>> rr, cc = np.mgrid[0:64, 0:64]
    >>> img = 1.0 + 0.3 * (np.hypot(rr - 30.0, cc - 35.0) <= 5)
    >>> s = find_lesion(img, plane, plane.pcs_from_pixel([32.0, 32.0]), 5.0)
    >>> np.round(s.centre_px, 1).tolist()
    [30.0, 35.0]
    """
    return search_lesion(pixels, plane, expected_pcs_mm, radius_mm, **kwargs).sighting


# --------------------------------------------------------------------------- the tracker


@dataclasses.dataclass(frozen=True)
class LesionTrackerSettings:
    """Noise and gating of the lesion filter.

    Attributes
    ----------
    prior_sd_mm : SD per axis of the lesion's centre about the planned target before any
        sighting, mm: the pick's scatter (``target_pick_sd_mm``, 0.5 in the lab preset), the
        table shift (up to 1 mm) and the lesion's expected motion (1-3 mm), together ~2 mm.
    drift_variance_mm2 : the random walk's variance per prediction with the needle still, mm².
    advance_variance_mm2_per_mm : added per mm of needle advance (a lesion pushed ~1 mm per
        10 mm of advance: 0.1 mm²/mm), mm²/mm.
    gate_probability : χ²₂ quantile of d² above which a sighting is rejected (None: no gate).
    reacquire_after : that many consecutive rejections that agree with one another (within
        their own gate) re-open the filter (P += prior); 0 never.
    """

    prior_sd_mm: float = 2.0
    drift_variance_mm2: float = 0.01
    advance_variance_mm2_per_mm: float = 0.1
    gate_probability: float | None = 0.999
    reacquire_after: int = 3

    def __post_init__(self):
        for name in ("prior_sd_mm",):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise FeedbackError(f"LesionTrackerSettings.{name}: expected > 0, got {v!r}")
        for name in ("drift_variance_mm2", "advance_variance_mm2_per_mm"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise FeedbackError(f"LesionTrackerSettings.{name}: expected ≥ 0, got {v!r}")
        p = self.gate_probability
        if p is not None and not (isinstance(p, int | float) and 0.0 < p < 1.0):
            raise FeedbackError(
                f"LesionTrackerSettings.gate_probability: expected a probability in (0, 1) or "
                f"None, got {p!r}"
            )
        if not (isinstance(self.reacquire_after, int) and self.reacquire_after >= 0):
            raise FeedbackError(
                f"LesionTrackerSettings.reacquire_after: expected an integer ≥ 0, got "
                f"{self.reacquire_after!r}"
            )


@functools.lru_cache(maxsize=8)
def _chi2_2(p: float) -> float:
    return float(chi2.ppf(p, 2))


@dataclasses.dataclass(frozen=True, eq=False)
class LesionUpdate:
    """One sighting through the lesion filter.

    Attributes
    ----------
    x, P : (3,), (3, 3) posterior, RBF mm, mm².
    x_prior, P_prior : the prediction.
    z, H, R : (2,), (2, 3), (2, 2) the sighting's measurement.
    innovation : (2,) ``z − H x⁻``, mm.
    mahalanobis_sq : ``vᵀ S⁻¹ v``; ``threshold_sq`` the χ²₂ quantile (inf: no gate).
    action : "accepted", "rejected" or "reacquired".
    reason : one sentence for a log.
    """

    x: np.ndarray
    P: np.ndarray
    x_prior: np.ndarray
    P_prior: np.ndarray
    z: np.ndarray
    H: np.ndarray
    R: np.ndarray
    innovation: np.ndarray
    mahalanobis_sq: float
    threshold_sq: float
    action: str
    reason: str

    @property
    def used(self) -> bool:
        return self.action != "rejected"


class _Record:
    def __init__(self):
        self.x = np.full(3, np.nan)
        self.P = np.full((3, 3), np.nan)
        self.z = np.full(2, np.nan)
        self.H = np.full((2, 3), np.nan)
        self.innovation = np.full(2, np.nan)
        self.mahalanobis_sq = np.nan
        self.offset_mm = np.nan
        self.action = ""


class LesionTracker:
    """The lesion's centre (RBF mm) filtered over the sightings of the live frames.

    Parameters
    ----------
    planned_target_rbf_mm : (3,) the picked target (the plan's lesion centre), RBF mm: the
        prior's mean.
    settings : ``LesionTrackerSettings``.

    Attributes
    ----------
    x, P : the state (3,) RBF mm and its covariance (3, 3) mm².
    history : filterpy ``Saver`` of every predict and update (keys ``x, P, z, H,
        innovation, mahalanobis_sq, offset_mm, action``).
    updates : the ``LesionUpdate`` of every sighting.

    Examples
    --------
    >>> t = LesionTracker([0.0, 100.0, 20.0])
    >>> round(t.displacement_mm, 3), t.sightings
    (0.0, 0)
    """

    def __init__(
        self,
        planned_target_rbf_mm,
        settings: LesionTrackerSettings = LesionTrackerSettings(),  # noqa: B008 (frozen)
    ):
        p = np.asarray(planned_target_rbf_mm, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise FeedbackError(
                f"planned_target_rbf_mm: expected a finite (3,) RBF point, got {p!r}"
            )
        if not isinstance(settings, LesionTrackerSettings):
            raise FeedbackError(f"settings: expected LesionTrackerSettings, got {type(settings)}")
        self.settings = settings
        self.planned = p.copy()
        self.prior_covariance = settings.prior_sd_mm**2 * np.eye(3)
        self.x = p.copy()
        self.P = self.prior_covariance.copy()
        self._record = _Record()
        self.history = Saver(self._record)
        self.updates: list[LesionUpdate] = []
        self._rejected: list[np.ndarray] = []

    # ------------------------------------------------------------------ state

    @property
    def estimate(self) -> np.ndarray:
        """(3,) the lesion's centre now, RBF mm."""
        return self.x.copy()

    @property
    def displacement_rbf_mm(self) -> np.ndarray:
        """(3,) estimate − planned target, RBF mm."""
        return self.x - self.planned

    @property
    def displacement_mm(self) -> float:
        """The lesion's measured displacement from the planned target, mm."""
        return float(np.linalg.norm(self.displacement_rbf_mm))

    @property
    def sightings(self) -> int:
        """Sightings the filter used (accepted or reacquired)."""
        return sum(1 for u in self.updates if u.used)

    @property
    def evidence_P(self) -> np.ndarray:
        """(3, 3) the covariance the last used sighting left (that update's posterior), mm²:
        what the sightings established, before the predictions since grew it (no sighting:
        the prior's covariance)."""
        for u in reversed(self.updates):
            if u.used:
                return u.P.copy()
        return self.prior_covariance.copy()

    def variance_along(self, direction_rbf) -> float:
        """The estimate's variance along a direction (normalised here), mm²."""
        d = np.asarray(direction_rbf, dtype=float)
        d = d / np.linalg.norm(d)
        return float(d @ self.P @ d)

    # ------------------------------------------------------------------ filter

    def predict(self, advance_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """The random walk: ``P += (drift + advance_variance · |advance_mm|) I`` (x unchanged)."""
        if not (isinstance(advance_mm, int | float) and math.isfinite(advance_mm)):
            raise FeedbackError(f"advance_mm: expected a finite length, got {advance_mm!r}")
        s = self.settings
        q = s.drift_variance_mm2 + s.advance_variance_mm2_per_mm * abs(float(advance_mm))
        self.x, self.P = kf_predict(self.x, self.P, F=np.eye(3), Q=q * np.eye(3))
        self.x, self.P = np.asarray(self.x, float), np.asarray(self.P, float)
        rec = self._record
        rec.x, rec.P = self.x.copy(), self.P.copy()
        rec.z, rec.H = np.full(2, np.nan), np.full((2, 3), np.nan)
        rec.innovation, rec.mahalanobis_sq, rec.offset_mm = np.full(2, np.nan), np.nan, np.nan
        rec.action = "predict"
        self.history.save()
        return self.x, self.P

    def update(self, sighting: LesionSighting, rbf_from_pcs) -> LesionUpdate:
        """One sighting: its in-plane components through ``H`` (the slice's axes in RBF)."""
        if not isinstance(sighting, LesionSighting):
            raise FeedbackError(f"sighting: expected a LesionSighting, got {type(sighting)}")
        z, H, R = sighting.measurement(rbf_from_pcs)
        s = self.settings
        x0, P0 = self.x.copy(), self.P.copy()
        v = z - H @ x0
        S = H @ P0 @ H.T + R
        d2 = float(v @ np.linalg.solve(S, v))
        thr = math.inf if s.gate_probability is None else _chi2_2(float(s.gate_probability))
        if d2 <= thr:
            action, reason = "accepted", f"d² = {d2:.3g} within the gate"
            self._rejected.clear()
        else:
            self._rejected.append(sighting.to_rbf(rbf_from_pcs))
            if s.reacquire_after and len(self._rejected) >= s.reacquire_after and self._agree(
                H, R, thr
            ):
                action = "reacquired"
                reason = (
                    f"d² = {d2:.3g} > {thr:.3g}, the {len(self._rejected)}th rejection in a row "
                    "agreeing with the others: P re-opened by the prior"
                )
                P0 = P0 + self.prior_covariance
                self._rejected.clear()
            else:
                action = "rejected"
                reason = f"d² = {d2:.3g} > {thr:.3g} (2 dof): kept the prediction"
        if action != "rejected":
            x1, P1 = kf_update(x0, P0, z, R, H=H)
            self.x, self.P = np.asarray(x1, float), np.asarray(P1, float)
        up = LesionUpdate(
            self.x.copy(), self.P.copy(), x0, P0, z, H, R, v, d2, thr, action, reason
        )
        rec = self._record
        rec.x, rec.P, rec.z, rec.H = up.x, up.P, z, H
        rec.innovation, rec.mahalanobis_sq = v, d2
        rec.offset_mm, rec.action = sighting.offset_mm, action
        self.history.save()
        self.updates.append(up)
        return up

    def track(self, sighting: LesionSighting | None, rbf_from_pcs, advance_mm: float = 0.0):
        """``predict(advance_mm)`` then, with a sighting, ``update``; returns (x, P, action)
        ("no sighting" without one)."""
        self.predict(advance_mm)
        if sighting is None:
            return self.x, self.P, "no sighting"
        up = self.update(sighting, rbf_from_pcs)
        return up.x, up.P, up.action

    def _agree(self, H, R, thr) -> bool:
        """The consecutive rejected sightings agree with one another in this slice's axes."""
        pts = np.array(self._rejected)
        mean = pts.mean(axis=0)
        Rinv = np.linalg.inv(R + 1e-9 * np.eye(2))
        return all(float((H @ (p - mean)) @ Rinv @ (H @ (p - mean))) <= thr for p in pts)


def aim_target(setup_target, tracker: LesionTracker | None, *, max_shift_mm: float = 10.0):
    """The target the loop's decisions aim at: ``setup_target`` moved by the lesion's measured
    displacement, ``(target (3,) RBF mm, covariance (3, 3) mm²)``.

    Before any sighting was used (or without a tracker) the target is ``setup_target`` itself
    with a zero covariance (the plan, as today). The shift is clipped to ``max_shift_mm`` (a
    lesion that seems to move farther is a tracking failure, not a target). Add the covariance
    to the tip's when bounding the tip's distance from the target (``tip_bound_mm``).
    """
    t = np.asarray(setup_target, dtype=float).reshape(3)
    if tracker is None or tracker.sightings == 0:
        return t.copy(), np.zeros((3, 3))
    shift = tracker.displacement_rbf_mm
    n = float(np.linalg.norm(shift))
    if n > max_shift_mm:
        shift = shift * (max_shift_mm / n)
    return t + shift, tracker.P.copy()


@dataclasses.dataclass(frozen=True)
class LesionSpec:
    """What the loop needs to follow the lesion in its frames (issue 19.3).

    Attributes
    ----------
    radius_mm : the lesion's radius (from the planning scan; the twin: the scene's), mm.
    polarity : "bright" (the contrast-enhanced lesion), "dark" or "either".
    settings : ``find_lesion``'s settings.
    tracker : the ``LesionTracker``'s settings.
    max_shift_mm : the aim moves at most this far from the planned target (``aim_target``).
    significance : the aim moves only once the measured displacement is significant: its
        squared Mahalanobis distance from zero under the covariance the last used sighting left
        (``LesionTracker.evidence_P``) above the chi-square quantile of this probability (3
        degrees of freedom); until then the plan's target (a still lesion's sightings scatter
        by a few tenths of a millimetre, and a target that follows the scatter only widens the
        bound). None: follow every sighting.

        **Why the sightings' covariance, not the prediction's.** At the target the needle's void
        and bloom cover the lesion's disc in both slices for most lesions (radius 3.5-6 mm, a
        3 mm bloom), so the last sighting is a stage before it, and the tracker's P grows with
        every millimetre the needle advances unseen (``advance_variance_mm2_per_mm``). Tested
        under that grown P, a move the sightings did show became "insignificant" as the needle
        advanced, and the aim fell back to the plan *with a zero covariance*: a lesion pushed
        in the last stage was reached only on paper. Growth of uncertainty is not evidence of
        stillness. **Why 0.95, not 0.99:** the two errors are not alike. A still lesion taken
        for moved costs a verification (the aim takes the tracker's P, and the tip is then
        rarely verified); a moved lesion taken for still can cost a false one.

        Measured 2026-12-18 on tuning seeds 1000-1199; "push": the thesis world with the lab's
        lesion push (``world_without("thesis", FIELD_GROUPS["lesion pushed"], "lab")``), the
        lesion pushed 2.0 mm (median); "lab": the lab world, seeds 4000-4099:

        ==========================================  ========  ===============  ===============
        gate (and ``LoopPolicy.final_look_mm``)     thesis    push: verified,  lab: median,
                                                    verified  >1.5 mm, >2 mm   verified, false
        ==========================================  ========  ===============  ===============
        0.99 under the grown P (before; no look)    190       90, 12, 4        5.04 mm, 6, 0
        0.99 under the sightings' P                 186       81, 8, 2
        **0.95 under the sightings' P (kept)**      183       77, 6, 1         4.50 mm, 8, 0
        0.95, the last look 5 mm before the target  186       81, 5, 0         6.56 mm, 3, 0
        ==========================================  ========  ===============  ===============

        The look (not kept: it costs the lab) shows the push the last stage hides: with it no
        pushed lesion is falsely verified. The one false verification left (push, tuning seed
        1115: verified, truly 2.15 mm off) is held as a strict xfail by
        ``test_a_lesion_pushed_in_the_last_stage_is_not_falsely_verified``.

        The first row's 190 leaned on the grown P's dilution. Tried as well: ``find_lesion``'s
        covariance scaled by ``(8 / cnr)²`` below a CNR of 8 (the sightings' z² against the
        twin's truth, 786 sightings of thesis seeds 1000-1039, averages 3.8 at CNR 5-6 and 1.4
        above 10, where χ²₂ averages 2; scaled, 1.9-2.1 in every band): thesis 188, push 88
        verified with 3 false. Not kept: an honester R makes the push's moves insignificant
        again. With ``None`` (the estimate and its P always): push 14 of 40 (seeds 1000-1039)
        verified, none falsely, but the thesis world fell to 76 of 200: the across-slice part
        of P widens every bound. What remains: the push in the last stage is unseen; the way
        out is to measure the lesion at the target, which the bloom prevents for lesions under
        ~5 mm radius.

        Tried 2026-12-18 (stop 32), not kept: a significant move followed only along the
        directions the sightings measured (``evidence_P``'s eigenvectors with at most half the
        prior's variance; the aim and its covariance projected on them, the plan elsewhere), for
        the faint lesion whose sightings all lie in parallel slices (the third axis's SD grows to
        3.6-4.4 mm and bounds of 10-13 mm follow): thesis tuning seeds 1000-1199, 184 -> 185 of
        200 verified (6 procedures changed: 2 gained, 1 lost). The bound stays over the
        tolerance because the lesion, unseen at the target under the bloom, keeps the
        advance's growth (``advance_variance_mm2_per_mm``) in the measured directions too.
    """

    radius_mm: float
    polarity: str = "either"
    settings: LesionSettings = LesionSettings()
    tracker: LesionTrackerSettings = LesionTrackerSettings()
    max_shift_mm: float = 10.0
    significance: float | None = 0.95


class LesionWatch:
    """The lesion followed through the loop's own frames: every usable frame the loop takes
    (the needle's slice, the cross slice, the still frames) is searched near the lesion's last
    estimate (``find_lesion``, with the needle's void masked), the sightings go into a
    ``LesionTracker``, and the loop's decisions aim at where the lesion is now (``aimed``).

    Both the needle and the lesion are measured in the same live frames through the same
    calibration, so what moves both alike (a table shift between the calibration scan and the
    live frames) cancels in their difference, and a target picked off the lesion's centre is
    corrected by the lesion's own image.

    Parameters
    ----------
    spec : ``LesionSpec``.
    planned_rbf_mm : (3,) the planned target (the lesion picked in the planning scan), RBF mm.
    rbf_from_pcs : (4, 4) the calibration.
    """

    def __init__(self, spec: LesionSpec, planned_rbf_mm, rbf_from_pcs):
        self.spec = spec
        self.rbf_from_pcs = frames.check_transform(rbf_from_pcs, "rbf_from_pcs")
        self.pcs_from_rbf = frames.invert(self.rbf_from_pcs)
        self.tracker = LesionTracker(planned_rbf_mm, spec.tracker)
        self._j5_mm = None
        self._contrasts: list[float] = []  # the sightings' (``dark_disc``)

    def see(self, frame, segment, hint, j5_mm: float):
        """Search one frame (``frame.pixels``, ``frame.plane`` as the scanner reported it);
        ``segment`` the needle found in it (its void masked) or None (then the hint's).
        Returns the ``LesionSighting`` or None."""
        needle_px = (segment.tip_px, segment.base_px) if segment is not None else hint
        expected = frames.apply(self.pcs_from_rbf, self.tracker.estimate)
        sighting = find_lesion(
            frame.pixels,
            frame.plane,
            expected,
            self.spec.radius_mm,
            polarity=self.spec.polarity,
            needle_px=needle_px,
            settings=self.spec.settings,
        )
        advance = 0.0 if self._j5_mm is None else abs(float(j5_mm) - self._j5_mm)
        self._j5_mm = float(j5_mm)
        self.tracker.track(sighting, self.rbf_from_pcs, advance_mm=advance)
        if sighting is not None:
            self._contrasts.append(sighting.contrast)
        return sighting

    def dark_disc(self, plane):
        """``(centre_px (2,), radius_mm, signal)``: where a dark lesion (``spec.polarity ==
        "dark"``) is expected to cut ``plane`` (its disc, from the tracker's estimate and the
        spec's radius) and its signal relative to the tissue (1 + the median contrast of its
        sightings so far, each with the needle's void masked), or None: a bright or
        either-polarity lesion, no sighting yet, or a slice that misses it. The needle finder
        takes a dark disc ahead of the shaft for its bloom otherwise
        (``needle_finder.flatten_dark_disc``)."""
        if self.spec.polarity != "dark" or not self._contrasts:
            return None
        rc, off = plane.pixel_from_pcs(frames.apply(self.pcs_from_rbf, self.tracker.estimate))
        r2 = self.spec.radius_mm**2 - float(off) ** 2
        signal = 1.0 + float(np.median(self._contrasts))
        return None if r2 <= 0 else (np.asarray(rc, float), math.sqrt(r2), signal)

    def aimed(self, setup):
        """``(setup with target_tip at the lesion now, its covariance (3, 3) mm²)``
        (``aim_target``; before any sighting the plan's target and zeros)."""
        aim, cov = aim_target(
            setup.target_tip, self.tracker, max_shift_mm=self.spec.max_shift_mm
        )
        if self.spec.significance is not None and self.tracker.sightings:
            shift = self.tracker.displacement_rbf_mm  # under what the sightings established
            m2 = float(shift @ np.linalg.solve(self.tracker.evidence_P, shift))
            if m2 <= chi2.ppf(self.spec.significance, 3):  # not (yet) a move: the plan
                return setup, np.zeros((3, 3))
        return dataclasses.replace(setup, target_tip=aim), cov

    def fields(self) -> dict:
        """``{"lesion_sightings", "lesion_displacement_mm"}``: what the loop measured of the
        lesion (NaN displacement without a sighting)."""
        n = int(self.tracker.sightings)
        return {
            "lesion_sightings": n,
            "lesion_displacement_mm": float(self.tracker.displacement_mm) if n else math.nan,
        }
