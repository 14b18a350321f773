"""Tiny synthetic calibration scans for the calibration tests (no dependency on sunram_lab.world).

Spheres are rendered by supersampling each voxel (``supersample``³ sub-samples), so a marker
whose centre lies between voxels is drawn there exactly; then a Gaussian PSF and Gaussian
noise. Markers can be uneven: ``"hollow"`` (a shell), ``"cap"`` (a dark cap), ``"bubble"``
(a dark sphere inside). All positions are DCS mm.
"""

from __future__ import annotations

import numpy as np
import scipy.ndimage as ndi
from scipy.spatial.transform import Rotation

from sunram_lab import frames
from sunram_lab.imaging.volume import Volume, pcs_from_dcs_matrix


def _coverage(shape, spacing, inside, centre, reach_mm, supersample):
    """Add fractional coverage of an implicit solid ``inside(points_mm)`` near ``centre``."""
    lo = np.maximum(np.floor((centre - reach_mm) / spacing).astype(int), 0)
    hi = np.minimum(np.ceil((centre + reach_mm) / spacing).astype(int) + 1, shape)
    if np.any(hi <= lo):
        return None, None
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    axes = [
        ((np.arange(l, h)[:, None] + sub) * s).ravel()
        for l, h, s in zip(lo, hi, spacing, strict=True)
    ]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    frac = inside(grid).astype(np.float32)
    n = hi - lo
    frac = frac.reshape(n[0], supersample, n[1], supersample, n[2], supersample).mean((1, 3, 5))
    return tuple(slice(l, h) for l, h in zip(lo, hi, strict=True)), frac


def sphere_solid(centre, radius, kind="solid", direction=(0, 0, 1.0)):
    centre = np.asarray(centre, float)
    direction = np.asarray(direction, float) / np.linalg.norm(direction)

    def inside(p):
        q = p - centre
        r = np.linalg.norm(q, axis=-1)
        val = r <= radius
        if kind == "hollow":
            val &= r >= radius - 2.0
        elif kind == "cap":
            val &= q @ direction <= 0.45 * radius
        elif kind == "bubble":
            val &= np.linalg.norm(q - 0.45 * radius * direction, axis=-1) >= 0.4 * radius
        return val

    return inside


def render(
    shape,
    spacing_mm,
    spheres,
    pcs_from_dcs=None,
    psf_sigma_mm=0.6,
    noise=0.0,
    rng=None,
    boxes=(),
    supersample=4,
    background=0.0,
):
    """Volume with ``spheres`` = [(centre_dcs_mm, radius_mm, intensity, kind, direction)].

    ``boxes`` = [(lo_dcs_mm, hi_dcs_mm, intensity)] (e.g. a phantom block).
    """
    spacing = np.asarray(spacing_mm, float)
    vox = np.full(shape, background, np.float32)
    for lo, hi, value in boxes:
        lo_i = np.clip(np.round(np.asarray(lo) / spacing).astype(int), 0, shape)
        hi_i = np.clip(np.round(np.asarray(hi) / spacing).astype(int), 0, shape)
        vox[tuple(slice(a, b) for a, b in zip(lo_i, hi_i, strict=True))] = value
    for centre, radius, value, kind, direction in spheres:
        inside = sphere_solid(centre, radius, kind, direction)
        sl, frac = _coverage(
            shape, spacing, inside, np.asarray(centre, float), radius + 1.0, supersample
        )
        if sl is not None:
            vox[sl] = np.maximum(vox[sl], value * frac)
    if psf_sigma_mm:
        vox = ndi.gaussian_filter(vox, psf_sigma_mm / spacing)
    if noise:
        vox = vox + rng.normal(0.0, noise, vox.shape).astype(np.float32)
    if pcs_from_dcs is None:
        pcs_from_dcs = pcs_from_dcs_matrix([0, 1, 0], [0, 0, -1], [10.0, -20.0, 30.0], spacing)
    return Volume(vox.astype(np.float32), spacing, pcs_from_dcs)


