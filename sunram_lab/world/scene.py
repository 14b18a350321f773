"""The phantom world: markers, PVC breast phantom, lesions and debris as analytic shapes in RBF.

Everything here lives in the robot base frame (RBF, mm). A ``Scene`` is a frozen description;
two pure functions read it:

- ``intensity_rbf(scene, points_rbf)``: the noise-free MR signal (relative units, PVC = 1) at
  any points, with hard edges. Renderers average it over sub-voxel samples (partial volume).
- ``edge_distance_bound_rbf(scene, points_rbf)``: a lower bound on the distance (mm) from each
  point to the nearest place where the signal may jump. Voxels farther than their half
  diagonal from every edge are uniform and need no supersampling.

Both take any leading axes, so a 3D calibration scan (``world.scans``) and, later, a 2D slice at
an arbitrary plane are rendered by the same two calls.

The six markers sit at Table IV's ground truth (``SUNRAM7.markers_rbf_mm``), Ø10 mm,
petroleum jelly. Their uneven look (thesis Fig. 11, III-2: "not of constant intensity
throughout their volume") is modelled per marker by ``MarkerLook``: a brighter rim, smooth
patches, a partial fill (an air pocket above a fluid level), a hollow shell, a dark cap and
a bubble.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..robot.model import SUNRAM7

__all__ = [
    "MarkerLook",
    "Markers",
    "Breast",
    "Lesions",
    "Blob",
    "Scene",
    "default_scene",
    "drawn_lesions",
    "intensity_rbf",
    "edge_distance_bound_rbf",
    "roi_box_rbf_mm",
    "object_boxes_rbf_mm",
    "random_marker_looks",
    "marker_look_feature",
    "random_debris",
    "with_breast_touching",
    "without_markers",
    "MARKER_FEATURES",
    "UNEVENNESS_LEVELS",
]

#: Thesis II-F.4 / III-5 target (Table II), RBF mm: the default scene puts a lesion there.
THESIS_TARGET_RBF_MM = (33.47, 94.32, 23.93)


def _readonly(values, shape_tail=None) -> np.ndarray:
    arr = np.array(values, dtype=float)
    if shape_tail is not None:
        arr = arr.reshape((-1,) + tuple(shape_tail))
    arr.setflags(write=False)
    return arr


def _unit(v) -> tuple[float, float, float]:
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    if n == 0:
        raise ValueError("direction must be non-zero")
    return tuple(float(x) for x in v / n)


@dataclasses.dataclass(frozen=True)
class MarkerLook:
    """How one petroleum-jelly marker departs from a uniform sphere (thesis Fig. 11).

    All factors multiply the marker's signal; directions are unit vectors in RBF. The
    defaults give an even sphere.

    Attributes
    ----------
    rim_gain : relative brightening at the surface, e.g. 0.3 = 30 % brighter rim.
    rim_width_mm : 1/e depth of the rim brightening inside the surface, mm.
    patch_offsets_mm : ((m, 3) as tuples) centres of smooth patches relative to the marker
        centre, RBF mm.
    patch_gains : (m,) relative amplitude of each patch (negative: darker).
    patch_sigma_mm : Gaussian width of the patches, mm.
    fill_fraction : volume fraction filled with jelly (1 = full); the rest is an air pocket
        (no signal) on the ``fill_up_rbf`` side, above a flat fluid level.
    fill_up_rbf : (3,) direction from the jelly to the air pocket.
    core_radius_mm : radius of a hollow core (no jelly at its centre; 0 = solid). With a
        core the marker is a bright shell.
    core_gain : signal of the core relative to the jelly (0 = empty).
    cap_height_mm : height of a dark spherical cap at the ``cap_direction_rbf`` side (0: none).
    cap_direction_rbf : (3,) direction of the cap's pole.
    cap_gain : signal inside the cap relative to the jelly.
    bubble_radius_mm : radius of an air bubble inside the jelly (0: none).
    bubble_offset_mm : (3,) bubble centre relative to the marker centre, RBF mm.
    gradient_gain : a linear gradient of contrast across the ball: the signal is multiplied
        by ``1 + gradient_gain · (rel · gradient_direction_rbf) / radius`` (clipped at 0), so
        0.6 makes one pole 60 % brighter and the other 60 % darker (an unevenly mixed jelly).
    gradient_direction_rbf : (3,) direction in which the signal grows.
    """

    rim_gain: float = 0.0
    rim_width_mm: float = 1.0
    patch_offsets_mm: tuple = ()
    patch_gains: tuple = ()
    patch_sigma_mm: float = 1.5
    fill_fraction: float = 1.0
    fill_up_rbf: tuple = (0.0, 0.0, 1.0)
    core_radius_mm: float = 0.0
    core_gain: float = 0.0
    cap_height_mm: float = 0.0
    cap_direction_rbf: tuple = (0.0, 0.0, 1.0)
    cap_gain: float = 0.3
    bubble_radius_mm: float = 0.0
    bubble_offset_mm: tuple = (0.0, 0.0, 0.0)
    gradient_gain: float = 0.0
    gradient_direction_rbf: tuple = (0.0, 0.0, 1.0)

    @property
    def is_even(self) -> bool:
        """True when the marker is a uniform sphere (its intensity centroid is its centre)."""
        return self == MarkerLook()


@dataclasses.dataclass(frozen=True, eq=False)
class Markers:
    """The six base-plate markers.

    Attributes
    ----------
    names : marker colours, Table III order.
    centres_rbf_mm : (n, 3) marker centres, RBF mm (Table IV, GT).
    diameter_mm : marker diameter (II-C.1: Ø10 mm).
    looks : one ``MarkerLook`` per marker.
    signal : nominal jelly signal relative to the PVC phantom (1 = as bright as the phantom).
    """

    names: tuple
    centres_rbf_mm: np.ndarray
    diameter_mm: float = 10.0
    looks: tuple = ()
    signal: float = 1.1

    def __post_init__(self):
        centres = _readonly(self.centres_rbf_mm, (3,))
        if len(self.names) != len(centres):
            raise ValueError(f"{len(self.names)} marker names for {len(centres)} centres")
        object.__setattr__(self, "centres_rbf_mm", centres)
        looks = tuple(self.looks) or tuple(MarkerLook() for _ in self.names)
        if len(looks) != len(self.names):
            raise ValueError(f"{len(looks)} marker looks for {len(self.names)} markers")
        object.__setattr__(self, "looks", looks)

    @property
    def radius_mm(self) -> float:
        return self.diameter_mm / 2.0

    def index(self, name: str) -> int:
        """Position of the marker called ``name``; ValueError naming the known ones."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"unknown marker {name!r}; known: {list(self.names)}") from None


