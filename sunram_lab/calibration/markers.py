"""Marker detection in a 3D calibration scan (thesis II-C.1), then sub-voxel refinement.

The thesis's pipeline, step by step (each a function here):

1. Gaussian filter (``smooth``).
2. Otsu's threshold [29] separates background from tissue and markers (``otsu_threshold``).
3. FFT template matching [30] of the binary image with a cube holding a +1 sphere of the
   marker's diameter inside a −1 margin of 3 mm (``sphere_template``, ``match_template``).
4. A threshold on the correlation, connected components, and each component's centroid
   (``candidates_from_score``): the thesis's marker positions.

Beyond the thesis:

5. ``refine_centre``: each centre is re-estimated to a fraction of a voxel by fitting a sphere
   to the marker's *outer edge*, sampled along rays from the coarse centre. The outer edge is
   where the sphere is, whatever its inside looks like: a hollow shell, a bubble or a dark cap
   (Fig. 11) moves the intensity centroid but not the outer edge; the points that do not lie
   on the outer edge (a dark cap's inner boundary, the side where the phantom touches) are
   rejected by a robust fit with the radius known. The centre is then polished by fitting
   a model of the marker's image to its voxels near the wall (``fit_marker_model``): a
   sphere of the known radius whose fill varies linearly across the ball, cut by a flat
   fluid surface or holding a bubble when that fits better; a gradient of contrast, a
   meniscus or a dark cap then no longer pull the centre.
6. ``detect_markers`` lowers the threshold automatically when fewer candidates than markers
   come out (the thesis lowered Otsu's threshold by hand in 5 of 32 scans); extra candidates
   (debris) are left for the correspondence step, which knows the constellation's geometry.

All positions are DCS mm (``Volume.dcs_from_index``) unless named otherwise; voxel indices
are (slice, row, column).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.fft
import scipy.ndimage as ndi
import scipy.special

from ..directions import fibonacci_directions
from ..imaging.filters import otsu_threshold, smooth
from ..imaging.volume import Volume

__all__ = [
    "DetectionSettings",
    "Candidate",
    "Detection",
    "smooth",
    "otsu_threshold",
    "sphere_template",
    "match_template",
    "candidates_from_score",
    "refine_centre",
    "fit_sphere",
    "fit_marker_model",
    "refine_detection",
    "detect_markers",
    "fibonacci_directions",
]


@dataclasses.dataclass(frozen=True)
class DetectionSettings:
    """Settings of the detection, with their units in their names.

    Attributes
    ----------
    marker_diameter_mm : marker diameter (II-C.1: Ø10 mm).
    margin_mm : width of the template's −1 margin around the sphere (II-C.1: 3 mm).
    gaussian_sigma_mm : σ of the Gaussian filter before Otsu (the thesis does not give it).
    shell_weight : value of the margin voxels. ``None`` (default) balances the template
        (margin = −n_sphere / n_margin, so a uniform region scores 0 and a marker half-wrapped
        in phantom still scores ~0.5); ``-1.0`` is the thesis's literal template, under which
        a marker touching the phantom can score below zero.
    score_threshold : fraction of a perfect isolated marker's correlation above which voxels
        belong to a candidate (step 4).
    threshold_factors : Otsu's threshold times each factor, tried in turn while fewer than
        ``expected_count`` candidates are found (the thesis's manual fix, automated).
    expected_count : markers in the constellation (six, Table III).
    max_candidates : candidates kept (best score first) for the correspondence step.
    refine : run the sub-voxel refinement (step 5); ``False`` gives the thesis's centroids.
    refine_sigma_mm : σ of the light smoothing of the image the edge is sampled in.
    n_rays : ray directions of the edge sampling.
    ray_step_mm : sampling step along a ray.
    edge_window_mm : edge points are searched within ± this of the expected edge radius.
    inlier_mm : edge points further than this from the fitted sphere are rejected.
    refine_iterations : rays are recast from the updated centre this many times.
    local_level : (off by default: it moves clean markers cut by the field of view) each
        ray's edge is the crossing of the half level between *its own*
        inside (just within the expected edge) and outside, not one level for the whole
        marker: a gradient of contrast across the ball, or a dim side, then keeps its edge
        where the wall is (one global level moves the dim side's crossing inwards).
    min_ray_contrast : with ``local_level``, rays whose own contrast is below this fraction
        of the marker's (a dark cap, a bubble at the wall) give no edge point.
    level_depth_mm : a ray's inside and outside levels are its medians over this depth,
        starting 0.75 mm from the expected edge on either side.
    level_neighbours : each ray's inside and outside levels are averaged over this many
        nearest rays (of ``n_rays``: 15 of 400 is a cone of about 20°).
    inner_mm : after the robust fit, edge points more than this inside the sphere are
        dropped and the sphere refitted (inner boundaries never lie outside the wall);
        ``None`` keeps the symmetric rejection only.
    radius_slack_mm : the fitted radius stays within the marker's ± this.
    edge_fit : how a ray's edge is found. ``"crossing"`` (default): the falling crossing of
        the half level (one for the marker, or per ray with ``local_level``). ``"step"``:
        each ray's profile is fitted by a blurred step whose inside may slope,
        ``b + (a + s·(r − e))`` inside ``e``, Gaussian-blurred (σ² = the voxel's box
        variance along the ray + ``refine_sigma_mm``²); ``b, a, s`` come from the profile
        averaged over the ``level_neighbours`` nearest rays (the fill varies smoothly, the
        noise does not) and ``e`` from the ray's own profile. A linear gradient of contrast
        then keeps its edge at the wall on the dim side (the half level of the inside's
        value *at the wall*, corrected for the slope), and each point is weighted by its
        step's contrast squared (its inverse variance). Measured on the ``uneven`` recipe
        set, not yet the default (see ``tests/calibration/test_uneven_markers.py``).
    step_inner_mm, step_outer_mm : the step model is fitted over ``e − step_inner_mm`` to
        ``e + step_outer_mm``.
    step_slope_mm : the inside's slope is accepted up to ``a / step_slope_mm`` (a slope that
        drops the inside to zero within this length is a ramp, not a step: rejected).
    model_fit : (default) after the edge fit, the marker's voxels within ``model_shell_mm``
        of the wall are fitted by a model of the scan (``fit_marker_model``): a sphere of
        the known radius whose fill varies linearly across the ball, blurred by the voxel,
        optionally cut by a flat fluid surface (a meniscus, a dark cap) or holding a bubble
        at the wall; the model with the least robust cost gives the centre. On the
        ``uneven`` recipe set: 0.096 mm mean, 0.225 mm worst (edge fit alone: 0.26 / 0.98).
    model_shell_mm : voxels within ± this of the wall enter the model fit.
    model_max_nfev : evaluations allowed to each of the model fits (``None``: scipy's
        default, 100 per parameter; a cut that fits nothing then wanders to ~1400).
    min_edge_snr : with ``edge_fit="step"``, rays whose step contrast is below this many
        times the profiles' median residual RMS (air at the wall: a meniscus, a bubble, the
        phantom touching) give no point.
    """

    marker_diameter_mm: float = 10.0
    margin_mm: float = 3.0
    gaussian_sigma_mm: float = 1.0
    shell_weight: float | None = None
    score_threshold: float = 0.4
    threshold_factors: tuple[float, ...] = (1.0, 0.75, 0.55, 0.4, 0.3)
    expected_count: int = 6
    max_candidates: int = 16
    refine: bool = True
    refine_sigma_mm: float = 0.5
    n_rays: int = 400
    ray_step_mm: float = 0.2
    edge_window_mm: float = 2.5
    inlier_mm: float = 0.6
    refine_iterations: int = 3
    local_level: bool = False
    min_ray_contrast: float = 0.3
    level_neighbours: int = 15
    level_depth_mm: float = 1.75
    radius_slack_mm: float = 1.5
    inner_mm: float | None = 0.3
    edge_fit: str = "crossing"
    step_inner_mm: float = 2.0
    step_outer_mm: float = 2.0
    step_slope_mm: float = 0.75
    min_edge_snr: float = 3.0
    model_fit: bool = True
    model_shell_mm: float = 2.5
    model_max_nfev: int | None = 40

    @property
    def radius_mm(self) -> float:
        return self.marker_diameter_mm / 2.0


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One marker candidate.

    Attributes
    ----------
    centroid_dcs_mm : (3,) the thesis's estimate: the score-weighted centroid of the connected
        component (step 4), DCS mm.
    centre_dcs_mm : (3,) the refined centre (step 5), DCS mm; equal to the centroid when the
        refinement is off or failed.
    score : peak correlation, 1.0 for an isolated perfect marker.
    n_voxels : voxels in the component.
    peak_dcs_mm : (3,) the component's best voxel, DCS mm (where the refinement starts).
    edge_points : edge points the sphere was fitted to (inliers).
    edge_rms_mm : RMS distance of the inlier edge points from the fitted sphere.
    radius_mm : fitted edge radius (NaN when not refined).
    refined : whether the refinement succeeded.
    """

    centroid_dcs_mm: np.ndarray
    centre_dcs_mm: np.ndarray
    score: float
    n_voxels: int
    peak_dcs_mm: np.ndarray | None = None
    edge_points: int = 0
    edge_rms_mm: float = float("nan")
    radius_mm: float = float("nan")
    refined: bool = False


