"""The ``lab`` preset of the calibration scene, and a model of the thesis's manual pick.

The ``clean`` twin (``world.scans`` with its defaults) has ideal spheres at their nominal
positions in an undistorted scanner, and its "manual pick" is the truth snapped to voxels.
The lab the thesis measured in (III-2, III-3) had physical error sources the clean twin
lacks; the ``lab`` preset adds each as a documented, seeded ``ScanRecipe`` parameter:

(a) **as-built offsets** (``asbuilt_sd_mm``): each marker sits off its nominal RBF position
    by a fixed amount, the same in every scan of one holder (``holder_seed``);
(b) **partial fills** (``air_fraction_mean``, ``air_fraction_spread``): the jelly does not
    fill the sphere; the air rises to the top in the scanner frame, above a flat level,
    whatever the holder's pose (thesis Fig. 11, III-2: "not of constant intensity");
(c) **gradient non-linearity** (``distortion_mm_at_150mm``), growing with the cube of the
    distance from the isocentre, and optionally the **chemical shift** of the jelly (a
    lipid) against the PVC along the readout (``chemical_shift_px``);
(d) **the manual pick** (``ManualPickModel``, ``manual_pick``): a person clicking the centre
    of the visible bright blob on the three orthogonal MPR views, at voxel precision.

Two of these are free and fitted to the thesis's overall means only (``LAB_PRESET``'s
provenance; ``studies.calibration_budget.fit_lab_preset``); the others are set from physics
and kept fixed.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.ndimage as ndi

from ..imaging.filters import smooth
from ..imaging.volume import Volume
from .scans import ScanRecipe

__all__ = [
    "ManualPickModel",
    "manual_pick",
    "manual_picks",
    "LabPreset",
    "LAB_PRESET",
    "lab_recipe",
    "clean_recipe",
]


@dataclasses.dataclass(frozen=True)
class ManualPickModel:
    """How a person picks a marker's centre on the three orthogonal MPR views (IV-B).

    The person starts at the marker, and on each view in turn (the slice through the current
    point perpendicular to k, then to i, then to j) clicks the centre of the visible bright
    blob: the area centroid of the connected pixels above the visibility level, plus the
    hand's jitter, rounded to a pixel ("the manual selection ... was limited to single
    voxels"). Each click sets the two in-plane coordinates; the cycle is repeated.

    Attributes
    ----------
    visible_fraction : a pixel is part of the blob when it is brighter than the background
        by this fraction of the blob's contrast (0.5: the half level, as a window set on the
        marker shows it).
    click_sd_vox : SD of the hand's jitter per click and axis, voxels (before rounding).
    cycles : passes over the three views.
    eye_sigma_mm : the smoothing the eye applies to a noisy view, mm.
    index_offset_vox : (3,) voxels added to the recorded (k, i, j) pick: 0 when picks and
        detections share one index origin, 1 when the picks were read in a viewer counting
        voxels from 1 and the detections from 0 (one reading tried for Table III).
    """

    visible_fraction: float = 0.5
    click_sd_vox: float = 0.3
    cycles: int = 2
    eye_sigma_mm: float = 0.75
    index_offset_vox: tuple = (0, 0, 0)


def _blob_centroid_2d(image, level, near):
    """Area centroid (2,) of the connected pixels above ``level`` nearest to ``near`` (2,)."""
    mask = image > level
    labels, n = ndi.label(mask)
    if n == 0:
        return np.asarray(near, float)
    pts = np.argwhere(labels > 0)
    nearest = pts[np.argmin(np.sum((pts - near) ** 2, axis=1))]
    own = np.argwhere(labels == labels[tuple(nearest)])
    return own.mean(axis=0)


def manual_pick(
    volume: Volume,
    start_dcs_mm,
    model: ManualPickModel,
    rng: np.random.Generator,
    radius_mm: float = 5.0,
) -> np.ndarray:
    """One simulated manual pick of the marker near ``start_dcs_mm``: DCS mm (3,).

    Parameters
    ----------
    volume : the calibration scan.
    start_dcs_mm : (3,) where the person starts (at the marker), DCS mm.
    model : the ``ManualPickModel``.
    rng : the hand's jitter.
    radius_mm : the marker's radius (the size of the box the person looks at).

    Returns (3,) DCS mm on the voxel grid (plus ``model.index_offset_vox``).
    """
    spacing = np.asarray(volume.spacing_mm, float)
    shape = np.asarray(volume.voxels.shape)
    reach = np.ceil((radius_mm + 4.0) / spacing).astype(int)
    centre = np.clip(np.round(np.asarray(start_dcs_mm, float) / spacing).astype(int), 0, shape - 1)
    lo = np.clip(centre - reach, 0, shape)
    hi = np.clip(centre + reach + 1, 0, shape)
    box = volume.voxels[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]].astype(float)
    if model.eye_sigma_mm > 0:
        box = smooth(box, spacing, model.eye_sigma_mm)
    # contrast: the blob's bright level against the surrounding background
    grid = (np.indices(box.shape).reshape(3, -1).T + lo - centre) * spacing
    dist = np.linalg.norm(grid, axis=1).reshape(box.shape)
    bright = np.percentile(box[dist <= radius_mm], 95)
    background = np.median(box[dist > radius_mm + 1.5]) if np.any(dist > radius_mm + 1.5) else 0.0
    level = background + model.visible_fraction * (bright - background)
    idx = centre - lo
    views = ((0, (1, 2)), (1, (0, 2)), (2, (0, 1)))
    for _ in range(model.cycles):
        for fixed, (a, b) in views:
            image = np.take(box, int(np.clip(idx[fixed], 0, box.shape[fixed] - 1)), axis=fixed)
            c = _blob_centroid_2d(image, level, idx[[a, b]])
            click = np.round(c + rng.normal(0.0, model.click_sd_vox, 2)).astype(int)
            idx[a] = np.clip(click[0], 0, box.shape[a] - 1)
            idx[b] = np.clip(click[1], 0, box.shape[b] - 1)
    return (idx + lo + np.asarray(model.index_offset_vox, float)) * spacing


def manual_picks(volume: Volume, starts_dcs_mm, model: ManualPickModel | None, rng) -> np.ndarray:
    """(n, 3) picks of every marker (``manual_pick``); ``model=None`` snaps the starts to voxels
    (the clean twin's reference)."""
    starts = np.asarray(starts_dcs_mm, float).reshape(-1, 3)
    spacing = np.asarray(volume.spacing_mm, float)
    if model is None:
        return np.round(starts / spacing) * spacing
    return np.array([manual_pick(volume, s, model, rng) for s in starts])


@dataclasses.dataclass(frozen=True)
class LabPreset:
    """The lab's physical error sources, each with its source (see the module docstring).

    Attributes
    ----------
    asbuilt_sd_mm : per-axis SD of the markers' as-built offsets, mm. FITTED to Table IV's
        overall mean residual (0.67 mm).
    air_fraction_mean : mean air fraction of a marker. FITTED to Table III's overall mean
        (3.03 mm, the thesis pipeline against manual picks).
    air_fraction_spread : half-width of the markers' spread around that mean (fixed: 0.5 of
        the mean, a hand-filled batch).
    distortion_mm_at_150mm : residual gradient non-linearity at 150 mm (fixed: 0.5 mm, the
        order of a vendor-corrected 1.5 T magnet's residual; the phantom sits near the
        isocentre).
    chemical_shift_px : jelly vs PVC along the readout (fixed: 0, both are lipid-like
        plasticised/paraffin materials; switch it on to see its effect).
    shift_max_mm : the phantom's largest distance from the isocentre (the lab centres the
        table on it: 40 mm).
    pick : the ``ManualPickModel``.
    holder_seed : the one holder of the 15 trials.
    provenance : how each value was set.

    Notes
    -----
    All of Table IV's 0.67 mm sits on the fixed as-built offsets, so the predicted per-marker
    SD (0.20 mm; thesis 0.43) is small and the markers differ every trial (ANOVA p ~ 1e-19;
    printed 0.0193, Table IV's printed per-marker values recomputed 0.164). No scan-to-scan
    term is added: the thesis's printed trials 1, 2, 3 and 14 agree per coordinate to
    0.1-0.3 mm and trial 15 alone moves by up to 2 mm (Green z 26.3-26.6 then 24.38), an
    occasional re-seating of the holder rather than a per-scan jitter, and its size is not
    documented; setting it would fit it to the SD or the ANOVA, which must stay predictions.
    """

    asbuilt_sd_mm: float = 0.35
    air_fraction_mean: float = 0.3
    air_fraction_spread_ratio: float = 0.5
    distortion_mm_at_150mm: float = 0.5
    chemical_shift_px: float = 0.0
    shift_max_mm: float = 40.0
    pick: ManualPickModel = ManualPickModel()
    holder_seed: int = 2024
    provenance: str = ""

    def with_(self, **changes) -> LabPreset:
        return dataclasses.replace(self, **changes)


#: The lab preset. Two values are fitted (``studies.calibration_budget.fit_lab_preset`` on
#: the first 6 of the 15 Table IV trials, holder 2024) to the thesis's overall means only:
#: ``asbuilt_sd_mm`` = 0.799 to Table IV's 0.67 mm and ``pick.click_sd_vox`` = 0.625 to
#: Table III's 3.03 mm. Under the reading that the manual picks were recorded one voxel off
#: per axis (``index_offset_vox`` = (1, 1, 1): voxels counted from 1 in the viewer, from 0 in
#: the detector); with no offset the jitter alone would have to be about 1.3 voxels per click,
#: and Table III's SD would come out near 1.3 mm (the thesis: 0.65 mm).
LAB_PRESET = LabPreset(
    asbuilt_sd_mm=0.799,
    pick=ManualPickModel(click_sd_vox=0.625, index_offset_vox=(1, 1, 1)),
    provenance=(
        "asbuilt_sd_mm and pick.click_sd_vox fitted to Table IV's 0.67 mm and Table III's "
        "3.03 mm (fit_lab_preset, trials 1-6); the other terms set from physics, not fitted"
    ),
)


def lab_recipe(recipe: ScanRecipe, preset: LabPreset = LAB_PRESET) -> ScanRecipe:
    """``recipe`` in the lab: the preset's holder, fills, distortion, chemical shift and poses."""
    return dataclasses.replace(
        recipe,
        name=recipe.name,
        holder_seed=preset.holder_seed,
        asbuilt_sd_mm=preset.asbuilt_sd_mm,
        air_fraction_mean=preset.air_fraction_mean,
        air_fraction_spread=preset.air_fraction_mean * preset.air_fraction_spread_ratio,
        distortion_mm_at_150mm=preset.distortion_mm_at_150mm,
        chemical_shift_px=preset.chemical_shift_px,
        shift_max_mm=preset.shift_max_mm,
    )


def clean_recipe(recipe: ScanRecipe) -> ScanRecipe:
    """``recipe`` in the clean twin: none of the lab's terms."""
    return dataclasses.replace(
        recipe,
        asbuilt_sd_mm=0.0,
        air_fraction_mean=0.0,
        air_fraction_spread=0.0,
        distortion_mm_at_150mm=0.0,
        chemical_shift_px=0.0,
    )