@dataclasses.dataclass(frozen=True, eq=False)
class Breast:
    """The PVC-P breast phantom: an ellipsoid dome cut flat at the chest-wall plane.

    Inside = ``‖(p − centre) / semi_axes‖ ≤ 1`` and ``p_y ≤ base_y_mm`` (the flat face, far
    from the robot; the dome points towards the robot, −y in RBF).

    Attributes
    ----------
    centre_rbf_mm : (3,) ellipsoid centre, RBF mm.
    semi_axes_mm : (3,) semi-axes along RBF x, y, z, mm.
    base_y_mm : RBF y of the flat chest-wall face, mm.
    signal : PVC signal (the reference: 1).
    """

    centre_rbf_mm: np.ndarray
    semi_axes_mm: np.ndarray
    base_y_mm: float = 140.0
    signal: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "centre_rbf_mm", _readonly(self.centre_rbf_mm).reshape(3))
        axes = _readonly(self.semi_axes_mm).reshape(3)
        if np.any(axes <= 0):
            raise ValueError(f"semi_axes_mm must be positive, got {axes}")
        object.__setattr__(self, "semi_axes_mm", axes)


@dataclasses.dataclass(frozen=True, eq=False)
class Lesions:
    """Spherical lesions inside the breast phantom: the biopsy targets.

    Attributes
    ----------
    centres_rbf_mm : (L, 3) RBF mm.
    radii_mm : (L,) mm.
    signals : (L,) signal relative to PVC (e.g. 1.2 brighter, 0.7 darker).
    """

    centres_rbf_mm: np.ndarray
    radii_mm: np.ndarray
    signals: np.ndarray

    def __post_init__(self):
        c = _readonly(self.centres_rbf_mm, (3,))
        r = _readonly(self.radii_mm).reshape(-1)
        s = _readonly(self.signals).reshape(-1)
        if not (len(c) == len(r) == len(s)):
            raise ValueError(f"lesions: {len(c)} centres, {len(r)} radii, {len(s)} signals")
        object.__setattr__(self, "centres_rbf_mm", c)
        object.__setattr__(self, "radii_mm", r)
        object.__setattr__(self, "signals", s)

    def __len__(self) -> int:
        return len(self.radii_mm)