@dataclasses.dataclass(frozen=True)
class Detection:
    """The outcome of ``detect_markers``.

    Attributes
    ----------
    candidates : candidates, best score first.
    otsu_threshold : Otsu's threshold of the smoothed image (intensity units).
    threshold : the threshold finally used (Otsu's times ``threshold_factor``).
    threshold_factor : the factor of ``DetectionSettings.threshold_factors`` that was used.
    attempts : (factor, number of candidates) for every threshold tried.
    phantom_centre_dcs_mm : (3,) centroid of the largest foreground component (the phantom)
        or ``None`` when there is none much larger than a marker.
    """

    candidates: tuple[Candidate, ...]
    otsu_threshold: float
    threshold: float
    threshold_factor: float
    attempts: tuple[tuple[float, int], ...]
    phantom_centre_dcs_mm: np.ndarray | None

    @property
    def centres_dcs_mm(self) -> np.ndarray:
        """(N, 3) refined centres, DCS mm."""
        return np.array([c.centre_dcs_mm for c in self.candidates]).reshape(-1, 3)

    @property
    def centroids_dcs_mm(self) -> np.ndarray:
        """(N, 3) the thesis's component centroids, DCS mm."""
        return np.array([c.centroid_dcs_mm for c in self.candidates]).reshape(-1, 3)


# --------------------------------------------------------------------------------------
# steps 1-2


# smooth (step 1) and otsu_threshold (step 2) are generic image steps: sunram_lab.imaging.filters


# --------------------------------------------------------------------------------------
# step 3