def random_pose(rng, max_angle_rad=np.pi):
    """A random proper rotation (3, 3) with angle at most ``max_angle_rad``."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * rng.uniform(0, max_angle_rad)).as_matrix()


def calibration_scene(
    rng,
    markers_rbf_mm,
    spacing_mm=(1.5, 1.5, 1.5),
    kinds=None,
    noise=0.0,
    margin_mm=14.0,
    phantom=True,
    debris=0,
    drop=None,
    half_out=None,
    intensities=None,
    oblique=True,
    touch=None,
):
    """A scan of the constellation under a random scanner pose.

    Returns (volume, truth) with truth = dict(markers_dcs_mm (6, 3), markers_pcs_mm,
    rbf_from_pcs (4, 4), phantom_centre_pcs_mm).
    ``drop``: index of a marker left out (not rendered). ``half_out``: index of a marker the
    field of view cuts through its centre. ``touch``: index of a marker the phantom touches.
    """
    spacing = np.asarray(spacing_mm, float)
    markers = np.asarray(markers_rbf_mm, float)
    n = len(markers)
    kinds = kinds or ["solid"] * n
    intensities = intensities if intensities is not None else rng.uniform(0.8, 1.2, n)
    # scanner geometry: an oblique orientation (det(pcs_from_dcs) = -1, eq. 23)
    rot_scan = random_pose(rng, 0.35 if oblique else 0.0)
    row_dir, col_dir = rot_scan @ [1.0, 0, 0], rot_scan @ [0, 1.0, 0]
    # the robot in the scanner: a random rotation about the bore axis plus a small tilt
    rbf_rot = Rotation.from_rotvec([0, 0, rng.uniform(-np.pi, np.pi)]).as_matrix() @ random_pose(
        rng, 0.2
    )
    dcs_lin = pcs_from_dcs_matrix(row_dir, col_dir, [0, 0, 0], spacing)[:3, :3]
    pcs_from_rbf_lin = rbf_rot.T
    # DCS positions relative to an arbitrary origin, then shift so all fit with a margin
    rel = (np.linalg.inv(dcs_lin) @ pcs_from_rbf_lin @ (markers - markers.mean(0)).T).T
    lo = rel.min(0) - margin_mm
    hi = rel.max(0) + margin_mm
    shape = tuple(np.ceil((hi - lo) / spacing).astype(int) + 1)
    offset = -lo + rng.uniform(-0.5, 0.5, 3) * spacing  # sub-voxel positions at random
    centres_dcs = rel + offset
    if half_out is not None:
        # cut the field of view through that marker's centre, on the side where it is extreme
        axis = int(np.argmin(rel[half_out] - np.delete(rel, half_out, 0).min(0)))
        cut = centres_dcs[half_out, axis]
        centres_dcs[:, axis] -= cut
        shape = list(shape)
        shape[axis] -= int(np.floor(cut / spacing[axis]))
        shape = tuple(shape)
    p0 = rng.uniform(-50, 50, 3)
    pcs_from_dcs = frames.make_transform(dcs_lin, p0)
    pcs_true = frames.apply(pcs_from_dcs, centres_dcs)
    rbf_from_pcs = frames.invert(
        frames.make_transform(
            pcs_from_rbf_lin, pcs_true.mean(0) - pcs_from_rbf_lin @ markers.mean(0)
        )
    )
    spheres = [
        (centres_dcs[m], 5.0, intensities[m], kinds[m], rng.normal(size=3))
        for m in range(n)
        if m != drop
    ]
    boxes = []
    phantom_centre = np.asarray(shape) * spacing / 2
    if phantom:
        half = np.array([20.0, 20.0, 20.0])
        if touch is not None:
            # a block of phantom whose face touches marker ``touch`` along the row axis
            c = centres_dcs[touch].copy()
            lo_b = c + np.array([-10.0, 5.0, -10.0])
            boxes.append((lo_b, lo_b + np.array([20.0, 25.0, 20.0]), 0.9))
        else:
            c = phantom_centre
            boxes.append((c - half, c + half, 0.7))
            phantom_centre = c
    for _ in range(debris):
        spheres.append(
            (
                rng.uniform(15, np.asarray(shape) * spacing - 15),
                rng.uniform(3.5, 5.5),
                rng.uniform(0.8, 1.1),
                "solid",
                (0, 0, 1.0),
            )
        )
    volume = render(shape, spacing, spheres, pcs_from_dcs, noise=noise, rng=rng, boxes=boxes)
    pcs = frames.apply(pcs_from_dcs, centres_dcs)
    truth = {
        "markers_dcs_mm": centres_dcs,
        "markers_pcs_mm": pcs,
        "rbf_from_pcs": rbf_from_pcs,
        "phantom_centre_pcs_mm": frames.apply(pcs_from_dcs, phantom_centre),
    }
    return volume, truth