@dataclasses.dataclass(frozen=True)
class Blob:
    """A loose piece of phantom (debris, thesis III-2): an axis-aligned ellipsoid in RBF.

    Attributes
    ----------
    centre_rbf_mm : (3,) RBF mm.
    semi_axes_mm : (3,) mm.
    signal : relative to PVC.
    """

    centre_rbf_mm: tuple
    semi_axes_mm: tuple
    signal: float = 1.0


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """The phantom world in RBF: markers, breast phantom, lesions, debris.

    Attributes
    ----------
    markers : ``Markers``.
    breast : ``Breast`` or None (markers only).
    lesions : ``Lesions`` (may be empty); drawn only inside the breast.
    debris : tuple of ``Blob``.
    """

    markers: Markers
    breast: Breast | None
    lesions: Lesions
    debris: tuple = ()

    def replace(self, **changes) -> Scene:
        return dataclasses.replace(self, **changes)


def default_scene() -> Scene:
    """The Sunram 7 phantom set-up: six even markers (Table IV GT), breast, three lesions.

    The breast is an ellipsoid centred at (0, 105, 40) mm with semi-axes (60, 55, 45) mm cut at
    y = 140 mm, between the marker columns at x = ±90 mm (about 25 mm clear of them). Lesions:
    Ø10 mm at the thesis target (33.47, 94.32, 23.93) (III-5), brighter (1.25); Ø8 mm darker
    (0.7) and Ø14 mm slightly brighter (1.12) elsewhere in the breast.
    """
    markers = Markers(
        names=tuple(SUNRAM7.marker_names),
        centres_rbf_mm=SUNRAM7.markers_rbf_mm,
        diameter_mm=float(SUNRAM7.marker_diameter_mm),
    )
    breast = Breast(centre_rbf_mm=(0.0, 105.0, 40.0), semi_axes_mm=(60.0, 55.0, 45.0))
    lesions = Lesions(
        centres_rbf_mm=[THESIS_TARGET_RBF_MM, (-25.0, 110.0, 50.0), (10.0, 120.0, 35.0)],
        radii_mm=[5.0, 4.0, 7.0],
        signals=[1.25, 0.7, 1.12],
    )
    return Scene(markers=markers, breast=breast, lesions=lesions, debris=())


def drawn_lesions(
    scene: Scene,
    rng: np.random.Generator,
    jitter_mm: float = 10.0,
    radius_mm: tuple = (3.5, 6.0),
    margin_mm: float = 6.0,
) -> Scene:
    """``scene`` with its lesions drawn anew: each moved by a uniform offset in a ball of
    ``jitter_mm`` about its place and given a radius uniform in ``radius_mm`` (its signal
    kept), inside the breast with at least ``margin_mm`` of tissue beyond its surface (drawn
    again until it is). An evaluation over many procedures then meets many lesions, not the
    phantom's three (issue 19: at least 20 different lesions among 200 procedures)."""
    b = scene.breast
    centre, axes = np.asarray(b.centre_rbf_mm, float), np.asarray(b.semi_axes_mm, float)
    cut = getattr(b, "y_cut_mm", 140.0)
    les = scene.lesions
    centres, radii = [], []
    for c in np.asarray(les.centres_rbf_mm, float):
        for _ in range(100):
            r = float(rng.uniform(*radius_mm))
            u = rng.normal(size=3)
            off = u / np.linalg.norm(u) * jitter_mm * rng.uniform() ** (1 / 3)
            p = c + off
            room = axes - (r + margin_mm)
            if np.all(room > 0) and np.sum(((p - centre) / room) ** 2) <= 1.0 and (
                p[1] <= cut - (r + margin_mm)
            ):
                break
        else:  # keep the phantom's own (always inside)
            p, r = c, float(np.asarray(les.radii_mm, float)[len(centres)])
        centres.append(p)
        radii.append(r)
    return scene.replace(lesions=Lesions(np.array(centres), radii, les.signals))