def sphere_template(
    spacing_mm,
    diameter_mm: float = 10.0,
    margin_mm: float = 3.0,
    shell_weight: float | None = None,
    supersample: int = 5,
) -> np.ndarray:
    """The matching template (II-C.1): a +1 sphere inside a cube with a −1 margin.

    The cube is odd-sized along every axis and the sphere centred on its middle voxel, so
    matching does not shift a marker by half a voxel (an even-sized or corner-anchored
    template does: ~0.75 mm at 1.5 mm voxels). Voxels cut by the sphere's surface take
    their covered fraction (``supersample``³ sub-samples), the rest of the cube the margin
    weight.

    Parameters
    ----------
    spacing_mm : (3,) voxel spacing (Δk, Δr, Δc), mm.
    diameter_mm, margin_mm : sphere diameter and margin width, mm.
    shell_weight : margin value; ``None`` balances the template to zero sum, ``-1.0`` is the
        thesis's.
    supersample : sub-samples per voxel and axis for the sphere's partial voxels.

    Returns float32 (2h_k+1, 2h_r+1, 2h_c+1).
    """
    spacing = np.asarray(spacing_mm, dtype=float)
    radius = diameter_mm / 2.0
    half = np.ceil((radius + margin_mm) / spacing - 1e-9).astype(int)
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5  # sub-sample offsets, voxels
    axes = []
    for h, dx in zip(half, spacing, strict=True):
        centres = np.arange(-h, h + 1)
        axes.append(((centres[:, None] + sub[None, :]) * dx).ravel())
    kk, ii, jj = np.meshgrid(*axes, indexing="ij", sparse=True)
    inside = (kk**2 + ii**2 + jj**2) <= radius**2
    shape = tuple(2 * half + 1)
    frac = inside.reshape(shape[0], supersample, shape[1], supersample, shape[2], supersample).mean(
        axis=(1, 3, 5)
    )
    n_in = frac.sum()
    n_out = (1.0 - frac).sum()
    weight = -n_in / n_out if shell_weight is None else float(shell_weight)
    return (frac + (1.0 - frac) * weight).astype(np.float32)


