"""Real-time needle frames written independently of the twin (no ``sunram_lab`` import at all).

The twin's frames (``sunram_lab.world.realtime``) are what the segmenters were built on; a
segmenter judged only there is judged on its own assumptions. This generator draws frames from
a separate, deliberately different model of what a lab's real-time magnitude slice shows:

- **Tissue.** A lobulated breast outline (a disc with a few random harmonics of its radius and a
  flat chest-wall cut on one side), signal 1 with smooth shading (a linear coil gradient and
  two broad Gaussian bumps, together ±20 %); air 0.
- **The needle** (optional): a straight void from where its line enters the tissue to a known
  tip, radius ``void_radius_mm`` (0.9–1.6 mm), leaving ``void_signal`` (0.05–0.35) of the
  tissue,
  with anti-aliased edges; a round bloom (radius 0–3.5 mm) centred at the tip plus
  ``bloom_offset_mm`` (along, across the needle). The void multiplies the tissue, so in air it
  is invisible, as on the scanner.
- **Bubbles**: round dark discs 1–4 mm across (signal 0–0.1 of the tissue), anywhere in the
  tissue, some placed on or beside the needle's (or the hint's) path.
- **Tracks** of earlier insertions: straight dark lines from the tissue's edge inwards,
  radius 0.5–1.5 mm, leaving 0.15–0.6 of the signal, no bloom; some parallel to the hinted
  needle 3–10 mm beside it.
- **Imaging**: a Gaussian point spread of 0.6 px, Rician magnitude noise (σ = 1/SNR per
  channel, SNR 6–20), anisotropic pixels, the needle at any angle in the image.

Every frame comes with a **hint** as the loop gives one: the expected tip and base (pixels),
the true ones moved by a few mm (or, for a needle-free frame, where the needle was expected).

``no_needle_set(seed)`` is the 24-frame set of frames with no needle in them (8 not yet
inserted, 8 still in air in front of the breast, 8 out of the slice), each with a hint and
distractors near it; ``needle_set(seed, n)`` frames with a needle and a known tip.

Positions are (row, col) in mm, origin at pixel (0, 0)'s centre; pixel = mm / spacing.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

__all__ = ["Frame", "make_frame", "no_needle_set", "needle_set", "SPACINGS_MM"]

#: pixel spacings (Δrow, Δcol) mm the sets cycle through: square and anisotropic
SPACINGS_MM = ((1.171875, 1.171875), (1.4, 1.0), (0.9, 1.25), (1.0, 1.0))


@dataclasses.dataclass(frozen=True, eq=False)
class Frame:
    """One generated frame.

    Attributes
    ----------
    pixels : (rows, cols) float32 magnitude.
    spacing_mm : (Δrow, Δcol).
    hint : (tip_px, base_px) the loop's expected needle.
    tip_px, entry_px : the true tip and entry into tissue (None without a needle in the slice).
    kind : what the frame shows ("needle", "not inserted", "in air", "out of slice").
    snr : its SNR.
    """

    pixels: np.ndarray
    spacing_mm: np.ndarray
    hint: tuple
    tip_px: np.ndarray | None
    entry_px: np.ndarray | None
    kind: str
    snr: float
    bloom_radius_mm: float = 0.0
    bloom_offset_mm: tuple = (0.0, 0.0)


def _grid(shape, sp):
    r = np.arange(shape[0], dtype=np.float32)[:, None] * np.float32(sp[0])
    c = np.arange(shape[1], dtype=np.float32)[None, :] * np.float32(sp[1])
    return r, c


def _breast(rng, shape, sp):
    """(tissue signal (rows, cols), centre mm, inside(points) -> bool)."""
    r, c = _grid(shape, sp)
    fov = np.asarray(shape) * sp
    centre = fov / 2 + rng.uniform(-15, 15, 2)
    r0 = rng.uniform(42, 62)
    harm = [(k, rng.uniform(0, 0.06), rng.uniform(0, 2 * np.pi)) for k in (2, 3, 5)]
    cut_angle = rng.uniform(0, 2 * np.pi)
    cut_at = r0 * rng.uniform(0.55, 0.8)
    cut_dir = np.array([np.cos(cut_angle), np.sin(cut_angle)])

    def inside(pr, pc):
        dr, dc = pr - centre[0], pc - centre[1]
        th = np.arctan2(dr, dc)
        rad = r0 * (1 + sum(a * np.cos(k * th + ph) for k, a, ph in harm))
        return (np.hypot(dr, dc) < rad) & (dr * cut_dir[0] + dc * cut_dir[1] < cut_at)

    mask = inside(r, c).astype(np.float32)
    g = rng.normal(0, 1, 2)
    g = 0.1 * g / max(np.linalg.norm(g), 1e-9)
    shade = 1.0 + g[0] * (r - centre[0]) / r0 + g[1] * (c - centre[1]) / r0
    for _ in range(2):
        m = centre + rng.uniform(-r0, r0, 2)
        w = rng.uniform(0.4, 1.0) * r0
        shade += rng.uniform(-0.1, 0.1) * np.exp(-((r - m[0]) ** 2 + (c - m[1]) ** 2) / (2 * w * w))
    return (mask * shade).astype(np.float32), centre, r0, inside


def _entry(inside, tip, u, step=0.25, reach=200.0):
    """The last air -> tissue crossing before ``tip`` going back along -u (mm), or None."""
    t = np.arange(0.0, reach, step)
    pts = tip[None, :] - t[:, None] * u[None, :]
    ins = inside(pts[:, 0], pts[:, 1])
    if not ins[0]:
        return None
    out = np.flatnonzero(~ins)
    if not len(out):
        return pts[-1]
    return 0.5 * (pts[out[0]] + pts[out[0] - 1])


def _segment_distance(r, c, a, b):
    ab = b - a
    L2 = float(ab @ ab)
    t = np.clip(((r - a[0]) * ab[0] + (c - a[1]) * ab[1]) / max(L2, 1e-12), 0, 1)
    return np.hypot(r - (a[0] + t * ab[0]), c - (a[1] + t * ab[1]))


def _soft(dist, radius, px):
    """Anti-aliased coverage of a shape at distance ``dist`` from its axis/centre."""
    return np.clip((radius - dist) / px + 0.5, 0.0, 1.0)


def _darken(gain, cover, residual):
    np.multiply(gain, 1.0 - cover * (1.0 - residual), out=gain)


def _point_in_tissue(rng, inside, centre, r0, margin=0.75):
    for _ in range(200):
        p = centre + rng.uniform(-r0 * margin, r0 * margin, 2)
        if inside(np.array([p[0]]), np.array([p[1]]))[0]:
            return p
    return centre.copy()


def make_frame(
    rng: np.random.Generator,
    *,
    kind: str = "needle",
    shape=(256, 256),
    spacing_mm=(1.171875, 1.171875),
    snr: float = 10.0,
    depth_mm: float | None = None,
    bloom_radius_mm: float | None = None,
    bloom_offset_mm=(0.0, 0.0),
    bubbles: int | None = None,
    tracks: int | None = None,
    hint_sd_mm: float = 2.0,
    track_beside_hint: bool | None = None,
    bubble_beside_tip: bool = False,
    void_radius_mm: float | None = None,
    void_signal: float | None = None,
    track_offset_mm=None,
    track_look=None,
    noise_rng: np.random.Generator | None = None,
) -> Frame:
    """One frame (module docstring). ``kind``: "needle", "not inserted", "in air",
    "out of slice"; the other arguments fix what is otherwise drawn: ``track_offset_mm``
    (across, depth) of the first track from this needle's entry, ``track_look`` its (radius
    mm, residual signal); ``noise_rng`` draws the
    noise (then the same ``rng`` seed with another ``depth_mm`` is the same phantom, the needle
    advanced: a sequence through one plane)."""
    sp = np.asarray(spacing_mm, dtype=float)
    px = float(sp.min())
    tissue, centre, r0, inside = _breast(rng, shape, sp)
    r, c = _grid(shape, sp)
    gain = np.ones(shape, np.float32)
    # the (would-be) needle: a direction, a tip at depth_mm from the entry
    ang = rng.uniform(0, 2 * np.pi)
    u = np.array([np.sin(ang), np.cos(ang)])
    v = np.array([-u[1], u[0]])
    depth = rng.uniform(12, 45) if depth_mm is None else float(depth_mm)
    # the entry: where the line through the centre region meets the edge, coming along u
    aim = _point_in_tissue(rng, inside, centre, r0, 0.3)
    entry = _entry(inside, aim, u)
    tip = entry + depth * u
    if not inside(np.array([tip[0]]), np.array([tip[1]]))[0]:  # too deep for this breast
        tip = entry + 0.5 * np.linalg.norm(aim - entry) * u
    if kind == "in air":  # the tip in front of the breast
        tip = entry - rng.uniform(3, 20) * u
    hint_tip = tip + rng.normal(0, hint_sd_mm, 2)
    hint_base = (entry if kind != "in air" else tip - 20 * u) + rng.normal(0, hint_sd_mm, 2)
    rb = rng.choice([0.0, 2.0, 2.5, 3.0, 3.5]) if bloom_radius_mm is None else bloom_radius_mm
    has_needle = kind == "needle"
    if has_needle:
        rv = rng.uniform(0.9, 1.6) if void_radius_mm is None else void_radius_mm
        res = rng.uniform(0.05, 0.35) if void_signal is None else void_signal
        start = entry - 30 * u  # into the air: invisible there
        _darken(gain, _soft(_segment_distance(r, c, start, tip), rv, px), res)
        if rb > 0:
            bc = tip + bloom_offset_mm[0] * u + bloom_offset_mm[1] * v
            _darken(gain, _soft(np.hypot(r - bc[0], c - bc[1]), rb, px), min(res, 0.1))
    # distractors
    n_tracks = int(rng.integers(0, 3)) if tracks is None else tracks
    beside = (rng.random() < 0.6) if track_beside_hint is None else track_beside_hint
    for k in range(n_tracks):
        off = rng.choice([-1, 1]) * rng.uniform(3.5, 10.0)
        t_depth = rng.uniform(depth - 8, depth + 20)
        if k == 0 and track_offset_mm is not None:
            off, t_depth = track_offset_mm
        if k == 0 and beside:  # an earlier insertion beside this one, parallel
            t_end = entry + off * v + t_depth * u
            t_u = u + rng.normal(0, 0.03, 2)
        else:
            t_end = _point_in_tissue(rng, inside, centre, r0, 0.7)
            a = rng.uniform(0, 2 * np.pi)
            t_u = np.array([np.sin(a), np.cos(a)])
        t_u /= np.linalg.norm(t_u)
        if not inside(np.array([t_end[0]]), np.array([t_end[1]]))[0]:
            continue
        t_entry = _entry(inside, t_end, t_u)
        t_r, t_res = rng.uniform(0.5, 1.5), rng.uniform(0.15, 0.6)
        if k == 0 and track_look is not None:
            t_r, t_res = track_look
        _darken(gain, _soft(_segment_distance(r, c, t_entry - 5 * t_u, t_end), t_r, px), t_res)
    n_bub = int(rng.integers(0, 7)) if bubbles is None else bubbles
    for k in range(n_bub):
        rad = rng.uniform(0.5, 2.0)
        if k < 2:  # on or beside the path (from the entry in)
            along = rng.uniform(0, 60)
            p = entry + along * u + rng.choice([0.0, 1.0]) * rng.uniform(3, 8) * v * rng.choice(
                [-1, 1]
            )
        else:
            p = _point_in_tissue(rng, inside, centre, r0, 0.9)
        _darken(gain, _soft(np.hypot(r - p[0], c - p[1]), rad, px), rng.uniform(0.0, 0.1))
    if bubble_beside_tip:
        p = tip + rng.uniform(4.0, 6.0) * v * rng.choice([-1, 1]) + rng.uniform(-2, 4) * u
        _darken(gain, _soft(np.hypot(r - p[0], c - p[1]), 1.8, px), 0.02)
    signal = tissue * gain
    signal = cv2.GaussianBlur(signal, (0, 0), 0.6)
    sigma = np.float32(1.0 / snr)
    noise = (rng if noise_rng is None else noise_rng).standard_normal((2,) + tuple(shape))
    noise = noise.astype(np.float32) * sigma
    pixels = np.hypot(signal + noise[0], noise[1]).astype(np.float32)
    tip_px = tip / sp if has_needle else None
    entry_px = entry / sp if has_needle else None
    return Frame(
        pixels,
        sp,
        (hint_tip / sp, hint_base / sp),
        tip_px,
        entry_px,
        kind,
        float(snr),
        float(rb) if has_needle else 0.0,
        tuple(bloom_offset_mm),
    )


_SNRS = (6.0, 10.0, 14.0, 20.0)


def no_needle_set(seed: int = 2024, per_kind: int = 8) -> list[Frame]:
    """``3 × per_kind`` frames with no needle in the slice (not inserted, in air, out of the
    slice), with hints and with distractors: every frame has 1–2 tracks (the first parallel
    to the hint, 3.5–10 mm beside it, in two frames of three) and 1–6 bubbles (two on or beside
    the hinted path); SNR cycles 6, 10, 14, 20, spacings cycle ``SPACINGS_MM``."""
    rng = np.random.default_rng(seed)
    out = []
    for kind in ("not inserted", "in air", "out of slice"):
        for i in range(per_kind):
            out.append(
                make_frame(
                    rng,
                    kind=kind,
                    snr=_SNRS[i % 4],
                    spacing_mm=SPACINGS_MM[len(out) % 4],
                    tracks=1 + i % 2,
                    bubbles=1 + int(rng.integers(0, 6)),
                    track_beside_hint=(i % 3 != 2),
                )
            )
    return out


def needle_set(seed: int = 7, n: int = 24, **kw) -> list[Frame]:
    """``n`` frames with a needle (random bloom 0–3.5 mm, depth 12–45 mm) and distractors away
    from it by chance only (no track placed beside the needle), SNR and spacing cycled."""
    rng = np.random.default_rng(seed)
    kw.setdefault("track_beside_hint", False)
    return [
        make_frame(rng, snr=_SNRS[i % 4], spacing_mm=SPACINGS_MM[i % 4], **kw) for i in range(n)
    ]
