"""Air and the field in the twin's real-time frames (issue 18): bubbles, the tracks of earlier
insertions, and the needle artefact's dependence on its angle to B0.

In gel and PVC phantoms air shows dark in every real-time frame that cuts it: round bubbles
trapped when the phantom was cast, and the air-filled track a needle leaves behind when it is
retracted (REFERENCES.md, "What the lab does that a clean simulator does not": "air bubbles
and the tracks of earlier insertions show as dark lines and blobs like the needle").

``Bubbles``
    round air bubbles fixed in the phantom (RBF), drawn once per procedure by
    ``draw_bubbles`` from the procedure's seed: Ø 1-4 mm, about half of them on the planned
    needle path (so the in-plane frames through the needle cut them), the rest within 15 mm of
    it, all inside the breast. World field ``imaging.bubbles_per_frame``.
``Air``
    what a frame darkens besides the needle: the bubbles and the tracks (polylines, RBF, the
    needle's radius). ``Air.darken`` multiplies the tissue signal of the frame by one minus the
    fraction of the slab that air fills along the normal through each pixel (exact chords of
    spheres and of cylinders, as the needle's void in ``world.realtime``), so a bubble is the same in
    every frame through it and fades as a plane leaves it. The tracks come from
    ``world.tissue.Tissue`` (world field ``tissue.track_after_retraction``).
``b0_scaled``
    the needle artefact at its angle θ to B0 (the scanner's z, PCS): the susceptibility field of
    a cylinder scales with sin θ (its dipole term ∝ Δχ·B0·sin²θ·a²/ρ², so the radius where it
    passes a threshold ∝ a·sin θ), so the void's radius and the bloom's scale with sin θ of the
    needle's tip segment, today's sizes being those of a needle at right angles to B0. The void
    is never narrower than the needle itself (Ø 2.1 mm titanium gives no signal, thesis II-B).
    World field ``imaging.artefact_width_b0_dependent``.
``cylinders_fraction``, ``sphere_fraction``
    the share of each pixel's slab that a polyline of cylinders or a ball fills (the tracks, the
    bubbles, and the needle's void and bloom in ``world.realtime``).
``pixel_blocks``, ``segments_near``
    the pixel blocks about each piece of a shape's projection that its slab chords can reach,
    and the pieces that reach the slab at all (the tracks here and the needle's void in
    ``world.realtime`` are evaluated only there).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import frames
from .scene import Scene

__all__ = [
    "NEEDLE_RADIUS_MM",
    "BUBBLE_DIAMETER_MM",
    "Bubbles",
    "draw_bubbles",
    "Air",
    "b0_sine",
    "b0_scaled",
    "cylinders_fraction",
    "sphere_fraction",
    "pixel_blocks",
    "segments_near",
]

#: the 14 G titanium needle's radius (thesis II-B: Ø 2.1 mm), mm: the narrowest void, and a
#: track's radius
NEEDLE_RADIUS_MM = 1.05
#: the bubbles' diameters, mm (issue 18: 1-4 mm)
BUBBLE_DIAMETER_MM = (1.0, 4.0)
#: the bubbles off the path lie within this distance of it, mm
BUBBLE_SPREAD_MM = 15.0
B0_PCS = np.array([0.0, 0.0, 1.0])


@dataclasses.dataclass(frozen=True, eq=False)
class Bubbles:
    """Round air bubbles fixed in the phantom.

    Attributes
    ----------
    centres_rbf_mm : (n, 3) RBF mm.
    radii_mm : (n,) mm.
    """

    centres_rbf_mm: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    radii_mm: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))

    def __post_init__(self):
        c = np.array(self.centres_rbf_mm, float).reshape(-1, 3)
        r = np.array(self.radii_mm, float).reshape(-1)
        if len(c) != len(r):
            raise ValueError(f"bubbles: {len(c)} centres for {len(r)} radii")
        c.setflags(write=False)
        r.setflags(write=False)
        object.__setattr__(self, "centres_rbf_mm", c)
        object.__setattr__(self, "radii_mm", r)

    def __len__(self) -> int:
        return len(self.radii_mm)


def draw_bubbles(rng: np.random.Generator, scene: Scene, count: int, path_rbf=None) -> Bubbles:
    """``count`` bubbles in the scene's breast (module docstring), drawn from ``rng``.

    Parameters
    ----------
    path_rbf : ((3,), (3,)) the planned needle path, entry then target, RBF mm: ⌈count/2⌉
        bubbles are centred on it (between 15 % and 85 % of the way, within 0.5 mm of the
        line), the rest within ``BUBBLE_SPREAD_MM`` of it. None: all uniform in the breast.
    """
    count = int(count)
    if count <= 0:
        return Bubbles()
    br = scene.breast
    if br is None:
        raise ValueError("bubbles: the scene has no breast to hold them")
    radii = rng.uniform(*BUBBLE_DIAMETER_MM, size=count) / 2.0
    on_path = (count + 1) // 2 if path_rbf is not None else 0
    centres = []
    for k in range(count):
        for _ in range(1000):
            if path_rbf is not None:
                a, b = (np.asarray(p, float) for p in path_rbf)
                c = a + rng.uniform(0.15, 0.85) * (b - a)
                spread = 0.5 if k < on_path else BUBBLE_SPREAD_MM
                v = rng.standard_normal(3)
                c = c + spread * rng.uniform(0.0, 1.0) ** (1 / 3) * v / np.linalg.norm(v)
            else:
                c = rng.uniform(br.centre_rbf_mm - br.semi_axes_mm, br.centre_rbf_mm + br.semi_axes_mm)
            if _in_breast(br, c):
                break
        centres.append(c)
    return Bubbles(np.array(centres), radii)


def _in_breast(br, c) -> bool:
    return bool(
        np.sum(((c - br.centre_rbf_mm) / br.semi_axes_mm) ** 2) < 1.0 and c[1] <= br.base_y_mm
    )


@dataclasses.dataclass(frozen=True, eq=False)
class Air:
    """The air a frame shows besides the needle (module docstring).

    Attributes
    ----------
    bubbles : ``Bubbles`` (RBF).
    tracks : tuple of (m, 3) polylines, RBF mm: the tracks of earlier insertions.
    track_radius_mm : a track's radius (the needle's, ``NEEDLE_RADIUS_MM``).
    """

    bubbles: Bubbles = Bubbles()
    tracks: tuple = ()
    track_radius_mm: float = NEEDLE_RADIUS_MM

    def __bool__(self) -> bool:
        return bool(len(self.bubbles) or self.tracks)

    def darken(self, tissue: np.ndarray, plane, rbf_from_pcs) -> np.ndarray:
        """``tissue`` (rows, cols), the frame's tissue signal at ``plane`` (PCS, the true
        ``rbf_from_pcs``), with the air's share of each pixel's slab removed (in place)."""
        if not self:
            return tissue
        pcs_from_rbf = frames.invert(frames.check_transform(rbf_from_pcs, "rbf_from_pcs"))
        half = max(plane.thickness_mm, 1e-9) / 2.0
        if len(self.bubbles):
            centres = frames.apply(pcs_from_rbf, self.bubbles.centres_rbf_mm)
            rc, off = plane.pixel_from_pcs(centres)
            for c, r, px, u in zip(centres, self.bubbles.radii_mm, rc, off, strict=True):
                if abs(u) >= r + half:
                    continue
                box = _box(plane, px[None], r + 1.0)
                if box is None:
                    continue
                lo, hi = box
                frac = sphere_fraction(_grid(plane, lo, hi), plane.normal, c, r, half)
                tissue[lo[0] : hi[0], lo[1] : hi[1]] *= (1.0 - frac).reshape(hi - lo)
        for track in self.tracks:
            pts_pcs = frames.apply(pcs_from_rbf, np.asarray(track, float))
            rc, off = plane.pixel_from_pcs(pts_pcs)
            if np.all(off > self.track_radius_mm + half) or np.all(off < -self.track_radius_mm - half):
                continue
            box = _box(plane, rc, self.track_radius_mm + plane.thickness_mm)
            if box is None:
                continue
            lo, hi = box
            grid = (tuple(hi - lo), rc - lo, off, plane.pixel_spacing_mm)
            frac = cylinders_fraction(_grid(plane, lo, hi), plane.normal, pts_pcs,
                                      self.track_radius_mm, half, grid=grid)
            tissue[lo[0] : hi[0], lo[1] : hi[1]] *= (1.0 - frac).reshape(hi - lo)
        return tissue


def _overlap(u_lo, u_hi, half):
    """Length of [u_lo, u_hi] ∩ [−half, half] (0 if empty)."""
    return np.clip(np.minimum(u_hi, half) - np.maximum(u_lo, -half), 0.0, None)


def sphere_fraction(points, normal, centre, radius, half) -> np.ndarray:
    """(n,) the share of the slab ``|u| <= half`` along ``normal`` through each of ``points``
    (n, 3) that a ball (``centre`` (3,), ``radius``) fills: the normal line through a point
    cuts the ball in the chord ``u0 ± h`` (``u0`` the ball's centre along the line, ``h`` from
    the point's distance to the centre across it), clipped to the slab. A bubble here and the
    needle's bloom in ``world.realtime``."""
    w = points - centre
    u0 = -(w @ normal)
    perp2 = np.einsum("ij,ij->i", w, w) - u0 * u0
    ok = perp2 < radius * radius
    h = np.sqrt(np.where(ok, radius * radius - perp2, 0.0))
    return np.where(ok, _overlap(u0 - h, u0 + h, half), 0.0) / (2 * half)


def _grid(plane, lo, hi) -> np.ndarray:
    """(n, 3) PCS points of the pixels rows lo[0]:hi[0], cols lo[1]:hi[1] (row-major)."""
    dr, dc = plane.pixel_spacing_mm
    m = plane.pcs_from_ics
    rows = np.arange(lo[0], hi[0], dtype=float) * dr
    cols = np.arange(lo[1], hi[1], dtype=float) * dc
    g = m[:3, 3] + rows[:, None, None] * m[:3, 1] + cols[None, :, None] * m[:3, 0]
    return g.reshape(-1, 3)


def cylinders_fraction(points, normal, polyline, radius, half, *, grid=None) -> np.ndarray:
    """Fraction (n,) of the slab [−half, half] along ``normal`` through each point (n, 3) that
    the cylinders of ``radius`` about the polyline's segments fill (the largest over segments):
    along p + u·n the squared distance to a segment's axis is a quadratic in u; its roots bound
    the chord. A segment along the normal is a disc: 1 inside its radius, 0 outside.

    ``grid`` (optional): ``(shape, rc, offset, spacing)`` when the points are a (h, w) block of
    pixel centres of the plane (row-major): ``rc`` (m, 2) the polyline's fractional pixels in
    that block, ``offset`` (m,) its distances from the plane, ``spacing`` (row, col) mm. Then
    each segment is evaluated only on the pixels within radius + half (+ one pixel) of its
    projection, and not at all when it lies farther than radius + half (+ 0.5 mm) off the slab
    on one side (``segments_near``): no other pixel's chord meets it, so the fractions are the
    same, value for value, as over every point.

    Every (pixel, segment) pair is one element of flat arrays (no loop over segments: the
    needle's void and the tracks have tens of segments each, a few hundred pixels apart), each
    pair's arithmetic elementwise, so it does not depend on which pairs are evaluated together
    (the grid's and the whole box's values agree exactly); the segments' own quantities are
    computed once over the whole polyline either way.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    poly = np.asarray(polyline, dtype=float).reshape(-1, 3)
    normal = np.asarray(normal, dtype=float)
    frac = np.zeros(len(pts))
    if len(poly) < 2 or not len(pts):
        return frac
    seg = poly[1:] - poly[:-1]
    length = np.sqrt(seg[:, 0] * seg[:, 0] + seg[:, 1] * seg[:, 1] + seg[:, 2] * seg[:, 2])
    real = length >= 1e-9
    d_all = seg / np.where(real, length, 1.0)[:, None]
    nd = d_all[:, 0] * normal[0] + d_all[:, 1] * normal[1] + d_all[:, 2] * normal[2]
    m_all = normal[None, :] - nd[:, None] * d_all  # the normal's part across each segment
    mm_all = m_all[:, 0] * m_all[:, 0] + m_all[:, 1] * m_all[:, 1] + m_all[:, 2] * m_all[:, 2]
    if grid is not None:
        shape, rc, offset, spacing = grid
        blocks, todo = segments_near(shape, rc, offset, spacing, radius + half)
        cols = int(shape[1])
        parts = [(i, blocks[i]) for i in todo if real[i]]
        if not parts:
            return frac
        idx = np.concatenate([
            (np.arange(r.start, r.stop)[:, None] * cols + np.arange(c.start, c.stop)).ravel()
            for _, (r, c) in parts
        ])  # fmt: skip
        sid = np.repeat([i for i, _ in parts], [(r.stop - r.start) * (c.stop - c.start)
                                                for _, (r, c) in parts])  # fmt: skip
        _pairs_fraction(frac, pts, idx, sid, poly, d_all, length, m_all, mm_all, radius, half)
    else:
        segs = np.flatnonzero(real)
        step = max(1, 200_000 // len(pts))  # pairs per batch
        for k in range(0, len(segs), step):
            sid = np.repeat(segs[k : k + step], len(pts))
            idx = np.tile(np.arange(len(pts)), min(step, len(segs) - k))
            _pairs_fraction(frac, pts, idx, sid, poly, d_all, length, m_all, mm_all, radius, half)
    return np.minimum(frac, 1.0)


def _pairs_fraction(frac, pts, idx, sid, poly, d_all, length, m_all, mm_all, radius, half):
    """``cylinders_fraction`` of the pairs (point ``idx``, segment ``sid``), into ``frac`` (the
    largest per point)."""
    d = d_all[sid]
    w = pts[idx] - poly[sid]
    t = w[:, 0] * d[:, 0] + w[:, 1] * d[:, 1] + w[:, 2] * d[:, 2]
    on = (t >= 0.0) & (t <= length[sid])  # beside the segment, not beyond its ends
    if not on.any():
        return
    idx, sid, w, t, d = idx[on], sid[on], w[on], t[on], d[on]
    rv = w - t[:, None] * d  # the radial vector
    m, mm = m_all[sid], mm_all[sid]
    rm = rv[:, 0] * m[:, 0] + rv[:, 1] * m[:, 1] + rv[:, 2] * m[:, 2]
    rr = rv[:, 0] * rv[:, 0] + rv[:, 1] * rv[:, 1] + rv[:, 2] * rv[:, 2]
    r2 = radius * radius
    along = mm < 1e-12  # along the normal: a disc
    mm_ = np.where(along, 1.0, mm)
    disc = rm * rm - mm_ * (rr - r2)
    sq = np.sqrt(np.where(disc > 0, disc, 0.0))  # no root: an empty chord (u_lo = u_hi)
    ov = _overlap((-rm - sq) / mm_, (-rm + sq) / mm_, half) / (2 * half)
    ov = np.where(along, np.where(rr <= r2, 1.0, 0.0), ov)
    np.maximum.at(frac, idx, ov)


def pixel_blocks(shape, lo, hi) -> list:
    """The (row, col) slices of a (h, w) block covering fractional pixels [lo, hi] (k, 2) each
    (None: outside), each at least two pixels (numpy's matrix-vector product of one row rounds
    otherwise than of several: two keep every value as it is over the whole block)."""
    h, w = int(shape[0]), int(shape[1])
    first = np.maximum(np.floor(lo).astype(int), 0).tolist()
    last = np.minimum(np.ceil(hi).astype(int) + 1, [h, w]).tolist()
    out = []
    for (r0, c0), (r1, c1) in zip(first, last, strict=True):
        if r1 <= r0 or c1 <= c0:
            out.append(None)
            continue
        if (r1 - r0) * (c1 - c0) < 2:
            if c1 < w:
                c1 += 1
            elif c0 > 0:
                c0 -= 1
            elif r1 < h:
                r1 += 1
            elif r0 > 0:
                r0 -= 1
        out.append((slice(r0, r1), slice(c0, c1)))
    return out


def segments_near(shape, rc, offset, spacing, reach_mm) -> tuple[list, list]:
    """Which segments of a polyline can darken a pixel of a (h, w) plane, and where:
    ``(blocks, todo)`` with ``blocks[i]`` the ``pixel_blocks`` slices within ``reach_mm`` (+ one
    pixel) of segment i's projection (``rc`` (m, 2) the polyline's fractional pixels,
    ``spacing`` (row, col) mm) and ``todo`` the segments that have a block and do not lie
    farther than ``reach_mm`` (+ 0.5 mm) off the slab on one side (``offset`` (m,) the points'
    distances from the plane, mm): no pixel's chord meets the others."""
    reach_px = reach_mm / np.asarray(spacing, float) + 1.0
    blocks = pixel_blocks(shape, np.minimum(rc[:-1], rc[1:]) - reach_px,
                          np.maximum(rc[:-1], rc[1:]) + reach_px)  # fmt: skip
    clear = reach_mm + 0.5
    off = np.asarray(offset, float)
    away = ((off[:-1] > clear) & (off[1:] > clear)) | ((off[:-1] < -clear) & (off[1:] < -clear))
    return blocks, [i for i in range(len(rc) - 1) if blocks[i] is not None and not away[i]]


