"""Simulated 3D calibration scans of the phantom scene (thesis II-C, III-2/3).

``render_calibration_scan(recipe)`` places the scene under a scanner pose ``pcs_from_rbf``
drawn from the recipe's seed, lays a scan grid over it (axial, sagittal, coronal or
oblique; any voxel size), and renders:

1. the noise-free signal with partial volume: voxels near an edge (``scene.
   edge_distance_bound_rbf`` below their half diagonal) are averaged over a regular grid of
   sub-voxel samples, ``ceil(voxel / supersample_mm)`` per axis; the others take the value
   at their centre (exact: they hold one constant signal); optionally blurred by a Gaussian
   point-spread function (``psf_sigma_mm``);
2. a smooth multiplicative bias field (receive-coil sensitivity): ``1 + bias_strength·P``
   with P a random second-order polynomial of the scanner coordinates scaled to |P| ≤ 1
   over the field of view;
3. Rician noise: the magnitude of the signal plus complex Gaussian noise with
   σ = signal_scale / snr per channel, where signal_scale is the PVC phantom's nominal
   signal (the SNR a physicist would measure in the phantom).

Geometry follows ``imaging.volume``: voxel (k, i, j) sits at DCS (k·Δk, i·Δr, j·Δc) and at
PCS ``p0 + k·Δk·n + i·Δr·c + j·Δc·r`` (eq. 23), slices ascending along n = r × c.

Random streams: the seed feeds ``np.random.SeedSequence(seed).spawn``, one child per
purpose (pose, scan orientation, markers, debris, bias, noise), so changing the SNR of a
recipe leaves its pose and markers unchanged.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from .. import frames
from ..imaging.volume import Volume, pcs_from_dcs_matrix
from . import scene as scene_mod
from .scene import Scene

__all__ = [
    "ScanRecipe",
    "ScanTruth",
    "random_pose",
    "nominal_pcs_from_rbf",
    "scene_for_recipe",
    "render_calibration_scan",
    "write_scan",
    "holder_draws",
    "marker_air_fractions",
    "distortion_pcs_mm",
    "ORIENTATIONS",
    "SCANNER_UP_PCS",
    "DISTORTION_SHAPE",
    "RENDER_VERSION",
]

ORIENTATIONS = ("axial", "sagittal", "coronal", "oblique")

#: Bumped whenever the same recipe would render different voxels; cached scans written by
#: another version are rebuilt by ``sunram-lab datasets build``.
RENDER_VERSION = 1

#: Nominal robot placement: RBF x -> LPS +x (patient left), RBF y (towards the breast) ->
#: LPS -z (feet), RBF z (up, away from the table) -> LPS +y (posterior: the patient lies
#: prone, her back up). A proper rotation (det +1).
NOMINAL_PCS_FROM_RBF_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
NOMINAL_PCS_FROM_RBF_ROTATION.setflags(write=False)
#: "Up" in the scanner room, PCS (LPS): the patient lies prone (HFP), her back (+y, posterior)
#: up. Air in a partly filled marker rises this way, whatever the holder's pose.
SCANNER_UP_PCS = np.array([0.0, 1.0, 0.0])
SCANNER_UP_PCS.setflags(write=False)
#: Relative strength of the gradient non-linearity along PCS x, y, z (``distortion_pcs_mm``):
#: an illustrative third-order shape, barrel-like across the bore (x, y) and half as strong,
#: pincushion-like, along it (z, the bore axis).
DISTORTION_SHAPE = np.array([1.0, 1.0, -0.5])
DISTORTION_SHAPE.setflags(write=False)
#: The RBF point placed at the isocentre by the nominal pose (centre of markers + breast).
SCENE_CENTRE_RBF_MM = np.array([0.0, 100.0, 45.0])
SCENE_CENTRE_RBF_MM.setflags(write=False)


@dataclasses.dataclass(frozen=True)
class ScanRecipe:
    """Everything that makes one simulated calibration scan; a seed, not the voxels.

    Attributes
    ----------
    name : identifier (the cache folder's name).
    seed : root seed of every random draw of this scan.
    voxel_mm : (Δk, Δr, Δc) slice, row and column spacing, mm (thesis: 1.5 mm isotropic,
        eq. 17-19).
    matrix : (K, I, J) voxel counts, or None to cover the markers and breast with
        ``margin_mm`` on every side (the field of view is centred on them).
    margin_mm : clearance between the ROI box (markers, breast) and the field of view, mm.
    fov_offset_mm : (3,) shift of the field of view's centre along (n, c, r), mm.
    orientation : "axial" | "sagittal" | "coronal" | "oblique" (scan axes in PCS).
    oblique_max_deg : largest tilt of an oblique scan's axes from axial, degrees.
    snr : PVC signal over per-channel noise σ; None renders without noise.
    bias_strength : peak relative deviation of the bias field (0.3 = ±30 %).
    tilt_max_deg : largest rotation of the robot from its nominal pose, degrees.
    shift_max_mm : largest translation of the robot from its nominal pose, mm.
    marker_unevenness : "even" | "fig11" | "strong" (``scene.UNEVENNESS_LEVELS``).
    marker_features : ((name, feature), ...) per-marker overrides (``scene.MARKER_FEATURES``),
        e.g. (("blue", "hollow_shell"),).
    marker_contrast : marker jelly signal relative to PVC (1.1: similar brightness; 0.45:
        dim markers that Otsu's threshold loses, as in 5 of the thesis's 32 scans).
    debris_count : loose phantom pieces (thesis III-2: 2 of 32 scans).
    hidden_markers : names of markers absent from the scan (e.g. leaked, not filled).
    partial_marker : name of a marker whose centre is put on the border of the field of view
        (half of it outside), or None.
    breast_touches_marker : name of a marker the breast is moved against, or None.
    supersample_mm : largest sub-sample spacing for partial volume, mm.
    psf_sigma_mm : Gaussian point-spread function (blur) applied before the bias field and
        noise, σ in mm (0: none; box partial volume only).
    signal_scale : stored value of the PVC signal (float voxels before any DICOM scaling).
    holder_seed : seed of the marker holder's as-built draws (``holder_draws``): scans with
        the same holder seed show the same physical holder (the same offsets and fills).
    asbuilt_sd_mm : per-axis SD of each marker's as-built offset from its nominal RBF position
        (manufacturing and assembly tolerance), mm; fixed per holder.
    air_fraction_mean : mean volume fraction of air in a marker (partial fill; 0 = full). The
        air rises to the top in the scanner frame (``SCANNER_UP_PCS``), above a flat fluid
        level, whatever the holder's pose.
    air_fraction_spread : each marker's air fraction is ``air_fraction_mean`` plus this times
        a holder draw uniform in [−1, 1] (clipped to [0, 0.9]).
    distortion_mm_at_150mm : gradient non-linearity: the displacement of the image at 150 mm
        from the isocentre, mm; it grows with the cube of the distance
        (``distortion_pcs_mm``).
    chemical_shift_px : shift of the markers' jelly (a lipid) against the PVC phantom along the
        readout (the row direction of the scan), in pixels (fat-water shift / bandwidth per
        pixel); 0 = none.
    description : one line for humans.
    """

    name: str = "scan"
    seed: int = 0
    voxel_mm: tuple = (1.5, 1.5, 1.5)
    matrix: tuple | None = None
    margin_mm: float = 10.0
    fov_offset_mm: tuple = (0.0, 0.0, 0.0)
    orientation: str = "axial"
    oblique_max_deg: float = 30.0
    snr: float | None = 40.0
    bias_strength: float = 0.1
    tilt_max_deg: float = 15.0
    shift_max_mm: float = 150.0
    marker_unevenness: str = "fig11"
    marker_features: tuple = ()
    marker_contrast: float = 1.1
    debris_count: int = 0
    hidden_markers: tuple = ()
    partial_marker: str | None = None
    breast_touches_marker: str | None = None
    supersample_mm: float = 0.4
    psf_sigma_mm: float = 0.0
    signal_scale: float = 1000.0
    holder_seed: int = 0
    asbuilt_sd_mm: float = 0.0
    air_fraction_mean: float = 0.0
    air_fraction_spread: float = 0.0
    distortion_mm_at_150mm: float = 0.0
    chemical_shift_px: float = 0.0
    description: str = ""

    def __post_init__(self):
        # normalise JSON lists to tuples so recipes compare and hash
        object.__setattr__(self, "voxel_mm", tuple(float(v) for v in self.voxel_mm))
        if self.matrix is not None:
            object.__setattr__(self, "matrix", tuple(int(v) for v in self.matrix))
        object.__setattr__(self, "fov_offset_mm", tuple(float(v) for v in self.fov_offset_mm))
        object.__setattr__(
            self, "marker_features", tuple((str(n), str(f)) for n, f in self.marker_features)
        )
        object.__setattr__(self, "hidden_markers", tuple(self.hidden_markers))
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the field on a bad value."""
        if len(self.voxel_mm) != 3 or min(self.voxel_mm) <= 0:
            raise ValueError(f"{self.name}: voxel_mm must be 3 positive mm, got {self.voxel_mm}")
        if self.matrix is not None and (len(self.matrix) != 3 or min(self.matrix) < 1):
            raise ValueError(f"{self.name}: matrix must be 3 positive counts, got {self.matrix}")
        if len(self.fov_offset_mm) != 3:
            raise ValueError(f"{self.name}: fov_offset_mm must have 3 values")
        if self.orientation not in ORIENTATIONS:
            raise ValueError(
                f"{self.name}: orientation {self.orientation!r} not one of {ORIENTATIONS}"
            )
        if self.snr is not None and not self.snr > 0:
            raise ValueError(f"{self.name}: snr must be positive or None, got {self.snr}")
        if not 0 <= self.bias_strength < 1:
            raise ValueError(
                f"{self.name}: bias_strength must be in [0, 1), got {self.bias_strength}"
            )
        if self.tilt_max_deg < 0 or self.shift_max_mm < 0:
            raise ValueError(f"{self.name}: tilt_max_deg and shift_max_mm must be >= 0")
        if self.marker_unevenness not in scene_mod.UNEVENNESS_LEVELS:
            raise ValueError(
                f"{self.name}: marker_unevenness {self.marker_unevenness!r} not one of "
                f"{scene_mod.UNEVENNESS_LEVELS}"
            )
        for marker, feature in self.marker_features:
            if feature not in scene_mod.MARKER_FEATURES:
                raise ValueError(
                    f"{self.name}: marker feature {feature!r} for {marker!r} not one of "
                    f"{scene_mod.MARKER_FEATURES}"
                )
        if self.psf_sigma_mm < 0:
            raise ValueError(f"{self.name}: psf_sigma_mm must be >= 0, got {self.psf_sigma_mm}")
        if self.asbuilt_sd_mm < 0 or self.air_fraction_spread < 0:
            raise ValueError(f"{self.name}: asbuilt_sd_mm and air_fraction_spread must be >= 0")
        if not 0 <= self.air_fraction_mean < 0.9:
            raise ValueError(
                f"{self.name}: air_fraction_mean must be in [0, 0.9), got {self.air_fraction_mean}"
            )
        if self.debris_count < 0 or self.supersample_mm <= 0 or self.marker_contrast <= 0:
            raise ValueError(
                f"{self.name}: debris_count >= 0, supersample_mm > 0, marker_contrast > 0"
            )

    @classmethod
    def from_dict(cls, data: dict) -> ScanRecipe:
        """Build from a JSON mapping; unknown keys raise ValueError naming them."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown recipe fields {sorted(unknown)}; known: {sorted(known)}")
        return cls(**data)

    def to_dict(self) -> dict:
        """A JSON-ready mapping (tuples as lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


@dataclasses.dataclass(frozen=True, eq=False)
class ScanTruth:
    """Ground truth of one simulated scan.

    Attributes
    ----------
    recipe : the ``ScanRecipe`` rendered.
    scene : the ``Scene`` rendered (after the recipe's variations; hidden markers kept).
    pcs_from_rbf : (4, 4) the scanner pose of the robot (rigid): RBF mm -> PCS (LPS) mm.
    pcs_from_dcs : (4, 4) the volume's geometry (eq. 23), as in the ``Volume``.
    marker_names : the six names, Table III order.
    markers_rbf_mm, markers_pcs_mm, markers_dcs_mm : (6, 3) true marker centres in each frame.
    markers_present : (6,) bool, False for hidden markers.
    marker_fraction_in_fov : (6,) fraction of each marker's ball inside the field of view
        (the box of voxel centres grown by half a voxel); 0 for hidden markers.
    markers_in_fov : (6,) bool, present and wholly inside the field of view.
    marker_even : (6,) bool, uniform sphere (its intensity centroid is its centre).
    markers_signal_centroid_rbf_mm : (6, 3) centroid of each marker's noise-free signal, RBF
        mm. It departs from the centre for uneven markers (partial fill, dark cap, bubble,
        patches): the bias of any centroid-based detector, for comparison.
    lesions_rbf_mm, lesions_pcs_mm, lesions_dcs_mm : (L, 3) lesion centres.
    lesion_radii_mm : (L,).
    debris_rbf_mm : (D, 3) debris centres.
    noise_sigma : per-channel Gaussian σ in stored units (0 without noise).
    markers_nominal_rbf_mm : (6, 3) the markers' nominal centres (what the robot model
        knows); ``markers_rbf_mm`` are the as-built ones (equal without ``asbuilt_sd_mm``).
    markers_seen_pcs_mm : (6, 3) where each sphere's centre appears in the image, PCS mm:
        the true centre moved by the gradient non-linearity and the chemical shift.
    lesions_seen_pcs_mm : (L, 3) where each lesion appears in the image (distortion only).
    """

    recipe: ScanRecipe
    scene: Scene
    pcs_from_rbf: np.ndarray
    pcs_from_dcs: np.ndarray
    marker_names: tuple
    markers_rbf_mm: np.ndarray
    markers_pcs_mm: np.ndarray
    markers_dcs_mm: np.ndarray
    markers_present: np.ndarray
    marker_fraction_in_fov: np.ndarray
    markers_in_fov: np.ndarray
    marker_even: np.ndarray
    markers_signal_centroid_rbf_mm: np.ndarray
    lesions_rbf_mm: np.ndarray
    lesions_pcs_mm: np.ndarray
    lesions_dcs_mm: np.ndarray
    lesion_radii_mm: np.ndarray
    debris_rbf_mm: np.ndarray
    noise_sigma: float
    markers_nominal_rbf_mm: np.ndarray | None = None
    markers_seen_pcs_mm: np.ndarray | None = None
    lesions_seen_pcs_mm: np.ndarray | None = None

    @property
    def rbf_from_pcs(self) -> np.ndarray:
        return frames.invert(self.pcs_from_rbf)

    @property
    def rbf_from_dcs(self) -> np.ndarray:
        """(4, 4) DCS -> RBF: what the calibration (eq. 16) estimates."""
        return self.rbf_from_pcs @ self.pcs_from_dcs

    def to_dict(self) -> dict:
        """JSON-ready mapping of the truth (arrays as nested lists, mm)."""
        out = {"render_version": RENDER_VERSION, "recipe": self.recipe.to_dict()}
        for f in dataclasses.fields(self):
            if f.name in ("recipe", "scene"):
                continue
            v = getattr(self, f.name)
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
        out["marker_names"] = list(self.marker_names)
        out["rbf_from_dcs"] = self.rbf_from_dcs.tolist()
        return out


# --------------------------------------------------------------------------- poses


def _rotation_about(axis, angle_rad) -> np.ndarray:
    """Rodrigues: rotation (3, 3) by ``angle_rad`` about unit ``axis`` (3,)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1 - math.cos(angle_rad)) * (k @ k)


def _random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """Rotation about a uniform random axis by an angle uniform in [0, max_deg]."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    return _rotation_about(axis, math.radians(rng.uniform(0.0, max_deg)))


def nominal_pcs_from_rbf(centre_rbf_mm=SCENE_CENTRE_RBF_MM) -> np.ndarray:
    """(4, 4) the robot's nominal pose: ``centre_rbf_mm`` at the isocentre, axes as
    ``NOMINAL_PCS_FROM_RBF_ROTATION``."""
    rot = NOMINAL_PCS_FROM_RBF_ROTATION
    return frames.make_transform(rot, -rot @ np.asarray(centre_rbf_mm, dtype=float))


def random_pose(
    rng: np.random.Generator,
    tilt_max_deg: float = 15.0,
    shift_max_mm: float = 150.0,
    centre_rbf_mm=SCENE_CENTRE_RBF_MM,
) -> np.ndarray:
    """A random scanner pose of the robot, ``pcs_from_rbf`` (4, 4), rigid.

    The nominal pose (``nominal_pcs_from_rbf``) turned about ``centre_rbf_mm`` by a rotation of
    uniform random axis and angle uniform in [0, ``tilt_max_deg``], then shifted by a vector
    uniform in the ball of radius ``shift_max_mm``. So the angle of
    ``R · R_nominalᵀ`` is at most ``tilt_max_deg`` and ``‖pcs_from_rbf(centre)‖ ≤ shift_max_mm``.

    Parameters
    ----------
    rng : the random generator (the only source of randomness).
    tilt_max_deg : largest rotation, degrees.
    shift_max_mm : largest translation of ``centre_rbf_mm`` from the isocentre, mm.
    centre_rbf_mm : (3,) RBF point put at the isocentre by the nominal pose.

    Examples
    --------
    >>> T = random_pose(np.random.default_rng(0), 15.0, 150.0)
    >>> T.shape
    (4, 4)
    """
    tilt = _random_rotation(rng, tilt_max_deg)
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    shift = direction * shift_max_mm * rng.uniform() ** (1.0 / 3.0)
    rot = tilt @ NOMINAL_PCS_FROM_RBF_ROTATION
    centre = np.asarray(centre_rbf_mm, dtype=float)
    return frames.make_transform(rot, shift - rot @ centre)


def _scan_axes(orientation: str, rng: np.random.Generator, oblique_max_deg: float):
    """Row and column direction cosines (3,), (3,) in PCS (LPS) of a scan orientation.

    axial: rows along +x (L), columns along +y (P), n = +z; coronal: r = +x, c = −z,
    n = +y; sagittal: r = +y, c = −z, n = −x; oblique: axial turned by a random rotation of
    up to ``oblique_max_deg``.
    """
    x, y, z = np.eye(3)
    if orientation == "axial":
        return x, y
    if orientation == "coronal":
        return x, -z
    if orientation == "sagittal":
        return y, -z
    rot = _random_rotation(rng, oblique_max_deg)
    return rot @ x, rot @ y


# --------------------------------------------------------------------------- scene


def holder_draws(holder_seed: int, n: int = 6):
    """The as-built holder's standardised draws: offsets (n, 3) ~ N(0, 1) and fills (n,) ~ U(−1, 1).

    One holder seed is one physical holder: ``ScanRecipe.asbuilt_sd_mm`` scales the offsets
    and ``air_fraction_spread`` the fills, so changing those sizes (as the lab preset's fit
    does) keeps every marker's direction and rank (common random numbers).
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(holder_seed), 13]))
    return rng.standard_normal((n, 3)), rng.uniform(-1.0, 1.0, size=n)


def marker_air_fractions(recipe: ScanRecipe, n: int = 6) -> np.ndarray:
    """(n,) each marker's air volume fraction under ``recipe`` (0 = full), fixed per holder."""
    _, u = holder_draws(recipe.holder_seed, n)
    return np.clip(recipe.air_fraction_mean + recipe.air_fraction_spread * u, 0.0, 0.9)


def distortion_pcs_mm(points_pcs_mm, mm_at_150mm: float) -> np.ndarray:
    """Gradient non-linearity: displacement (..., 3) mm of the image of PCS points (..., 3).

    ``d(p) = D · (|p| / 150 mm)² · (a ⊙ p) / 150 mm`` about the isocentre (the PCS origin),
    with ``a = DISTORTION_SHAPE``: zero at the isocentre, ``D = mm_at_150mm`` at 150 mm along
    x or y, growing with the cube of the distance. Residual non-linearity after a vendor's
    correction is of the order of a millimetre at 150-200 mm; the shape is illustrative
    (the scanner's spherical-harmonic coefficients are not published).
    """
    p = np.asarray(points_pcs_mm, dtype=float)
    r2 = np.sum(p * p, axis=-1, keepdims=True) / 150.0**2
    return mm_at_150mm * r2 * (p * DISTORTION_SHAPE) / 150.0


def _pose(recipe: ScanRecipe) -> np.ndarray:
    streams = np.random.SeedSequence(recipe.seed).spawn(6)
    return random_pose(np.random.default_rng(streams[0]), recipe.tilt_max_deg, recipe.shift_max_mm)


def scene_for_recipe(
    recipe: ScanRecipe, scene: Scene | None = None, pcs_from_rbf: np.ndarray | None = None
) -> Scene:
    """The scene a recipe renders: ``scene`` (default ``default_scene()``) with the recipe's
    marker looks and contrast, the holder's as-built offsets and partial fills (air up in the
    scanner frame of the pose ``pcs_from_rbf``, default the recipe's), breast contact and
    debris (hidden markers are kept here; ``render_calibration_scan`` leaves them out of the
    image)."""
    scene = scene_mod.default_scene() if scene is None else scene
    streams = np.random.SeedSequence(recipe.seed).spawn(6)
    rng_markers = np.random.default_rng(streams[2])
    rng_debris = np.random.default_rng(streams[3])
    mk = scene.markers
    looks = list(
        scene_mod.random_marker_looks(
            rng_markers, recipe.marker_unevenness, len(mk.names), mk.radius_mm
        )
    )
    for name, feature in recipe.marker_features:
        looks[mk.index(name)] = scene_mod.marker_look_feature(feature, rng_markers, mk.radius_mm)
    centres = mk.centres_rbf_mm
    if recipe.asbuilt_sd_mm > 0:
        z, _ = holder_draws(recipe.holder_seed, len(mk.names))
        centres = centres + recipe.asbuilt_sd_mm * z
    if recipe.air_fraction_mean > 0 or recipe.air_fraction_spread > 0:
        pose = _pose(recipe) if pcs_from_rbf is None else np.asarray(pcs_from_rbf, float)
        up_rbf = pose[:3, :3].T @ SCANNER_UP_PCS  # the pose is rigid: R⁻¹ = Rᵀ
        up = tuple(float(x) for x in up_rbf / np.linalg.norm(up_rbf))
        air = marker_air_fractions(recipe, len(mk.names))
        looks = [
            dataclasses.replace(look, fill_fraction=float(1.0 - a), fill_up_rbf=up)
            if a > 0
            else look
            for look, a in zip(looks, air, strict=True)
        ]
    markers = dataclasses.replace(
        mk,
        centres_rbf_mm=centres,
        looks=tuple(looks),
        signal=recipe.marker_contrast * (scene.breast.signal if scene.breast else 1.0),
    )
    scene = scene.replace(markers=markers)
    if recipe.breast_touches_marker:
        scene = scene_mod.with_breast_touching(scene, recipe.breast_touches_marker)
    if recipe.debris_count:
        scene = scene.replace(
            debris=scene.debris + scene_mod.random_debris(rng_debris, scene, recipe.debris_count)
        )
    return scene


# --------------------------------------------------------------------------- grid


def _plan_grid(recipe, scene, pcs_from_rbf, rng_orient):
    """Scan axes, first-voxel position and matrix covering the ROI: returns
    (row_dir, col_dir, p0_pcs_mm, matrix (K, I, J))."""
    row_dir, col_dir = _scan_axes(recipe.orientation, rng_orient, recipe.oblique_max_deg)
    n = np.cross(row_dir, col_dir)
    axes = np.stack([n, col_dir, row_dir])  # (3, 3): rows are the (k, i, j) directions in PCS
    spacing = np.asarray(recipe.voxel_mm)
    box = scene_mod.roi_box_rbf_mm(scene, margin_mm=0.0)
    corners = np.array(
        [[box[a][0], box[b][1], box[c][2]] for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    )
    uvw = frames.apply(pcs_from_rbf, corners) @ axes.T  # (8, 3) scan-axis coordinates
    lo, hi = uvw.min(axis=0), uvw.max(axis=0)
    centre = 0.5 * (lo + hi) + np.asarray(recipe.fov_offset_mm)
    if recipe.matrix is not None:
        matrix = np.asarray(recipe.matrix)
    else:
        matrix = np.ceil((hi - lo + 2 * recipe.margin_mm) / spacing).astype(int) + 1
    start = centre - (matrix - 1) * spacing / 2.0
    if recipe.partial_marker:
        start, matrix = _cut_at_marker(recipe, scene, pcs_from_rbf, axes, start, matrix, spacing)
    p0 = start @ axes  # back to PCS
    return row_dir, col_dir, p0, tuple(int(m) for m in matrix)


def _cut_at_marker(recipe, scene, pcs_from_rbf, axes, start, matrix, spacing):
    """Move one face of the field of view onto the centre of ``recipe.partial_marker``.

    Of the six faces, the one that keeps the other markers farthest inside is cut.
    """
    mk = scene.markers
    uvw = frames.apply(pcs_from_rbf, mk.centres_rbf_mm) @ axes.T  # (6, 3)
    m = mk.index(recipe.partial_marker)
    others = np.delete(uvw, m, axis=0)
    best = None
    for axis in range(3):
        for side in (-1, 1):
            face = uvw[m, axis]
            # margin of the others from the new face, on the kept side
            margin = (others[:, axis] - face) * -side
            score = margin.min() - mk.radius_mm
            if best is None or score > best[0]:
                best = (score, axis, side, face)
    _, axis, side, face = best
    start = start.copy()
    matrix = matrix.copy()
    end = start + (matrix - 1) * spacing
    if side > 0:  # cut the upper face: last voxel centre half a voxel below the marker centre
        end[axis] = face - spacing[axis] / 2.0
    else:
        start[axis] = face + spacing[axis] / 2.0
    matrix[axis] = int(np.floor((end[axis] - start[axis]) / spacing[axis] + 1e-9)) + 1
    return start, matrix


# --------------------------------------------------------------------------- rendering


def _object_blocks(scene, rbf_from_dcs, spacing, matrix, pad_vox: int = 1) -> list:
    """Index blocks (tuples of 3 slices) holding each box of ``scene.object_boxes_rbf_mm``.

    Outside all blocks the signal is 0 (a pad of one voxel covers the partial-volume rim).
    """
    index_from_rbf = np.linalg.inv(rbf_from_dcs)
    index_from_rbf[:3] /= spacing[:, None]
    blocks = []
    for lo, hi in scene_mod.object_boxes_rbf_mm(scene):
        corners = np.array([[(lo, hi)[a][0], (lo, hi)[b][1], (lo, hi)[c][2]]
                            for a in (0, 1) for b in (0, 1) for c in (0, 1)])  # fmt: skip
        ijk = frames.apply(index_from_rbf, corners)
        first = np.maximum(np.floor(ijk.min(axis=0)).astype(int) - pad_vox, 0)
        last = np.minimum(np.ceil(ijk.max(axis=0)).astype(int) + pad_vox + 1, matrix)
        if np.all(last > first):
            blocks.append(tuple(slice(f, t) for f, t in zip(first, last, strict=True)))
    return blocks


def _render_signal(
    scene, rbf_from_dcs, spacing, matrix, supersample_mm, chunk=200_000, warp=None, pad_vox=1
):
    """Noise-free partial-volume signal (K, I, J) float64 of ``scene`` on the scan grid.

    Works block by block (``_object_blocks``); blocks may overlap (a marker touching the
    breast), and then write the same values twice. ``warp`` (optional) maps the RBF points
    of voxel centres (n, 3) to the RBF points whose signal they show (the inverse of the
    scanner's distortion); sub-voxel samples keep their offsets (the warp's Jacobian is the
    identity to 1e-3). ``pad_vox`` widens the blocks by the largest displacement.
    """
    lin = rbf_from_dcs[:3, :3] * spacing  # columns: RBF step per k, i, j index
    origin = rbf_from_dcs[:3, 3]
    half_diag = 0.5 * float(np.linalg.norm(spacing))
    counts = np.maximum(np.ceil(spacing / supersample_mm).astype(int), 1)
    grids = [((np.arange(c) + 0.5) / c - 0.5) for c in counts]
    sub = np.stack(np.meshgrid(*grids, indexing="ij"), axis=-1).reshape(-1, 3) @ lin.T  # (s, 3)
    step = max(1, chunk // len(sub))
    signal = np.zeros(matrix)
    for block in _object_blocks(scene, rbf_from_dcs, spacing, matrix, pad_vox=pad_vox):
        k, i, j = (np.arange(sl.start, sl.stop, dtype=float) for sl in block)
        pts = (
            origin
            + k[:, None, None, None] * lin[:, 0]
            + i[None, :, None, None] * lin[:, 1]
            + j[None, None, :, None] * lin[:, 2]
        ).reshape(-1, 3)
        if warp is not None:
            pts = warp(pts)
        out = np.empty(len(pts))
        near = scene_mod.edge_distance_bound_rbf(scene, pts) < half_diag
        # voxels holding one constant signal: their centre value is exact
        out[~near] = scene_mod.intensity_rbf(scene, pts[~near])
        # partial volume: mean over a regular sub-voxel grid
        edge = np.flatnonzero(near)
        for a in range(0, len(edge), step):
            idx = edge[a : a + step]
            out[idx] = scene_mod.intensity_rbf(scene, pts[idx][:, None, :] + sub[None]).mean(axis=1)
        signal[block] = out.reshape(signal[block].shape)
    return signal


def _bias_field(rng: np.random.Generator, matrix, strength: float) -> np.ndarray:
    """Smooth multiplicative field (K, I, J): 1 + strength·P, P quadratic, max |P| = 1.

    P is drawn in normalised scan coordinates u ∈ [−1, 1]³, an affine image of the scanner
    coordinates, so it is also a quadratic of PCS.
    """
    if strength == 0:
        return np.ones(matrix)
    u = [np.linspace(-1.0, 1.0, m) for m in matrix]
    k, i, j = (u[0][:, None, None], u[1][None, :, None], u[2][None, None, :])
    c = rng.standard_normal(10)
    poly = (
        c[0] * k + c[1] * i + c[2] * j
        + 0.5 * (c[3] * k * k + c[4] * i * i + c[5] * j * j)
        + 0.5 * (c[6] * k * i + c[7] * k * j + c[8] * i * j)
    )  # fmt: skip
    poly = poly - poly.mean()
    poly = poly / np.abs(poly).max()
    return 1.0 + strength * poly


def _ball_grid(radius_mm: float, step_mm: float) -> np.ndarray:
    """(m, 3) centres of a cubic ``step_mm`` grid inside the ball of ``radius_mm`` (quadrature)."""
    g = np.arange(-radius_mm + step_mm / 2, radius_mm, step_mm)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    return grid[np.einsum("ij,ij->i", grid, grid) <= radius_mm * radius_mm]


def _fraction_in_box(centres_dcs, radius_mm, lo, hi, step_mm=0.5) -> np.ndarray:
    """Volume fraction (m,) of balls (centres (m, 3), DCS mm) inside the box [lo, hi]."""
    pts = centres_dcs[:, None, :] + _ball_grid(radius_mm, step_mm)[None]
    return np.all((pts >= lo) & (pts <= hi), axis=-1).mean(axis=1)


def _signal_centroids_rbf(scene: Scene, step_mm: float = 0.25) -> np.ndarray:
    """(n, 3) RBF mm: centroid of each marker's signal on a ``step_mm`` grid in its ball.

    A marker overrides everything in its ball (``scene.intensity_xyz`` paints it last), so a
    centroid depends on the marker alone (centre, radius, look, signal): kept per marker, as
    computed (every procedure's scan of the same phantom has the same markers)."""
    mk = scene.markers
    grid = None
    out = []
    for c, look in zip(mk.centres_rbf_mm, mk.looks, strict=True):
        key = (np.asarray(c, float).tobytes(), float(mk.radius_mm), look, float(mk.signal),
               float(step_mm))  # fmt: skip
        try:
            kept = _CENTROIDS.get(key)
        except TypeError:  # a look holding arrays (not hashable): computed, not kept
            key, kept = None, None
        if kept is None:
            grid = _ball_grid(mk.radius_mm, step_mm) if grid is None else grid
            w = scene_mod.intensity_rbf(scene, c + grid)
            kept = c + (w @ grid) / w.sum() if w.sum() > 0 else np.asarray(c, float)
            if key is not None:
                if len(_CENTROIDS) > 1024:
                    _CENTROIDS.clear()
                _CENTROIDS[key] = np.array(kept, dtype=float)
        out.append(kept)
    return np.array(out)


#: ``_signal_centroids_rbf``'s markers already computed: {marker key: centroid (3,)}
_CENTROIDS: dict = {}


def render_calibration_scan(recipe: ScanRecipe, scene: Scene | None = None):
    """Render one 3D calibration scan and its ground truth.

    Parameters
    ----------
    recipe : the ``ScanRecipe`` (seed, geometry, noise, variations).
    scene : the phantom world in RBF; default ``scene.default_scene()``. The recipe's
        variations (marker looks, debris, breast contact) are applied on top.

    Returns
    -------
    volume : ``Volume`` with voxels (K, I, J) float32 (stored units: PVC ≈
        ``recipe.signal_scale``), ``spacing_mm = recipe.voxel_mm`` and ``pcs_from_dcs``;
        its metadata holds the recipe's name, seed and series description.
        ``write_scan`` adds the Siemens MAGNETOM Aera tags (``imaging.dicom_writer.write_series``).
    truth : ``ScanTruth``: pose, marker and lesion centres in RBF, PCS and DCS, which markers
        are in the field of view.

    Examples
    --------
    >>> vol, truth = render_calibration_scan(ScanRecipe(seed=1, snr=None))
    >>> truth.markers_dcs_mm.shape
    (6, 3)
    """
    streams = np.random.SeedSequence(recipe.seed).spawn(6)
    rng_pose, rng_orient, _, _, rng_bias, rng_noise = (np.random.default_rng(s) for s in streams)
    pcs_from_rbf = random_pose(rng_pose, recipe.tilt_max_deg, recipe.shift_max_mm)
    full_scene = scene_for_recipe(recipe, scene, pcs_from_rbf)
    row_dir, col_dir, p0, matrix = _plan_grid(recipe, full_scene, pcs_from_rbf, rng_orient)
    spacing = np.asarray(recipe.voxel_mm, dtype=float)
    pcs_from_dcs = pcs_from_dcs_matrix(row_dir, col_dir, p0, spacing)
    rbf_from_dcs = frames.invert(pcs_from_rbf) @ pcs_from_dcs
    dcs_from_pcs = frames.invert(pcs_from_dcs)

    rbf_from_pcs = frames.invert(pcs_from_rbf)
    # chemical shift: the jelly's image moves along the readout (the row direction)
    shift_pcs = recipe.chemical_shift_px * spacing[2] * np.asarray(row_dir, float)
    shift_rbf = rbf_from_pcs[:3, :3] @ shift_pcs
    seen = full_scene
    if recipe.chemical_shift_px:
        seen = seen.replace(
            markers=dataclasses.replace(
                seen.markers, centres_rbf_mm=seen.markers.centres_rbf_mm + shift_rbf
            )
        )
    if recipe.hidden_markers:
        seen = scene_mod.without_markers(seen, recipe.hidden_markers)
    warp, pad_vox = None, 1
    if recipe.distortion_mm_at_150mm:
        dist = recipe.distortion_mm_at_150mm

        def warp(pts_rbf):  # the image at q shows the object at p with p + d(p) = q
            q = frames.apply(pcs_from_rbf, pts_rbf)
            p = q - distortion_pcs_mm(q, dist)
            p = q - distortion_pcs_mm(p, dist)  # one fixed-point step: error ~ |d|·|∇d|
            return frames.apply(rbf_from_pcs, p)

        corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], float) * (
            (np.asarray(matrix) - 1) * spacing
        )
        reach = np.linalg.norm(
            distortion_pcs_mm(frames.apply(pcs_from_dcs, corners), dist), axis=-1
        ).max()
        pad_vox = 1 + int(np.ceil(reach / spacing.min()))
    breast_signal = full_scene.breast.signal if full_scene.breast is not None else 1.0
    signal = _render_signal(
        seen, rbf_from_dcs, spacing, matrix, recipe.supersample_mm, warp=warp, pad_vox=pad_vox
    )
    signal *= recipe.signal_scale / breast_signal
    if recipe.psf_sigma_mm > 0:
        from scipy import ndimage

        signal = ndimage.gaussian_filter(signal, recipe.psf_sigma_mm / spacing, mode="constant")
    signal *= _bias_field(rng_bias, matrix, recipe.bias_strength)
    signal = signal.astype(np.float32)
    sigma = 0.0
    if recipe.snr is not None:
        sigma = recipe.signal_scale / recipe.snr
        noise = rng_noise.standard_normal((2,) + matrix, dtype=np.float32)
        noise *= np.float32(sigma)
        signal = np.hypot(signal + noise[0], noise[1])  # Rician: |S + n_re + i n_im|
    voxels = signal

    mk = full_scene.markers
    names = tuple(mk.names)
    markers_pcs = frames.apply(pcs_from_rbf, mk.centres_rbf_mm)
    markers_dcs = frames.apply(dcs_from_pcs, markers_pcs)
    present = np.array([n not in recipe.hidden_markers for n in names])
    extent = (np.asarray(matrix) - 1) * spacing
    fraction = _fraction_in_box(markers_dcs, mk.radius_mm, -spacing / 2, extent + spacing / 2)
    fraction = np.where(present, fraction, 0.0)
    les = full_scene.lesions
    lesions_pcs = frames.apply(pcs_from_rbf, les.centres_rbf_mm)
    debris = np.array([b.centre_rbf_mm for b in full_scene.debris], dtype=float).reshape(-1, 3)
    truth = ScanTruth(
        recipe=recipe,
        scene=full_scene,
        pcs_from_rbf=pcs_from_rbf,
        pcs_from_dcs=pcs_from_dcs,
        marker_names=names,
        markers_rbf_mm=np.array(mk.centres_rbf_mm),
        markers_pcs_mm=markers_pcs,
        markers_dcs_mm=markers_dcs,
        markers_present=present,
        marker_fraction_in_fov=fraction,
        markers_in_fov=present & (fraction > 0.999),
        marker_even=np.array([look.is_even for look in mk.looks]),
        markers_signal_centroid_rbf_mm=_signal_centroids_rbf(full_scene),
        lesions_rbf_mm=np.array(les.centres_rbf_mm),
        lesions_pcs_mm=lesions_pcs,
        lesions_dcs_mm=frames.apply(dcs_from_pcs, lesions_pcs),
        lesion_radii_mm=np.array(les.radii_mm),
        debris_rbf_mm=debris,
        noise_sigma=float(sigma),
        markers_nominal_rbf_mm=np.array(scene_mod.default_scene().markers.centres_rbf_mm)
        if scene is None
        else np.array(scene.markers.centres_rbf_mm),
        markers_seen_pcs_mm=markers_pcs
        + distortion_pcs_mm(markers_pcs, recipe.distortion_mm_at_150mm)
        + shift_pcs,
        lesions_seen_pcs_mm=lesions_pcs
        + distortion_pcs_mm(lesions_pcs, recipe.distortion_mm_at_150mm),
    )
    metadata = {
        "source": "sunram_lab.world.scans",
        "recipe": recipe.name,
        "seed": recipe.seed,
        "SeriesDescription": f"sim calibration {recipe.name}"[:64],
    }
    volume = Volume(voxels=voxels, spacing_mm=spacing, pcs_from_dcs=pcs_from_dcs, metadata=metadata)
    return volume, truth


def write_scan(recipe: ScanRecipe, folder, scene: Scene | None = None) -> tuple[Path, ScanTruth]:
    """Render ``recipe`` and write it as a DICOM MR series plus ``truth.json`` into ``folder``.

    The series goes to ``folder/dicom`` through ``sunram_lab.imaging.dicom_writer.write_series``
    (Siemens MAGNETOM Aera tags, uint16 with rescale slope/intercept, HFP); its UIDs are
    derived from the recipe's name and seed, so a rebuild writes identical files.
    ``truth.json`` holds ``ScanTruth.to_dict()``.

    Parameters
    ----------
    recipe : the scan to render.
    folder : output folder (created).
    scene : the phantom world; default ``scene.default_scene()``.

    Returns
    -------
    (folder, truth).
    """
    import pydicom.uid

    from ..imaging import dicom_writer

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    volume, truth = render_calibration_scan(recipe, scene)
    # the UIDs' seed (its text predates the world package: kept, so a rebuild stays identical)
    key = [f"sunram_lab.sim:{recipe.name}:{recipe.seed}"]
    dicom_writer.write_series(
        volume,
        folder / "dicom",
        series_description=volume.metadata["SeriesDescription"],
        manufacturer_model="MAGNETOM Aera",
        series_uid=pydicom.uid.generate_uid(entropy_srcs=key + ["series"]),
        study_uid=pydicom.uid.generate_uid(entropy_srcs=key + ["study"]),
        frame_of_reference_uid=pydicom.uid.generate_uid(entropy_srcs=key + ["for"]),
    )
    (folder / "truth.json").write_text(json.dumps(truth.to_dict(), indent=1))
    return folder, truth
