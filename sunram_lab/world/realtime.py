"""The twin's real-time 2D frames: the phantom scene resliced at a ``ScanPlane`` (thesis II-F).

A frame is rendered in four steps, all vectorised over the 256 × 256 pixels:

1. **Tissue.** Every pixel centre goes PCS -> RBF through the *true* calibration and
   ``scene.intensity_rbf`` gives the noise-free signal (PVC = 1, lesions, markers, air = 0);
   a Gaussian point-spread of ``psf_sigma_px`` smooths the hard edges.
2. **Needle.** A titanium needle gives no signal of its own; it shows as a susceptibility void
   (a dark band a few mm wide, ``NeedleArtefact.void_radius_mm``) *where tissue surrounds it*:
   the void multiplies the tissue signal, so in air (signal 0) it is invisible. At the tip
   the artefact blooms into a ball (``bloom_radius_mm``). The void is computed as the
   fraction of the slab (``ScanPlane.thickness_mm``) that each shape fills along the normal
   through the pixel (exact chords of a cylinder per needle segment and of the ball), so a
   needle partly out of the slice fades, as it does on the scanner. ``offset_mm`` shifts the
   whole artefact in-plane from the physical needle (passive artefacts sit off the needle:
   error is always measured against the physical needle, which the frame's ``truth`` keeps).
3. **Noise.** Rician magnitude noise, σ = 1 / ``snr`` per channel (PVC = 1).
4. **Time.** ``RealtimeSequence`` stamps the frame: acquisition every ``frame_interval_s``
   (default 1/30 s: the thesis's "interactive imaging of a slice at up to 30 Hz", I), delivery
   ``latency`` later, uniform in 150-350 ms by default (image-based tracking latency reported
   for real-time MRI), never out of order.

SNR: the thesis gives no figure for its real-time slices. ``REALTIME_SNR = 10`` is used as
"the thesis's SNR" here (a low-resolution real-time FLASH/bSSFP slice of a PVC phantom); the
segmentation study also reports 6 and 20.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from .. import frames
from ..errors import FeedbackError
from ..feedback.scanplane import ScanPlane
from .artefacts import cylinders_fraction, pixel_blocks, sphere_fraction
from .scene import Scene, intensity_rbf, intensity_xyz

__all__ = [
    "REALTIME_SNR",
    "Needle",
    "NeedleArtefact",
    "RealtimeSequence",
    "RealtimeSettings",
    "FrameTruth",
    "RealtimeFrame",
    "tissue_image",
    "render_frame",
    "render_frames",
    "tissue_entry_rbf",
    "rounded_plane",
]

#: The SNR of the twin's real-time slices (PVC signal over per-channel noise σ), see module doc.
REALTIME_SNR = 10.0


@dataclasses.dataclass(frozen=True, eq=False)
class Needle:
    """The physical needle in RBF: a polyline from the hub side to the tip.

    Attributes
    ----------
    points_rbf_mm : (m, 3), m ≥ 2, RBF mm; the last point is the tip.
    """

    points_rbf_mm: np.ndarray

    def __post_init__(self):
        p = frames.check_points(self.points_rbf_mm, "points_rbf_mm")
        if p.ndim != 2 or len(p) < 2:
            raise FeedbackError(f"points_rbf_mm: expected (m ≥ 2, 3) needle points, got {p.shape}")
        p = p.copy()
        p.setflags(write=False)
        object.__setattr__(self, "points_rbf_mm", p)
        object.__setattr__(self, "_memo", {})  # sample() and tissue_entry_rbf, per needle

    @classmethod
    def straight(cls, tip_rbf_mm, direction_rbf, length_mm: float = 150.0) -> Needle:
        """A straight needle ending at ``tip_rbf_mm``, pointing along ``direction_rbf``."""
        tip = np.asarray(tip_rbf_mm, dtype=float)
        d = np.asarray(direction_rbf, dtype=float)
        d = d / np.linalg.norm(d)
        return cls(np.stack([tip - length_mm * d, tip]))

    @property
    def tip_rbf_mm(self) -> np.ndarray:
        return self.points_rbf_mm[-1]

    @property
    def tip_direction_rbf(self) -> np.ndarray:
        """(3,) unit direction of the last segment (the tip's tangent)."""
        d = self.points_rbf_mm[-1] - self.points_rbf_mm[-2]
        return d / np.linalg.norm(d)

    def sample(self, step_mm: float = 0.25) -> np.ndarray:
        """(k, 3) points along the polyline every ``step_mm`` (hub to tip, tip included),
        read-only (kept per needle and step)."""
        key = ("sample", float(step_mm))
        if key not in self._memo:
            self._memo[key] = _sample_polyline(self.points_rbf_mm, step_mm)
        return self._memo[key]


def _sample_polyline(p, step_mm) -> np.ndarray:
    """Each segment a -> b of the polyline ``p`` (m, 3) cut into n = ⌈|b − a| / step⌉ (≥ 1)
    points ``a + (k / n)·(b − a)``, k < n, then the last point: all segments at once, the values
    those of ``np.linspace(0, 1, n, endpoint=False)`` (``k · (1 / n)``) segment by segment."""
    seg = p[1:] - p[:-1]
    n = np.array([max(1, int(np.ceil(np.linalg.norm(v) / step_mm))) for v in seg])
    which = np.repeat(np.arange(len(seg)), n)
    k = np.arange(len(which)) - np.repeat(np.cumsum(n) - n, n)
    frac = k * (1.0 / n)[which] + 0.0
    out = np.concatenate([p[:-1][which] + frac[:, None] * seg[which], p[-1:]])
    out.setflags(write=False)
    return out


def tissue_entry_rbf(scene: Scene, needle: Needle, step_mm: float = 0.1) -> np.ndarray | None:
    """(3,) where the needle enters tissue (the last air -> tissue crossing before the tip),
    RBF mm; None when the tip is not in tissue."""
    key = ("entry", float(step_mm))
    seen = needle._memo.get(key)  # (scene, entry) of the last call: the same scene, the same answer
    if seen is None or seen[0] is not scene:
        seen = needle._memo[key] = (scene, _tissue_entry(scene, needle.sample(step_mm)))
    return None if seen[1] is None else seen[1].copy()


def _tissue_entry(scene: Scene, pts) -> np.ndarray | None:
    inside = intensity_rbf(scene, pts) > 0
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    if len(outside) == 0:
        return pts[0].copy()
    i = outside[-1]
    return 0.5 * (pts[i] + pts[i + 1])


@dataclasses.dataclass(frozen=True)
class NeedleArtefact:
    """The needle's susceptibility artefact (a 14 G titanium needle, Ø 2.1 mm, thesis II-B).

    Attributes
    ----------
    void_radius_mm : radius of the dark band about the needle axis (band 2·r wide).
    bloom_radius_mm : radius of the dark ball at the tip (0: none).
    void_signal : signal left inside the void relative to the tissue (0: black).
    offset_mm : (along read, along phase) in-plane shift of the whole artefact from the
        physical needle, mm.
    contrast : the void's darkness relative to ``void_signal``'s (1: as given, 0: invisible):
        inside the void the signal is ``1 − contrast · (1 − void_signal)`` of the tissue's.
    bloom_offset_mm : (along, across) the bloom's centre from the physical tip, mm: along the
        tip's direction, and across it towards the scanner's +z (B0; PCS x when the needle
        runs along B0). World fields ``imaging.bloom_offset_along_mm`` / ``_across_mm``.
    b0_dependent : the void's radius and the bloom's scale with the sine of the needle's angle
        to B0 (``world.artefacts.b0_scaled``; world field ``imaging.artefact_width_b0_dependent``).
    """

    void_radius_mm: float = 1.5
    bloom_radius_mm: float = 3.0
    void_signal: float = 0.05
    offset_mm: tuple = (0.0, 0.0)
    contrast: float = 1.0
    bloom_offset_mm: tuple = (0.0, 0.0)
    b0_dependent: bool = False

    def __post_init__(self):
        if not 0.0 <= self.contrast <= 1.0:
            raise FeedbackError(f"contrast: expected a number in [0, 1], got {self.contrast!r}")

    def bloom_centre_pcs(self, needle_pcs) -> np.ndarray:
        """(3,) the bloom's centre for a needle polyline in PCS (the tip + ``bloom_offset_mm``)."""
        tip = needle_pcs[-1]
        along, across = self.bloom_offset_mm
        if along == 0.0 and across == 0.0:
            return tip
        d = needle_pcs[-1] - needle_pcs[-2]
        d = d / np.linalg.norm(d)
        b0 = np.array([0.0, 0.0, 1.0])
        perp = b0 - (b0 @ d) * d
        if np.linalg.norm(perp) < 1e-6:
            perp = np.array([1.0, 0.0, 0.0]) - d[0] * d
        perp = perp / np.linalg.norm(perp)
        return tip + along * d + across * perp


@dataclasses.dataclass(frozen=True)
class RealtimeSequence:
    """Timing of the real-time sequence.

    Attributes
    ----------
    frame_interval_s : time between frames (default 1/30 s, thesis I: up to 30 Hz).
    latency_min_s, latency_max_s : acquisition-to-delivery latency, uniform in this range.
    """

    frame_interval_s: float = 1.0 / 30.0
    latency_min_s: float = 0.15
    latency_max_s: float = 0.35

    def __post_init__(self):
        if not (self.frame_interval_s > 0 and 0 <= self.latency_min_s <= self.latency_max_s):
            raise FeedbackError(
                "RealtimeSequence: expected frame_interval_s > 0 and 0 ≤ latency_min_s ≤ "
                f"latency_max_s, got {self.frame_interval_s}, {self.latency_min_s}, "
                f"{self.latency_max_s}"
            )

    def timestamps(self, n: int, rng: np.random.Generator, start_s: float = 0.0):
        """``(acquired_s, delivered_s)`` (n,), (n,): acquisition times and delivery times
        (acquisition + latency, kept in order: a frame never overtakes the one before)."""
        acquired = start_s + np.arange(n) * self.frame_interval_s
        latency = rng.uniform(self.latency_min_s, self.latency_max_s, size=n)
        return acquired, np.maximum.accumulate(acquired + latency)


@dataclasses.dataclass(frozen=True)
class RealtimeSettings:
    """How the twin's real-time frames look.

    Attributes
    ----------
    snr : PVC signal over per-channel noise σ (None: no noise).
    psf_sigma_px : Gaussian point-spread, pixels (partial volume of the tissue edges).
    artefact : the needle's ``NeedleArtefact``.
    sequence : the ``RealtimeSequence``.
    """

    snr: float | None = REALTIME_SNR
    psf_sigma_px: float = 0.6
    artefact: NeedleArtefact = NeedleArtefact()
    sequence: RealtimeSequence = RealtimeSequence()


@dataclasses.dataclass(frozen=True, eq=False)
class FrameTruth:
    """What the frame shows, from the twin (never given to the segmenter).

    Attributes
    ----------
    tip_rbf_mm : (3,) physical needle tip, RBF mm (None without a needle).
    entry_rbf_mm : (3,) where the needle enters tissue, RBF mm (None if the tip is in air).
    tip_px, entry_px : (2,) their projections into the plane (row, col).
    tip_offset_mm, entry_offset_mm : their distances from the plane along its normal, mm.
    needle_in_tissue : True when the tip is in tissue (so the void can be seen).
    """

    tip_rbf_mm: np.ndarray | None = None
    entry_rbf_mm: np.ndarray | None = None
    tip_px: np.ndarray | None = None
    entry_px: np.ndarray | None = None
    tip_offset_mm: float | None = None
    entry_offset_mm: float | None = None
    needle_in_tissue: bool = False


@dataclasses.dataclass(frozen=True, eq=False)
class RealtimeFrame:
    """One real-time frame.

    Attributes
    ----------
    pixels : (rows, cols) float32 magnitude image (PVC ≈ 1).
    plane : the ``ScanPlane`` it was acquired at.
    acquired_s, delivered_s : timestamps, s.
    truth : ``FrameTruth``.
    """

    pixels: np.ndarray
    plane: ScanPlane
    acquired_s: float
    delivered_s: float
    truth: FrameTruth

    @property
    def spacing_mm(self) -> np.ndarray:
        return self.plane.pixel_spacing_mm


def _pixel_grid(x_from_ics, plane: ScanPlane, lo, hi) -> np.ndarray:
    """(h, w, 3) points of pixels rows lo[0]:hi[0], cols lo[1]:hi[1] in the frame of
    ``x_from_ics`` (4, 4): one outer sum, no per-pixel matrix product."""
    dr, dc = plane.pixel_spacing_mm
    rows = np.arange(lo[0], hi[0], dtype=float) * dr
    cols = np.arange(lo[1], hi[1], dtype=float) * dc
    m = x_from_ics
    return (
        m[:3, 3]
        + rows[:, None, None] * m[:3, 1][None, None, :]
        + cols[None, :, None] * m[:3, 0][None, None, :]
    )


def _pixel_axes(x_from_ics, plane: ScanPlane, rows: int, cols: int) -> tuple:
    """``_pixel_grid`` of the whole frame as three contiguous coordinate arrays (rows·cols,):
    the same sums, axis by axis (``scene.intensity_xyz``)."""
    dr, dc = plane.pixel_spacing_mm
    r = np.arange(0, rows, dtype=float) * dr
    c = np.arange(0, cols, dtype=float) * dc
    m = x_from_ics
    return tuple(
        (m[a, 3] + r[:, None] * m[a, 1] + c[None, :] * m[a, 0]).reshape(-1) for a in range(3)
    )


def _void_fraction(
    points_pcs, normal, needle_pcs, artefact: NeedleArtefact, thickness_mm, *, grid=None
):
    """Fraction (n,) of the slab through each pixel (points (n, 3)) that the artefact fills.

    Each needle segment is a cylinder of radius r: along the normal line p + u·n the squared
    distance to the axis is a quadratic in u; its roots bound the chord. The tip ball the same
    way. With a zero thickness the pixel's own point decides (fraction 0 or 1).

    ``grid`` (optional): ``(shape, rc, offset, spacing, bloom_rc)`` when the points are a
    (h, w) block of pixel centres of the plane (row-major, ``shape`` = (h, w)): ``rc``
    (len(needle_pcs), 2) and ``bloom_rc`` (2,) the fractional pixels of the needle points and
    the bloom's centre in that block, ``offset`` (len(needle_pcs),) the needle points' distances
    from the plane, ``spacing`` (row, col) mm. Then each shape is evaluated only on the pixels
    within r + thickness/2 (+ one pixel) of its projection, and a segment farther than r +
    thickness/2 (+ 0.5 mm) from the plane on one side not at all: a chord of the slab through
    any other pixel is empty (the normal line through it never comes within r of the shape
    inside the slab), so the fractions are the same, value for value, as over every pixel.
    """
    half = max(thickness_mm, 1e-9) / 2.0
    if grid is not None:
        shape, rc, offset, spacing, bloom_rc = grid
        pts = np.asarray(points_pcs).reshape(*shape, 3)
    # the shaft: the void's cylinders about the needle's segments (``artefacts``' kernel)
    frac = cylinders_fraction(
        points_pcs, normal, needle_pcs, artefact.void_radius_mm, half,
        grid=None if grid is None else (shape, rc, offset, spacing),
    )  # fmt: skip
    if grid is not None:
        frac2 = frac.reshape(shape)
    rb = artefact.bloom_radius_mm
    if rb > 0:
        sub, cut = points_pcs, None
        if grid is not None:
            reach_b = (rb + half) / np.asarray(spacing, float) + 1.0
            cut = pixel_blocks(shape, (bloom_rc - reach_b)[None], (bloom_rc + reach_b)[None])[0]
            sub = None if cut is None else pts[cut].reshape(-1, 3)
        if sub is not None:
            ov = sphere_fraction(sub, normal, artefact.bloom_centre_pcs(needle_pcs), rb, half)
            if cut is None:
                frac = np.maximum(frac, ov)
            else:
                frac2[cut] = np.maximum(frac2[cut], ov.reshape(frac2[cut].shape))
    return np.minimum(frac, 1.0)


def _project_truth(plane, pcs_from_rbf, needle, scene) -> FrameTruth:
    if needle is None:
        return FrameTruth()
    entry = tissue_entry_rbf(scene, needle)
    tip_px, tip_off = plane.pixel_from_pcs(frames.apply(pcs_from_rbf, needle.tip_rbf_mm))
    entry_px = entry_off = None
    if entry is not None:
        entry_px, entry_off = plane.pixel_from_pcs(frames.apply(pcs_from_rbf, entry))
        entry_off = float(entry_off)
    return FrameTruth(
        tip_rbf_mm=needle.tip_rbf_mm.copy(),
        entry_rbf_mm=entry,
        tip_px=tip_px,
        entry_px=entry_px,
        tip_offset_mm=float(tip_off),
        entry_offset_mm=entry_off,
        needle_in_tissue=entry is not None,
    )


def tissue_image(
    scene: Scene, plane: ScanPlane, rbf_from_pcs, settings: RealtimeSettings, air=None
) -> np.ndarray:
    """(rows, cols) the noise-free tissue signal a frame at ``plane`` shows before the needle:
    ``scene`` at the pixel centres (the true ``rbf_from_pcs``), blurred by the PSF, with the
    air's share of each pixel's slab removed (``air``: bubbles, tracks, or None)."""
    t = frames.check_transform(rbf_from_pcs, "rbf_from_pcs")
    rows, cols = plane.shape
    tissue = intensity_xyz(scene, _pixel_axes(t @ plane.pcs_from_ics, plane, rows, cols))
    tissue = tissue.reshape(rows, cols)
    if settings.psf_sigma_px > 0:
        tissue = cv2.GaussianBlur(tissue, (0, 0), settings.psf_sigma_px)
    if air:  # world.artefacts: bubbles and the tracks of earlier insertions
        tissue = air.darken(tissue, plane, t)
    return tissue


def render_frame(
    scene: Scene,
    plane: ScanPlane,
    rbf_from_pcs,
    needle: Needle | None,
    rng: np.random.Generator,
    settings: RealtimeSettings = RealtimeSettings(),
    *,
    acquired_s: float = 0.0,
    delivered_s: float | None = None,
    with_truth: bool = True,
    air=None,
    tissue: np.ndarray | None = None,
) -> RealtimeFrame:
    """A real-time frame of ``scene`` at ``plane`` with the needle's artefact and noise.

    Parameters
    ----------
    scene : the phantom ``Scene`` (RBF).
    plane : where the scanner images (PCS).
    rbf_from_pcs : (4, 4) the *true* PCS -> RBF transform of the twin (not the calibration's
        estimate).
    needle : the physical ``Needle`` (RBF) or None.
    rng : noise generator.
    settings : ``RealtimeSettings``.
    acquired_s, delivered_s : timestamps (``render_frames`` draws them from the sequence);
        ``delivered_s`` defaults to acquisition + the mean latency.
    with_truth : also compute the ``FrameTruth`` (tissue entry by ray sampling, ~1 ms).
    air : ``world.artefacts.Air`` (bubbles, old tracks) darkening the tissue, or None.
    tissue : ``tissue_image(scene, plane, rbf_from_pcs, settings, air)`` when the caller has it
        already (the twin's scanner keeps the last ones: a frame through the same plane of the
        same tissue), never written to; None: computed here.

    Returns
    -------
    RealtimeFrame
    """
    t = frames.check_transform(rbf_from_pcs, "rbf_from_pcs")
    rows, cols = plane.shape
    if tissue is None:
        tissue = tissue_image(scene, plane, t, settings, air)
    elif tissue.shape != (rows, cols):
        raise ValueError(f"tissue: expected the plane's {(rows, cols)} pixels, got {tissue.shape}")
    signal = tissue
    if needle is not None:
        art = settings.artefact
        pcs_from_rbf = frames.invert(t)
        needle_pcs = frames.apply(pcs_from_rbf, needle.points_rbf_mm)
        shift = art.offset_mm[0] * plane.read + art.offset_mm[1] * plane.phase
        needle_pcs = needle_pcs + shift
        if art.b0_dependent:  # world.artefacts: the void and bloom scale with sin(angle to B0)
            from .artefacts import b0_scaled

            art = b0_scaled(art, needle_pcs)
        # only pixels near the needle's projection can be touched: a bounding box in pixels
        rc, offset = plane.pixel_from_pcs(needle_pcs)
        reach = max(art.void_radius_mm, art.bloom_radius_mm + np.hypot(*art.bloom_offset_mm))
        reach += plane.thickness_mm
        pad = reach / plane.pixel_spacing_mm + 2
        lo = np.floor(rc.min(axis=0) - pad).astype(int)
        hi = np.ceil(rc.max(axis=0) + pad).astype(int) + 1
        lo = np.clip(lo, 0, [rows, cols])
        hi = np.clip(hi, 0, [rows, cols])
        if np.all(hi > lo):
            box = _pixel_grid(plane.pcs_from_ics, plane, lo, hi).reshape(-1, 3)
            bloom_rc = plane.pixel_from_pcs(art.bloom_centre_pcs(needle_pcs))[0]
            grid = (tuple(hi - lo), rc - lo, offset, plane.pixel_spacing_mm, bloom_rc - lo)
            frac = _void_fraction(
                box, plane.normal, needle_pcs, art, plane.thickness_mm, grid=grid
            )
            box_rc = (slice(lo[0], hi[0]), slice(lo[1], hi[1]))
            depth = 1.0 - art.void_signal
            if art.contrast != 1.0:  # world field imaging.needle_contrast
                depth = art.contrast * depth
            # the signal in single precision, the void's box multiplied in double first
            signal = tissue.astype(np.float32)
            signal[box_rc] = tissue[box_rc] * (1.0 - depth * frac.reshape(hi - lo))
    if signal is tissue:  # no needle in the frame: a new array, never the caller's tissue
        signal = tissue.astype(np.float32)
    if settings.snr is not None:
        sigma = np.float32(1.0 / settings.snr)
        noise = rng.standard_normal((2, rows, cols), dtype=np.float32)
        noise *= sigma
        signal += noise[0]
        pixels = np.hypot(signal, noise[1], out=signal)
    else:
        pixels = signal
    if delivered_s is None:
        seq = settings.sequence
        delivered_s = acquired_s + 0.5 * (seq.latency_min_s + seq.latency_max_s)
    truth = _project_truth(plane, frames.invert(t), needle, scene) if with_truth else FrameTruth()
    return RealtimeFrame(
        pixels=pixels,
        plane=plane,
        acquired_s=float(acquired_s),
        delivered_s=float(delivered_s),
        truth=truth,
    )


def render_frames(
    scene: Scene,
    planes,
    rbf_from_pcs,
    needles,
    rng: np.random.Generator,
    settings: RealtimeSettings = RealtimeSettings(),
    start_s: float = 0.0,
) -> list[RealtimeFrame]:
    """A sequence of frames, one per (plane, needle) pair, stamped by ``settings.sequence``."""
    planes, needles = list(planes), list(needles)
    if len(planes) != len(needles):
        raise FeedbackError(f"{len(planes)} planes for {len(needles)} needles: pass one each")
    acquired, delivered = settings.sequence.timestamps(len(planes), rng, start_s)
    return [
        render_frame(scene, p, rbf_from_pcs, n, rng, settings, acquired_s=a, delivered_s=d)
        for p, n, a, d in zip(planes, needles, acquired, delivered, strict=True)
    ]


def rounded_plane(plane: ScanPlane, decimals: int | None) -> ScanPlane:
    """``plane`` as a scanner reports it: its slice position rounded to ``decimals`` of a mm
    (None: ``plane`` itself)."""
    if decimals is None:
        return plane
    return dataclasses.replace(plane, centre_pcs_mm=np.round(plane.centre_pcs_mm, decimals))