# --------------------------------------------------------------------------- the signal


def _ellipsoid_level(points, centre, semi_axes) -> np.ndarray:
    """‖(p − c) / a‖ (...,) of points (..., 3): < 1 inside the ellipsoid."""
    return np.sqrt(np.sum(((points - centre) / semi_axes) ** 2, axis=-1))


def _split(points_rbf):
    """Points (..., 3) as three contiguous coordinate arrays (n,) and the leading shape.

    The shapes below work on separate x, y, z arrays: numpy reduces over a length-3 last
    axis an order of magnitude slower than it adds three contiguous arrays.
    """
    p = np.asarray(points_rbf, dtype=float)
    if p.shape[-1:] != (3,):
        raise ValueError(f"points_rbf: expected shape (..., 3), got {p.shape}")
    shape = p.shape[:-1]
    p = p.reshape(-1, 3)
    return tuple(np.ascontiguousarray(p[:, a]) for a in range(3)), shape


def _in_box(xyz, lo, hi) -> np.ndarray:
    """Indices of points inside the axis-aligned box [lo, hi] (ascending): x first over all
    points, then y and z over those left (a marker's box holds few of a frame's pixels)."""
    x, y, z = xyz
    idx = np.flatnonzero((x >= lo[0]) & (x <= hi[0]))
    if len(idx):
        yi, zi = y[idx], z[idx]
        idx = idx[(yi >= lo[1]) & (yi <= hi[1]) & (zi >= lo[2]) & (zi <= hi[2])]
    return idx


def _level_xyz(xyz, centre, semi_axes) -> np.ndarray:
    """‖(p − c) / a‖ of split coordinates."""
    x, y, z = xyz
    return np.sqrt(
        ((x - centre[0]) / semi_axes[0]) ** 2
        + ((y - centre[1]) / semi_axes[1]) ** 2
        + ((z - centre[2]) / semi_axes[2]) ** 2
    )


def _dist_xyz(xyz, centre) -> np.ndarray:
    x, y, z = xyz
    return np.sqrt((x - centre[0]) ** 2 + (y - centre[1]) ** 2 + (z - centre[2]) ** 2)


def _take(xyz, idx):
    return tuple(a[idx] for a in xyz)


def _fill_level_mm(radius_mm: float, fill_fraction: float) -> float:
    """Height h of the fluid level above the centre, mm, so the cap below holds ``fill_fraction``.

    Volume of a sphere below the plane z = h: π (R + h)² (2R − h) / 3. Solved by bisection.
    """
    if fill_fraction >= 1.0:
        return np.inf
    lo, hi = -radius_mm, radius_mm
    total = 4.0 / 3.0 * np.pi * radius_mm**3
    for _ in range(60):
        h = 0.5 * (lo + hi)
        vol = np.pi * (radius_mm + h) ** 2 * (2 * radius_mm - h) / 3.0
        lo, hi = (h, hi) if vol < fill_fraction * total else (lo, h)
    return 0.5 * (lo + hi)