def _box(plane, rc, reach_mm):
    """(lo, hi) pixel rows/cols about the pixel positions ``rc`` (k, 2), clipped; None if
    empty."""
    rows, cols = plane.shape
    pad = reach_mm / plane.pixel_spacing_mm + 2
    lo = np.clip(np.floor(rc.min(axis=0) - pad).astype(int), 0, [rows, cols])
    hi = np.clip(np.ceil(rc.max(axis=0) + pad).astype(int) + 1, 0, [rows, cols])
    return (lo, hi) if np.all(hi > lo) else None


def b0_sine(needle_pcs) -> float:
    """sin of the angle between the needle's tip segment (a PCS polyline (m, 3)) and B0."""
    d = np.asarray(needle_pcs[-1], float) - np.asarray(needle_pcs[-2], float)
    d = d / np.linalg.norm(d)
    return float(np.linalg.norm(np.cross(d, B0_PCS)))


def b0_scaled(artefact, needle_pcs):
    """``artefact`` (a ``world.realtime.NeedleArtefact``) at the needle's angle to B0 (module
    docstring): the void's radius and the bloom's times sin θ, the void never below
    ``NEEDLE_RADIUS_MM`` (nor above its own)."""
    s = b0_sine(needle_pcs)
    void = max(min(NEEDLE_RADIUS_MM, artefact.void_radius_mm), artefact.void_radius_mm * s)
    return dataclasses.replace(
        artefact, void_radius_mm=void, bloom_radius_mm=artefact.bloom_radius_mm * s,
        b0_dependent=False,
    )