def match_template(image, template, workers: int = -1, pad: str = "edge") -> np.ndarray:
    """Correlation of ``image`` with a symmetric, odd-sized ``template`` by FFT (step 3).

    ``score[x] = Σ_t template[t] · image[x + t]``; same shape as the image, float32. The
    template is centred, so ``score`` peaks at the marker's voxel.

    Outside the field of view the image is unknown. ``pad="edge"`` (default) continues it by
    its border voxels, so a slab of phantom cut by the border is penalised like the rest of
    the phantom, and a marker cut in half by the border still scores ~0.9; ``pad="zero"``
    treats outside as background (a cut slab then looks like a marker).
    """
    tpl = np.asarray(template, dtype=np.float32)[::-1, ::-1, ::-1]  # correlation = flipped conv
    h = [(m - 1) // 2 for m in tpl.shape]
    img = np.asarray(image, dtype=np.float32)
    shape = img.shape
    if pad == "edge":
        img = np.pad(img, [(a, a) for a in h], mode="edge")
    elif pad != "zero":
        raise ValueError(f"pad: expected 'edge' or 'zero', got {pad!r}")
    # the full linear convolution as a product of real FFTs at fast lengths (what
    # scipy.signal.fftconvolve(mode="full") does; scipy.signal itself costs ~1 s to import,
    # most of a `sunram-lab calibrate` run before the scan is read)
    full = [n + m - 1 for n, m in zip(img.shape, tpl.shape, strict=True)]
    fast = [scipy.fft.next_fast_len(n, real=True) for n in full]
    with scipy.fft.set_workers(workers):
        out = scipy.fft.irfftn(scipy.fft.rfftn(img, fast) * scipy.fft.rfftn(tpl, fast), fast)
    o = [2 * a for a in h] if pad == "edge" else h
    return np.ascontiguousarray(
        out[o[0] : o[0] + shape[0], o[1] : o[1] + shape[1], o[2] : o[2] + shape[2]],
        dtype=np.float32,
    )


# --------------------------------------------------------------------------------------
# step 4


def candidates_from_score(
    score, spacing_mm, threshold: float, max_candidates: int = 16, separation_mm: float = 5.0
):
    """Threshold the correlation, group connected voxels, and give each group's centroid.

    Parameters
    ----------
    score : (K, I, J) normalised correlation (1.0 = a perfect isolated marker).
    spacing_mm : (3,) voxel spacing.
    threshold : voxels with ``score > threshold`` belong to a candidate.
    max_candidates : the best-scoring candidates kept.
    separation_mm : a group with several score maxima further apart than this (a marker
        whose group has merged with a lump of phantom next to it) is split: each maximum is a
        candidate, with the centroid of the group's voxels within this distance of it.

    Returns a list of (centroid_dcs_mm (3,), peak_dcs_mm (3,), peak score, n_voxels), best
    first. The centroid is score-weighted (the thesis's estimate); the peak is the best voxel.
    """
    mask = score > threshold
    labels, n = ndi.label(mask)
    spacing = np.asarray(spacing_mm, dtype=float)
    size = 2 * np.ceil(separation_mm / spacing).astype(int) + 1
    out = []
    for lab, sl in enumerate(ndi.find_objects(labels), start=1):
        if sl is None:
            continue
        own = labels[sl] == lab
        local = np.where(own, score[sl], threshold)
        origin = np.array([s.start for s in sl])
        w = local - threshold
        grid = np.indices(local.shape).reshape(3, -1).T  # (V, 3) local voxel indices
        if np.all(np.asarray(local.shape) * spacing <= 2 * separation_mm):
            peaks = [np.unravel_index(int(np.argmax(local)), local.shape)]
        else:  # large group: its local maxima, best first, at least separation_mm apart
            is_max = (
                local == ndi.maximum_filter(local, size=size, mode="constant", cval=threshold)
            ) & own
            cand = np.argwhere(is_max)
            cand = cand[np.argsort(-local[tuple(cand.T)])]
            peaks = []
            for c in cand:
                if all(np.linalg.norm((c - p) * spacing) > separation_mm for p in peaks):
                    peaks.append(tuple(c))
        for peak in peaks:
            near = (
                np.linalg.norm((grid - np.array(peak)) * spacing, axis=1) <= separation_mm
                if len(peaks) > 1
                else np.ones(len(grid), bool)
            )
            ww = w.ravel() * near
            centroid = (grid.T @ ww) / ww.sum() if ww.sum() > 0 else np.array(peak, float)
            out.append(
                (
                    (origin + centroid) * spacing,
                    (origin + np.array(peak)) * spacing,
                    float(local[peak]),
                    int((own.ravel() & near).sum()),
                )
            )
    out.sort(key=lambda c: -c[2])
    return out[:max_candidates]


# --------------------------------------------------------------------------------------
# step 5


def _ray_neighbours(directions, k: int) -> np.ndarray:
    """(D, k) indices of each ray's ``k`` nearest directions (itself included)."""
    k = int(min(max(k, 1), len(directions)))
    return np.argsort(-(directions @ directions.T), axis=1)[:, :k]


def _edge_points(image, spacing, centre_mm, radius_mm, settings, directions):
    """Outer-edge points (M, 3) DCS mm around ``centre_mm``: one per ray at most."""
    w = settings.edge_window_mm
    radii = np.arange(
        max(radius_mm - w - 1.5, 0.0), radius_mm + w + 1.5 + 1e-9, settings.ray_step_mm
    )
    pts = centre_mm + directions[:, None, :] * radii[None, :, None]  # (D, S, 3) mm
    idx = (pts / spacing).reshape(-1, 3).T
    prof = ndi.map_coordinates(image, idx, order=1, mode="constant", cval=np.nan)
    prof = prof.reshape(len(directions), len(radii))
    inside = radii <= radius_mm
    ring = (radii >= radius_mm + 1.5) & (radii <= radius_mm + w + 1.5)
    fg = np.nanpercentile(prof[:, inside], 90)
    bg = np.nanpercentile(prof[:, ring], 20)
    if not np.isfinite(fg) or not np.isfinite(bg) or fg <= bg:
        return np.zeros((0, 3))
    level = 0.5 * (fg + bg)
    if settings.local_level:
        near_in = (radii >= radius_mm - settings.level_depth_mm - 0.75) & (
            radii <= radius_mm - 0.75
        )
        near_out = (radii >= radius_mm + 0.75) & (
            radii <= radius_mm + settings.level_depth_mm + 0.75
        )
        with np.errstate(invalid="ignore"):
            fg_ray = np.nanmedian(prof[:, near_in], axis=1)
            bg_ray = np.nanmedian(prof[:, near_out], axis=1)
        # average over the neighbouring rays (within ~20°): the fill varies smoothly over
        # the ball, the noise does not
        nb = _ray_neighbours(directions, settings.level_neighbours)
        with np.errstate(invalid="ignore"):
            fg_ray = np.nanmean(fg_ray[nb], axis=1)
            bg_ray = np.nanmean(bg_ray[nb], axis=1)
        weak = ~(fg_ray - bg_ray >= settings.min_ray_contrast * (fg - bg))
        level = np.where(weak, np.inf, 0.5 * (fg_ray + bg_ray))[:, None]
    above = prof >= level
    falling = above[:, :-1] & ~above[:, 1:] & np.isfinite(prof[:, 1:])  # (D, S-1)
    # position of each falling crossing, linearly interpolated
    p0, p1 = prof[:, :-1], prof[:, 1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.clip((p0 - level) / (p0 - p1), 0.0, 1.0)
    r_cross = radii[:-1] + t * settings.ray_step_mm
    dist = np.where(falling, np.abs(r_cross - radius_mm), np.inf)
    best = np.argmin(dist, axis=1)
    ok = np.isfinite(dist[np.arange(len(directions)), best])
    ok &= dist[np.arange(len(directions)), best] <= w
    r_edge = r_cross[np.arange(len(directions)), best]
    return centre_mm + directions[ok] * r_edge[ok, None]


def _step_edges(image, spacing, centre_mm, radius_mm, settings, directions, neighbours):
    """Edge radius per ray by a blurred sloped step (``edge_fit="step"``).

    Returns (points (M, 3) mm, weights (M,)): one point per ray whose step is found, with
    weight (a / median a)² (its inverse variance).
    """
    w, w_in, w_out = settings.edge_window_mm, settings.step_inner_mm, settings.step_outer_mm
    step = settings.ray_step_mm
    radii = np.arange(max(radius_mm - w - w_in, 0.0), radius_mm + w + w_out + 1e-9, step)
    pts = centre_mm + directions[:, None, :] * radii[None, :, None]
    prof = ndi.map_coordinates(image, (pts / spacing).reshape(-1, 3).T, order=1, mode="constant",
                               cval=np.nan).reshape(len(directions), len(radii))  # fmt: skip
    valid = np.isfinite(prof)
    y = np.where(valid, prof, 0.0).astype(float)
    with np.errstate(invalid="ignore"):
        y_nb = np.nanmean(np.where(valid, prof, np.nan)[neighbours], axis=1)
    y_nb = np.where(valid, np.nan_to_num(y_nb), 0.0)
    edges = np.arange(radius_mm - w, radius_mm + w + 1e-9, 0.5 * step)  # (E,) candidate e
    # one blur for the marker: the voxel's box variance (mean over directions) + the smoothing
    sigma = float(np.sqrt(np.mean(directions**2 @ spacing**2) / 12.0 + settings.refine_sigma_mm**2))
    x = radii[None, :] - edges[:, None]  # (E, S) distance beyond the edge
    win = (x >= -w_in) & (x <= w_out)
    z = x / sigma
    inside = 0.5 * scipy.special.erfc(z / np.sqrt(2.0))  # blurred step
    ramp = x * inside - sigma * np.exp(-0.5 * z * z) / np.sqrt(2.0 * np.pi)  # blurred slope
    basis = np.stack([np.ones_like(x), inside, ramp], axis=-1) * win[..., None]  # (E, S, 3)
    m = win[None] & valid[:, None, :]  # (D, E, S)
    bm = basis[None] * m[..., None]  # (D, E, S, 3)
    gram = np.einsum("desi,desj->deij", bm, bm) + 1e-9 * np.eye(3)
    h_nb = np.einsum("desi,ds->dei", bm, y_nb)
    coef = np.linalg.solve(gram, h_nb[..., None])[..., 0]  # (D, E, 3): b, a, s
    n = m.sum(-1)
    full = n >= 0.9 * win.sum(-1)[None]
    sse_nb = np.einsum("des,ds->de", m, y_nb * y_nb) - np.einsum("dei,dei->de", coef, h_nb)
    ok = full & (coef[..., 1] > 0) & (np.abs(coef[..., 2]) * settings.step_slope_mm <= coef[..., 1])
    rays = np.arange(len(directions))
    k_nb = np.argmin(np.where(ok, sse_nb, np.inf), axis=1)
    found = ok[rays, k_nb]
    c = coef[rays, k_nb]  # (D, 3): the neighbourhood's background, contrast and slope
    # the ray's own edge with those: least squares over the candidate edges
    pred = np.einsum("esi,di->des", basis, c)
    sse = np.einsum("des->de", (pred - y[:, None, :]) ** 2 * m)
    sse = np.where(full, sse, np.inf)
    k = np.argmin(sse, axis=1)
    kk = np.clip(k, 1, len(edges) - 2)
    s0, s1, s2 = sse[rays, kk - 1], sse[rays, kk], sse[rays, kk + 1]
    den = s0 - 2.0 * s1 + s2
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(np.isfinite(den) & (den > 0), 0.5 * (s0 - s2) / den, 0.0)
    e = edges[kk] + np.clip(off, -0.5, 0.5) * (edges[1] - edges[0])
    rms = np.sqrt(np.maximum(s1, 0.0) / np.maximum(n[rays, kk] - 1, 1))
    found &= np.isfinite(s1) & (k > 0) & (k < len(edges) - 1)
    if found.sum() < 3:
        return np.zeros((0, 3)), np.zeros(0)
    a = c[:, 1]
    noise = np.median(rms[found])
    found &= a >= settings.min_edge_snr * noise
    if not found.any():
        return np.zeros((0, 3)), np.zeros(0)
    weight = np.clip(a[found] / np.median(a[found]), 0.0, 1.5) ** 2
    return centre_mm + directions[found] * e[found, None], weight / weight.mean()


def fit_sphere(points, centre0, radius0, f_scale_mm, radius_slack_mm: float = 1.5, weights=None):
    """Robust sphere (centre (3,), radius) through edge ``points`` (n, 3), mm (step 5).

    A least-squares fit with the Cauchy loss (scale ``f_scale_mm``; ``_fit_robust``), so edge
    points off the sphere (a bubble's rim, a fill line) weigh little; the radius is bounded to
    ``radius0 ± radius_slack_mm`` (the marker's size is known). ``weights`` (n,) scale each
    point's squared residual (default: all 1).
    """
    pts = np.asarray(points, float)
    c0 = np.asarray(centre0, float)
    sw = np.ones(len(pts)) if weights is None else np.sqrt(np.asarray(weights, float))

    def residual(x):
        return (np.linalg.norm(pts - x[:3], axis=1) - x[3]) * sw

    def jacobian(x):
        d = pts - x[:3]
        dist = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        return np.concatenate([-d / dist[:, None], -np.ones((len(pts), 1))], axis=1) * sw[:, None]

    lo = np.r_[np.full(3, -np.inf), radius0 - radius_slack_mm]
    hi = np.r_[np.full(3, np.inf), radius0 + radius_slack_mm]
    x0 = np.r_[c0, np.clip(radius0, lo[3], hi[3])]
    fit = _fit_robust(residual, jacobian, x0, lo, hi, f_scale_mm, "cauchy", None, 1e-10, 1e-8)
    return fit.x[:3], float(fit.x[3])


def _cdf(z):
    return 0.5 * scipy.special.erfc(-z * _SQRT_HALF)


def _pdf(z):
    return _INV_SQRT_2PI * np.exp(-0.5 * z * z)


_SQRT_HALF = np.sqrt(0.5)
_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)
_MODEL_TOL = 1e-8  # ftol, xtol of the model fits (at 1e-5 another CPU moved a noisy case past 0.1°)
# the flat surface's starting heights above the centre, on the dim side (the 2 mm start
# alone leaves one meniscus of the uneven set at 0.32 mm instead of 0.17 mm)
_SURFACE_STARTS_MM = (0.0, 2.0)


class _MarkerModel:
    """Residuals and analytic Jacobian of one model of ``fit_marker_model``, over all voxels.

    ``q`` = c (3), b, a, g (3), σ, then for ``"surface"`` m (3, the normal unnormalised), h, k
    and for ``"bubble"`` p (3), ρ, k. The Jacobian at the last residual's ``q`` reuses its
    intermediates; it is computed only when asked for.
    """

    def __init__(self, xs, ys, big_r, kind):
        self.xs, self.ys, self.big_r, self.kind = xs, ys, big_r, kind
        self._q = None

    def residual(self, q):
        xs, big_r = self.xs, self.big_r
        v = xs - q[:3]
        dist = np.maximum(np.sqrt(np.einsum("ij,ij->i", v, v)), 1e-9)
        s = abs(q[8])
        amp = q[4] + (v @ q[5:8]) / big_r
        zs = (big_r - dist) / s
        sph = _cdf(zs)
        pred = amp * sph
        st = {"v": v, "dist": dist, "s": s, "amp": amp, "zs": zs, "sph": sph, "pred": pred}
        if self.kind == "plain":
            cut = 1.0
        else:
            if self.kind == "surface":
                m_norm = float(np.linalg.norm(q[9:12]))
                n = q[9:12] / m_norm
                vn = v @ n
                z = (vn - q[12]) / s
                st.update(m_norm=m_norm, n=n, vn=vn)
            else:
                w = xs - q[9:12]
                wn = np.maximum(np.sqrt(np.einsum("ij,ij->i", w, w)), 1e-9)
                z = (q[12] - wn) / s
                st.update(w=w, wn=wn)
            big_phi = _cdf(z)
            cut = 1.0 - (1.0 - q[13]) * big_phi
            st.update(z=z, big_phi=big_phi)
        st["cut"] = cut
        self._q, self._st = np.array(q, copy=True), st
        return q[3] + pred * cut - self.ys

    def jacobian(self, q):
        if self._q is None or not np.array_equal(q, self._q):
            self.residual(q)
        st, big_r = self._st, self.big_r
        v, dist, s, amp, zs, sph, pred, cut = (
            st[k] for k in ("v", "dist", "s", "amp", "zs", "sph", "pred", "cut")
        )
        sgn = 1.0 if q[8] >= 0 else -1.0
        dsph = _pdf(zs) / s  # d sph / d(R − |x − c|)
        jac = np.empty((len(v), len(q)))
        cut_c = cut if self.kind == "plain" else cut[:, None]
        jac[:, 3] = 1.0
        jac[:, 4] = sph * cut
        jac[:, 5:8] = (sph * cut / big_r)[:, None] * v
        dpred_dc = -(sph / big_r)[:, None] * q[5:8] + ((amp * dsph) / dist)[:, None] * v
        dpred_ds = -amp * dsph * zs * sgn
        jac[:, :3] = dpred_dc * cut_c
        jac[:, 8] = dpred_ds * cut
        if self.kind == "plain":
            return jac
        z = st["z"]
        dcut = -(1.0 - q[13]) * _pdf(z) / s * pred  # pred · d cut / d(σ z)
        jac[:, 8] += dcut * (-z * sgn)
        jac[:, 13] = pred * st["big_phi"]
        if self.kind == "surface":
            n, vn = st["n"], st["vn"]
            jac[:, :3] -= dcut[:, None] * n
            jac[:, 9:12] = (dcut / st["m_norm"])[:, None] * (v - vn[:, None] * n)
            jac[:, 12] = -dcut
        else:
            jac[:, 9:12] = (dcut / st["wn"])[:, None] * st["w"]
            jac[:, 12] = dcut
        return jac


@dataclasses.dataclass
class _Fit:
    x: np.ndarray
    cost: float
    nfev: int
    status: int  # 1: converged, 0: out of evaluations


def _robust_cost(r, f_scale, loss):
    """scipy's robust cost ``½ Σ f² ρ((r/f)²)`` and the reweighting ``ρ'`` per residual."""
    z = (r / f_scale) ** 2
    if loss == "soft_l1":  # ρ(z) = 2(√(1 + z) − 1)
        root = np.sqrt(1.0 + z)
        return float(f_scale**2 * np.sum(root - 1.0)), 1.0 / root
    # cauchy: ρ(z) = ln(1 + z)
    return float(0.5 * f_scale**2 * np.sum(np.log1p(z))), 1.0 / (1.0 + z)


def _fit_robust(
    residual, jacobian, q0, lo=None, hi=None, f_scale=1.0, loss="soft_l1", max_nfev=None,
    ftol=_MODEL_TOL, xtol=_MODEL_TOL,
):  # fmt: skip
    """Minimise scipy's robust cost ``½ Σ f² ρ((r/f)²)`` (``loss`` "soft_l1" or "cauchy",
    ``least_squares``' ``cost``) of the residuals ``r(q)`` within the box ``lo ≤ q ≤ hi``:
    Levenberg-Marquardt on the reweighted normal equations (IRLS, weights ``ρ'``), damped in
    proportion to their diagonal (Marquardt's: the step does not depend on each parameter's
    units, as scipy's ``x_scale="jac"``), each step clipped to the box. The fits here have a
    few hundred residuals and 4-14 parameters, so a step is a small solve and scipy's ``trf``
    spends most of its time in its own per-step work; this reaches the same optimum
    (``tests/calibration/test_model_fit_speed.py``) in a fraction of the time
    (``benchmarks/bench_calibration.py``). ``max_nfev`` bounds the residual evaluations
    (``None``: 100 per parameter); it stops when a step moves no parameter by more than
    ``xtol`` (relative) or lowers the cost by less than ``ftol`` (relative), or when no
    damping finds a lower cost (a minimum)."""
    q = np.asarray(q0, dtype=float).copy()
    lo = np.full(len(q), -np.inf) if lo is None else np.asarray(lo, dtype=float)
    hi = np.full(len(q), np.inf) if hi is None else np.asarray(hi, dtype=float)
    q = np.clip(q, lo, hi)
    max_nfev = 100 * len(q) if max_nfev is None else int(max_nfev)
    r = residual(q)
    cost, w = _robust_cost(r, f_scale, loss)
    nfev, lam, status = 1, 1e-3, 0
    while nfev < max_nfev:
        jac = jacobian(q)
        wj = jac * w[:, None]
        a = wj.T @ jac
        g = wj.T @ r
        d = np.maximum(np.diag(a), 1e-12)
        accepted = False
        while nfev < max_nfev and lam <= 1e10:
            try:
                step = np.linalg.solve(a + lam * np.diag(d), -g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            qn = np.clip(q + step, lo, hi)
            rn = residual(qn)
            nfev += 1
            cost_n, w_n = _robust_cost(rn, f_scale, loss)
            if cost_n < cost:
                accepted = True
                break
            lam *= 4.0
        if not accepted:
            status = 1 if lam > 1e10 else 0  # no damping lowers the cost: a minimum
            break
        small_step = np.all(np.abs(qn - q) <= xtol * (xtol + np.abs(q)))
        small_drop = cost - cost_n <= ftol * cost
        q, r, cost, w = qn, rn, cost_n, w_n
        lam = max(lam / 3.0, 1e-12)
        if small_step or small_drop:
            status = 1
            break
    return _Fit(q, cost, nfev, status)


def fit_marker_model(
    voxels,
    spacing_mm,
    centre_dcs_mm,
    radius_mm: float = 5.0,
    shell_mm: float = 2.5,
    max_nfev: int | None = 40,
):
    """Centre (3,) DCS mm of one marker by fitting a model of its voxels (step 5, last).

    The voxels within ``shell_mm`` of the wall of a sphere of the known ``radius_mm`` around
    ``centre_dcs_mm`` (a centre good to ~1 mm) are fitted by the image of the marker:

    ``b + A(x) · Φ((R − |x − c|) / σ) · F(x)``

    with ``b`` the background, ``A(x) = a + g·(x − c)/R`` the fill's signal, varying
    linearly across the ball (a gradient of contrast), Φ the normal CDF, σ the blur (the
    voxel's box, fitted) and ``F`` a cut of the fill, one of three models: none (``F = 1``);
    a flat fluid surface, ``F = 1 − (1 − k) Φ((n·(x − c) − h)/σ)`` (a meniscus, air above:
    ``k ≈ 0``; a dark cap: ``k ≈ 0.25``); a bubble, ``F = 1 − (1 − k) Φ((ρ − |x − p|)/σ)``.
    The cut models start on the dim side of the first fit's gradient (a meniscus or a cap
    first shows as a gradient). Each is fitted with scipy's soft-L1 loss (scale 10 % of the
    contrast; ``_fit_robust``, which reaches ``least_squares``' optimum faster), an analytic
    Jacobian and at most ``max_nfev`` evaluations (``None``: 100 per parameter); the one with
    the least cost gives ``c``. Since the radius is fixed, a missing part of the fill cannot
    shrink the sphere; since the surface is modelled, its blurred corner with the wall does
    not pull the centre.

    Returns the centre (3,) DCS mm, or ``None`` when the box is cut by the field of view
    or holds no contrast.
    """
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

    def solve(kind, q0, lo_b=None, hi_b=None):
        model = _MarkerModel(xs, ys, big_r, kind)
        return _fit_robust(model.residual, model.jacobian, q0, lo_b, hi_b, scale, "soft_l1",
                           max_nfev)  # fmt: skip

    first = solve("plain", np.r_[c0, b0, a0, 0.0, 0.0, 0.0, sigma0])
    p = first.x
    best_cost, best = first.cost, p[:3]
    g = p[5:8]
    n0 = -g / max(float(np.linalg.norm(g)), 1e-9)  # the dim side
    free = np.full(12, np.inf)
    start = np.r_[p[:4], a0, 0.0, 0.0, 0.0, p[8]]
    fits = [
        ("surface", np.r_[start, n0, h, 0.2], np.r_[-free, -big_r, -0.5], np.r_[free, big_r, 1.0])
        for h in _SURFACE_STARTS_MM
    ]
    fits.append(
        ("bubble", np.r_[start, p[:3] + n0 * (big_r - 2.5), 2.5, 0.1],
         np.r_[-free, 1.0, -0.5], np.r_[free, 4.0, 1.0])
    )  # fmt: skip
    for kind, q0, lo_b, hi_b in fits:
        fit = solve(kind, q0, lo_b, hi_b)
        if fit.cost < best_cost:
            best_cost, best = fit.cost, fit.x[:3]
    return np.asarray(best, dtype=float)


def refine_centre(
    voxels, spacing_mm, centre_dcs_mm, settings: DetectionSettings | None = None, directions=None
):
    """Sub-voxel centre of one marker from its outer edge (step 5).

    A box around the coarse centre is lightly smoothed (``settings.refine_sigma_mm``). Rays
    are cast from the current centre; on each, the falling crossing of the half level
    between the marker (90th percentile inside the sphere) and the background (20th
    percentile just outside) nearest to the expected radius is one edge point. A sphere is
    fitted to the points with a robust loss, points off it by more than
    ``settings.inlier_mm`` are dropped, it is refitted, and the rays recast from the new
    centre (``settings.refine_iterations`` times). Since only the outer edge is used, a
    hollow, capped or bubbled marker is centred where the sphere is, and the side where the
    phantom touches (no falling edge there) simply gives no points. With
    ``settings.model_fit`` (default) the centre is then polished by ``fit_marker_model`` on
    the raw voxels (kept unless it fails or moves the centre by more than 1.5 mm).

    Parameters
    ----------
    voxels : (K, I, J) the scan.
    spacing_mm : (3,) voxel spacing.
    centre_dcs_mm : (3,) coarse centre, DCS mm.
    settings : detection settings (radius, rays, window, inlier distance).
    directions : (D, 3) ray directions (default: ``settings.n_rays`` Fibonacci directions).

    Returns (centre_dcs_mm (3,), radius_mm, n_inliers, rms_mm, ok). ``ok`` is False (and the
    coarse centre returned) when too few edge points lie on a sphere.
    """
    settings = settings or DetectionSettings()
    spacing = np.asarray(spacing_mm, dtype=float)
    directions = fibonacci_directions(settings.n_rays) if directions is None else directions
    centre0 = np.asarray(centre_dcs_mm, dtype=float)
    # a smoothed box around the marker: room for the rays plus the centre's movement
    reach = settings.radius_mm * 2 + settings.edge_window_mm + 1.5 + 3 * settings.refine_sigma_mm
    shape = np.asarray(voxels.shape)
    lo = np.clip(np.floor((centre0 - reach) / spacing).astype(int), 0, shape)
    hi = np.clip(np.ceil((centre0 + reach) / spacing).astype(int) + 1, 0, shape)
    if np.any(hi - lo < 3):
        return centre0, float("nan"), 0, float("nan"), False
    box = smooth(
        voxels[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], spacing, settings.refine_sigma_mm
    )
    origin = lo * spacing
    centre, radius = centre0 - origin, settings.radius_mm
    start = centre.copy()
    inliers = np.zeros((0, 3))
    if settings.edge_fit not in ("crossing", "step"):
        raise ValueError(f"edge_fit: expected 'crossing' or 'step', got {settings.edge_fit!r}")
    step_fit = settings.edge_fit == "step"
    neighbours = _ray_neighbours(directions, settings.level_neighbours) if step_fit else None
    for _ in range(settings.refine_iterations):
        if step_fit:
            pts, wts = _step_edges(
                box, spacing, centre, settings.radius_mm, settings, directions, neighbours
            )
        else:
            pts = _edge_points(box, spacing, centre, settings.radius_mm, settings, directions)
            wts = np.ones(len(pts))
        if len(pts) < 0.2 * len(directions):
            break
        slack, scale = settings.radius_slack_mm, 0.5 * settings.inlier_mm
        c, r = fit_sphere(pts, centre, radius, scale, slack, wts)
        res = np.linalg.norm(pts - c, axis=1) - r
        keep = np.abs(res) <= settings.inlier_mm
        if keep.sum() < 0.2 * len(directions):
            break
        c, r = fit_sphere(pts[keep], c, r, scale, slack, wts[keep])
        if settings.inner_mm is not None:
            # inner boundaries (a meniscus, a cap, a bubble at the wall) lie inside the
            # wall, never outside: drop the points inside the fit by more than inner_mm
            res = np.linalg.norm(pts - c, axis=1) - r
            inner = keep & (res >= -settings.inner_mm)
            if inner.sum() >= 0.2 * len(directions):
                keep = inner
                c, r = fit_sphere(pts[keep], c, r, scale, slack, wts[keep])
        if np.linalg.norm(c - start) > settings.radius_mm:
            break
        centre, radius, inliers = c, r, pts[keep]
    if len(inliers) == 0:
        return centre0, float("nan"), 0, float("nan"), False
    rms = float(np.sqrt(np.mean((np.linalg.norm(inliers - centre, axis=1) - radius) ** 2)))
    centre = centre + origin
    if settings.model_fit:
        model = fit_marker_model(
            voxels,
            spacing,
            centre,
            settings.radius_mm,
            settings.model_shell_mm,
            settings.model_max_nfev,
        )
        # the model refines a centre good to a voxel; a larger move is a failed fit
        if model is not None and np.linalg.norm(model - centre) <= 1.5:
            centre = model
    return centre, radius, len(inliers), rms, True


def refine_detection(
    volume: Volume,
    detection: Detection,
    indices=None,
    settings: DetectionSettings | None = None,
    cache: dict | None = None,
) -> Detection:
    """``detection`` with candidates ``indices`` (default: all) refined by ``refine_centre``.

    ``cache`` (a dict kept by the caller for one volume and one ``settings``) holds each
    refinement by its starting point: a candidate found again at the same peak (the next,
    lower threshold) is not refined twice.
    """
    settings = settings or DetectionSettings()
    indices = range(len(detection.candidates)) if indices is None else indices
    directions = fibonacci_directions(settings.n_rays)
    cands = list(detection.candidates)
    for i in indices:
        c = cands[i]
        key = tuple(np.asarray(c.peak_dcs_mm, dtype=float).tolist())
        if cache is not None and key in cache:
            centre, radius, n_pts, rms, ok = cache[key]
        else:
            centre, radius, n_pts, rms, ok = refine_centre(
                volume.voxels, volume.spacing_mm, c.peak_dcs_mm, settings, directions
            )
            if cache is not None:
                cache[key] = (centre, radius, n_pts, rms, ok)
        cands[i] = dataclasses.replace(
            c,
            centre_dcs_mm=centre if ok else c.centroid_dcs_mm,
            edge_points=n_pts,
            edge_rms_mm=rms,
            radius_mm=radius,
            refined=ok,
        )
    return dataclasses.replace(detection, candidates=tuple(cands))


# --------------------------------------------------------------------------------------
# the pipeline


def _phantom_centre(mask, spacing, marker_volume_vox):
    labels, n = ndi.label(mask)
    if n == 0:
        return None
    sizes = np.bincount(labels.ravel())[1:]
    big = int(np.argmax(sizes))
    if sizes[big] < 5 * marker_volume_vox:
        return None
    return np.asarray(ndi.center_of_mass(labels == big + 1)) * spacing


def detect_markers(
    volume: Volume, settings: DetectionSettings | None = None, workers: int = -1
) -> Detection:
    """Find marker candidates in a calibration scan (steps 1-6).

    Parameters
    ----------
    volume : the scan (any orientation and spacing).
    settings : ``DetectionSettings`` (defaults: the thesis's Ø10 mm sphere, 3 mm margin).
    workers : FFT worker threads (−1: all cores).

    Returns a ``Detection``: candidates (best first) with the thesis's centroid and the
    refined centre in DCS mm. Fewer than ``settings.expected_count`` candidates is not an
    error here; ``sunram_lab.calibration.calibrate`` decides what it can register.

    Examples
    --------
    >>> from sunram_lab.calibration import detect_markers          # doctest: +SKIP
    >>> detect_markers(volume).centres_dcs_mm.shape                # doctest: +SKIP
    (6, 3)
    """
    settings = settings or DetectionSettings()
    spacing = np.asarray(volume.spacing_mm, dtype=float)
    smoothed = smooth(volume.voxels, spacing, settings.gaussian_sigma_mm)
    otsu = otsu_threshold(smoothed)
    template = sphere_template(
        spacing, settings.marker_diameter_mm, settings.margin_mm, settings.shell_weight
    )
    # a perfect isolated marker on a binary image scores the sphere's (fractional) volume
    perfect = float(template[template > 0].sum())
    marker_vox = perfect
    attempts = []
    raw = []
    factor = settings.threshold_factors[0]
    mask = None
    for factor in settings.threshold_factors:
        mask = smoothed > otsu * factor
        score = match_template(mask, template, workers=workers) / perfect
        raw = candidates_from_score(
            score, spacing, settings.score_threshold, settings.max_candidates
        )
        attempts.append((float(factor), len(raw)))
        if len(raw) >= settings.expected_count:
            break
    candidates = tuple(
        Candidate(
            np.asarray(centroid),
            np.asarray(centroid),
            peak_score,
            n_vox,
            peak_dcs_mm=np.asarray(peak),
        )
        for centroid, peak, peak_score, n_vox in raw
    )
    detection = Detection(
        candidates=candidates,
        otsu_threshold=otsu,
        threshold=otsu * factor,
        threshold_factor=float(factor),
        attempts=tuple(attempts),
        phantom_centre_dcs_mm=_phantom_centre(mask, spacing, marker_vox),
    )
    return refine_detection(volume, detection, settings=settings) if settings.refine else detection