def _marker_signal(d, rel, radius_mm, look: MarkerLook, base: float) -> np.ndarray:
    """Signal (m,) of points inside one marker; ``rel`` (m, 3) from its centre, ``d`` = ‖rel‖."""
    s = np.full(d.shape, base)
    if look.is_even:
        return s
    if look.rim_gain:
        s = s * (1.0 + look.rim_gain * np.exp(-(radius_mm - d) / look.rim_width_mm))
    if look.patch_gains:
        offsets = np.asarray(look.patch_offsets_mm, dtype=float).reshape(-1, 3)
        gains = np.asarray(look.patch_gains, dtype=float)
        d2 = np.sum((rel[:, None, :] - offsets[None]) ** 2, axis=-1)
        s = s * np.clip(1.0 + np.exp(-d2 / (2 * look.patch_sigma_mm**2)) @ gains, 0.0, None)
    if look.gradient_gain:
        g = (rel @ np.asarray(look.gradient_direction_rbf)) / radius_mm
        s = s * np.clip(1.0 + look.gradient_gain * g, 0.0, None)
    if look.fill_fraction < 1.0:
        h = _fill_level_mm(radius_mm, look.fill_fraction)
        s = np.where(rel @ np.asarray(look.fill_up_rbf) > h, 0.0, s)
    if look.core_radius_mm > 0:
        s = np.where(d < look.core_radius_mm, base * look.core_gain, s)
    if look.cap_height_mm > 0:
        pole = rel @ np.asarray(look.cap_direction_rbf)
        s = np.where(pole > radius_mm - look.cap_height_mm, s * look.cap_gain, s)
    if look.bubble_radius_mm > 0:
        db = np.linalg.norm(rel - np.asarray(look.bubble_offset_mm), axis=-1)
        s = np.where(db < look.bubble_radius_mm, 0.0, s)
    return s


def intensity_rbf(scene: Scene, points_rbf) -> np.ndarray:
    """Noise-free MR signal at points in RBF, relative units (PVC phantom = 1, air = 0).

    Parameters
    ----------
    scene : the ``Scene``.
    points_rbf : (..., 3) RBF mm.

    Returns
    -------
    (...) float64 signal, with hard edges (no partial volume, no bias field, no noise).
    Painter's order: breast, lesions (inside the breast only), debris, markers.

    Examples
    --------
    >>> s = default_scene()
    >>> float(intensity_rbf(s, s.markers.centres_rbf_mm[0]))
    1.1
    """
    xyz, shape = _split(points_rbf)
    return intensity_xyz(scene, xyz).reshape(shape)


def intensity_xyz(scene: Scene, xyz) -> np.ndarray:
    """``intensity_rbf`` of points given as three contiguous coordinate arrays (n,) each (RBF
    mm): (n,) float64. A renderer that makes its points axis by axis skips the (n, 3) array."""
    out = np.zeros(len(xyz[0]))
    br = scene.breast
    if br is not None:
        cand = _in_box(xyz, br.centre_rbf_mm - br.semi_axes_mm, br.centre_rbf_mm + br.semi_axes_mm)
        q = _take(xyz, cand)
        inside = (_level_xyz(q, br.centre_rbf_mm, br.semi_axes_mm) <= 1.0) & (q[1] <= br.base_y_mm)
        idx = cand[inside]
        out[idx] = br.signal
        les = scene.lesions
        if len(les) and len(idx):
            q = _take(xyz, idx)
            for c, r, s in zip(les.centres_rbf_mm, les.radii_mm, les.signals, strict=True):
                sub = _in_box(q, c - r, c + r)
                hit = _dist_xyz(_take(q, sub), c) <= r
                out[idx[sub[hit]]] = s * br.signal
    for blob in scene.debris:
        c = np.asarray(blob.centre_rbf_mm, dtype=float)
        a = np.asarray(blob.semi_axes_mm, dtype=float)
        cand = _in_box(xyz, c - a, c + a)
        hit = _level_xyz(_take(xyz, cand), c, a) <= 1.0
        out[cand[hit]] = blob.signal
    mk = scene.markers
    r = mk.radius_mm
    for c, look in zip(mk.centres_rbf_mm, mk.looks, strict=True):
        cand = _in_box(xyz, c - r, c + r)
        if not len(cand):  # no point near this marker (most of a frame's or a needle's)
            continue
        rel = np.stack(_take(xyz, cand), axis=-1) - c
        d = np.sqrt(np.einsum("ij,ij->i", rel, rel))
        hit = d <= r
        out[cand[hit]] = _marker_signal(d[hit], rel[hit], r, look, mk.signal)
    return out


def edge_distance_bound_rbf(scene: Scene, points_rbf) -> np.ndarray:
    """Lower bound (...) mm on the distance from each point to any edge of the signal.

    Ellipsoids use ``(‖(p − c)/a‖ − 1)·min(a)``, which never exceeds the true distance;
    markers count as edges throughout their ball (their interior varies: rims, patches, caps),
    lesions and debris at their surfaces. A voxel whose centre is farther from every edge than
    its half diagonal holds one constant signal and needs no supersampling.

    Parameters
    ----------
    points_rbf : (..., 3) RBF mm.

    Returns
    -------
    (...) float64 mm, ≥ 0.
    """
    xyz, shape = _split(points_rbf)
    bound = np.full(len(xyz[0]), np.inf)
    br = scene.breast
    if br is not None:
        sd = (_level_xyz(xyz, br.centre_rbf_mm, br.semi_axes_mm) - 1.0) * np.min(br.semi_axes_mm)
        sd = np.maximum(sd, xyz[1] - br.base_y_mm)  # intersection with the half-space
        np.minimum(bound, np.abs(sd), out=bound)
        for c, r in zip(scene.lesions.centres_rbf_mm, scene.lesions.radii_mm, strict=True):
            np.minimum(bound, np.abs(_dist_xyz(xyz, c) - r), out=bound)
    for blob in scene.debris:
        a = np.asarray(blob.semi_axes_mm, dtype=float)
        lvl = _level_xyz(xyz, np.asarray(blob.centre_rbf_mm, dtype=float), a)
        np.minimum(bound, np.abs(lvl - 1.0) * np.min(a), out=bound)
    r = scene.markers.radius_mm
    for c in scene.markers.centres_rbf_mm:
        np.minimum(bound, np.maximum(_dist_xyz(xyz, c) - r, 0.0), out=bound)
    return bound.reshape(shape)


def object_boxes_rbf_mm(scene: Scene) -> np.ndarray:
    """(m, 2, 3) lower and upper corners, RBF mm, of boxes holding every non-zero signal.

    Outside all of them ``intensity_rbf`` is 0 and there is no edge: renderers evaluate only
    the voxels these boxes touch.
    """
    boxes = []
    br = scene.breast
    if br is not None:
        top = br.centre_rbf_mm + br.semi_axes_mm
        top[1] = min(top[1], br.base_y_mm)
        boxes.append((br.centre_rbf_mm - br.semi_axes_mm, top))
    for blob in scene.debris:
        c = np.asarray(blob.centre_rbf_mm, dtype=float)
        a = np.asarray(blob.semi_axes_mm, dtype=float)
        boxes.append((c - a, c + a))
    r = scene.markers.radius_mm
    for c in scene.markers.centres_rbf_mm:
        boxes.append((c - r, c + r))
    return np.array(boxes, dtype=float).reshape(-1, 2, 3)


def roi_box_rbf_mm(scene: Scene, margin_mm: float = 10.0) -> np.ndarray:
    """(2, 3) lower and upper corner, RBF mm, of a box holding the markers and the breast.

    The calibration scan's field of view is planned to cover this box (debris excluded: it
    lies loose wherever it fell).
    """
    r = scene.markers.radius_mm
    lo = scene.markers.centres_rbf_mm.min(axis=0) - r
    hi = scene.markers.centres_rbf_mm.max(axis=0) + r
    br = scene.breast
    if br is not None:
        lo = np.minimum(lo, br.centre_rbf_mm - br.semi_axes_mm)
        top = br.centre_rbf_mm + br.semi_axes_mm
        top[1] = min(top[1], br.base_y_mm)
        hi = np.maximum(hi, top)
    return np.stack([lo - margin_mm, hi + margin_mm])


# --------------------------------------------------------------------------- variations

#: marker features a recipe can ask for by name (stress set of the calibration issue)
MARKER_FEATURES = (
    "even",
    "fig11",
    "hollow_shell",
    "dark_cap",
    "bubble",
    "partial_fill",
    "contrast_gradient",
    "meniscus",
    "side_bubble",
)
#: levels of random unevenness applied to all markers
UNEVENNESS_LEVELS = ("even", "fig11", "strong")


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def _fig11_look(rng: np.random.Generator, radius_mm: float, strength: float) -> dict:
    """Brighter rim and a few smooth patches (Fig. 11), ``strength`` ~ 1 for the thesis look."""
    m = 3
    offsets = [tuple(_random_direction(rng) * rng.uniform(0.2, 0.7) * radius_mm) for _ in range(m)]
    gains = tuple(float(g) for g in rng.uniform(-0.35, 0.25, size=m) * strength)
    return dict(
        rim_gain=float(rng.uniform(0.15, 0.35) * strength),
        rim_width_mm=float(rng.uniform(0.8, 1.5)),
        patch_offsets_mm=tuple(tuple(float(x) for x in o) for o in offsets),
        patch_gains=gains,
        patch_sigma_mm=float(rng.uniform(1.2, 2.0)),
    )


def marker_look_feature(feature: str, rng: np.random.Generator, radius_mm: float = 5.0):
    """A ``MarkerLook`` with one named feature (``MARKER_FEATURES``), drawn from ``rng``.

    - ``even``: a uniform sphere.
    - ``fig11``: brighter rim and patches, as thesis Fig. 11.
    - ``hollow_shell``: a bright 1.5–2 mm shell around an empty core (plus the Fig. 11 look).
    - ``dark_cap``: a cap 3–4 mm high at 25 % signal on a random side.
    - ``bubble``: an air bubble of radius 1.5–2.5 mm off-centre.
    - ``partial_fill``: 75–90 % filled, air pocket on a random side.
    - ``contrast_gradient``: the jelly's signal grows linearly across the ball, ±50–80 % at
      the poles, along a random direction.
    - ``meniscus``: 55–75 % filled below a flat fluid level, air above, on a random side
      (the partial fill of an upright marker, deeper than ``partial_fill``).
    - ``side_bubble``: an air bubble of radius 2–3 mm touching the wall on a random side
      (it removes part of the outer edge, not only of the inside).
    """
    if feature not in MARKER_FEATURES:
        raise ValueError(f"unknown marker feature {feature!r}; choose one of {MARKER_FEATURES}")
    if feature == "even":
        return MarkerLook()
    base = _fig11_look(rng, radius_mm, 1.0)
    if feature == "hollow_shell":
        base.update(core_radius_mm=float(radius_mm - rng.uniform(1.5, 2.0)), core_gain=0.1)
    elif feature == "dark_cap":
        base.update(
            cap_height_mm=float(rng.uniform(3.0, 4.0)),
            cap_direction_rbf=_unit(_random_direction(rng)),
            cap_gain=0.25,
        )
    elif feature == "bubble":
        rb = float(rng.uniform(1.5, 2.5))
        off = _random_direction(rng) * rng.uniform(0.0, radius_mm - rb - 0.5)
        base.update(bubble_radius_mm=rb, bubble_offset_mm=tuple(float(x) for x in off))
    elif feature == "partial_fill":
        base.update(
            fill_fraction=float(rng.uniform(0.75, 0.9)),
            fill_up_rbf=_unit(_random_direction(rng)),
        )
    elif feature == "contrast_gradient":
        base.update(
            gradient_gain=float(rng.uniform(0.5, 0.8)),
            gradient_direction_rbf=_unit(_random_direction(rng)),
        )
    elif feature == "meniscus":
        base.update(
            fill_fraction=float(rng.uniform(0.55, 0.75)),
            fill_up_rbf=_unit(_random_direction(rng)),
        )
    elif feature == "side_bubble":
        rb = float(rng.uniform(2.0, 3.0))
        off = _random_direction(rng) * (radius_mm - rb)
        base.update(bubble_radius_mm=rb, bubble_offset_mm=tuple(float(x) for x in off))
    return MarkerLook(**base)


def random_marker_looks(rng: np.random.Generator, level: str, n: int = 6, radius_mm=5.0):
    """``n`` marker looks at an unevenness ``level`` (``UNEVENNESS_LEVELS``).

    - ``even``: uniform spheres.
    - ``fig11``: every marker with a brighter rim and patches, as thesis Fig. 11.
    - ``strong``: the Fig. 11 look twice as strong, and two markers also partially filled
      (80–92 %).
    """
    if level not in UNEVENNESS_LEVELS:
        raise ValueError(f"unknown marker unevenness {level!r}; choose one of {UNEVENNESS_LEVELS}")
    if level == "even":
        return tuple(MarkerLook() for _ in range(n))
    strength = 1.0 if level == "fig11" else 2.0
    looks = [_fig11_look(rng, radius_mm, strength) for _ in range(n)]
    if level == "strong":
        for i in rng.choice(n, size=min(2, n), replace=False):
            looks[i].update(
                fill_fraction=float(rng.uniform(0.8, 0.92)),
                fill_up_rbf=_unit(_random_direction(rng)),
            )
    return tuple(MarkerLook(**look) for look in looks)


def random_debris(
    rng: np.random.Generator, scene: Scene, count: int, clearance_mm: float = 8.0
) -> tuple[Blob, ...]:
    """``count`` loose phantom pieces, marker-sized lumps (Ø 7–13 mm) away from everything.

    Thesis III-2: in 2 of 32 scans "small pieces of the phantom were disconnected from the
    main tissue" and "showed as similar lumps ... compared to the markers". Blobs are placed
    uniformly in the ROI box (``roi_box_rbf_mm``, 5 mm margin) at least ``clearance_mm`` from
    the markers, the breast and each other (rejection sampling).
    """
    box = roi_box_rbf_mm(scene, margin_mm=0.0)
    blobs: list[Blob] = []
    for _ in range(1000 * max(count, 1)):
        if len(blobs) == count:
            break
        a = rng.uniform(3.5, 6.5, size=3)
        c = rng.uniform(box[0] + a, box[1] - a)
        trial = scene.replace(debris=tuple(blobs))
        if edge_distance_bound_rbf(trial.replace(lesions=Lesions(np.zeros((0, 3)), [], [])), c) < (
            a.max() + clearance_mm
        ):
            continue
        if trial.breast is not None and intensity_rbf(trial.replace(debris=()), c) > 0:
            continue
        blobs.append(Blob(tuple(float(x) for x in c), tuple(float(x) for x in a), 1.0))
    if len(blobs) < count:
        raise ValueError(f"could not place {count} debris blobs with {clearance_mm} mm clearance")
    return tuple(blobs)


def with_breast_touching(scene: Scene, marker: str) -> Scene:
    """The scene with the breast (and its lesions) shifted along RBF x until it touches ``marker``.

    The shift is found by bisection so that the nearest point of the marker's sphere lies on
    the breast's surface (contact, no overlap beyond 0.05 mm).
    """
    br = scene.breast
    if br is None:
        raise ValueError("the scene has no breast to move")
    i = scene.markers.index(marker)
    c = scene.markers.centres_rbf_mm[i]
    r = scene.markers.radius_mm
    # points on the marker's sphere (a dense Fibonacci sphere)
    n = 4000
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = np.pi * (1 + 5**0.5) * k
    sphere = c + r * np.stack(
        [np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1
    )
    sign = np.sign(c[0] - br.centre_rbf_mm[0]) or 1.0

    def overlap(dx):
        centre = br.centre_rbf_mm + [sign * dx, 0.0, 0.0]
        inside = (_ellipsoid_level(sphere, centre, br.semi_axes_mm) <= 1.0) & (
            sphere[:, 1] <= br.base_y_mm
        )
        return bool(inside.any())

    lo, hi = 0.0, 2 * float(np.abs(c[0] - br.centre_rbf_mm[0])) + r
    if overlap(lo):
        return scene
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if overlap(mid) else (mid, hi)
    shift = np.array([sign * hi, 0.0, 0.0])
    breast = dataclasses.replace(br, centre_rbf_mm=br.centre_rbf_mm + shift)
    les = scene.lesions
    lesions = Lesions(les.centres_rbf_mm + shift, les.radii_mm, les.signals)
    return scene.replace(breast=breast, lesions=lesions)


def without_markers(scene: Scene, names) -> Scene:
    """The scene with the markers called ``names`` removed (a hidden / missing marker)."""
    mk = scene.markers
    drop = {mk.index(n) for n in names}
    keep = [i for i in range(len(mk.names)) if i not in drop]
    return scene.replace(
        markers=Markers(
            names=tuple(mk.names[i] for i in keep),
            centres_rbf_mm=mk.centres_rbf_mm[keep],
            diameter_mm=mk.diameter_mm,
            looks=tuple(mk.looks[i] for i in keep),
            signal=mk.signal,
        )
    )
