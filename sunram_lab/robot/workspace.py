"""Workspace quality maps of the Sunram 7 (thesis II-B.3, III-1, Fig. 9-10).

Two maps over the same voxel grid:

* Monte Carlo (Rastegar & Fardanesh 1990): sample joint configurations uniformly within the
  limits, bin the tips into voxels, and score each voxel by the standard deviation of the
  angles between its needle directions and their mean direction (eq. 10).
* Inverse kinematics: for every voxel of the Monte Carlo workspace, try ``n`` directions
  spread evenly in a cone about +y and score the share that ``inverse_batch`` reaches.

Both return a ``VoxelGrid``, the object entry-point selection (Algorithm 1) later uses as a
mask. Choices the thesis leaves open are settings (``WorkspaceSettings``), each reading kept.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..directions import fibonacci_directions
from .kinematics import forward, inverse_batch
from .model import SUNRAM7, RobotModel

__all__ = [
    "WorkspaceSettings",
    "VoxelGrid",
    "sample_configurations",
    "monte_carlo_map",
    "ik_quality_map",
    "cone_directions",
]


@dataclasses.dataclass(frozen=True)
class WorkspaceSettings:
    """Settings of both maps (defaults: the readings that reproduce the thesis).

    Attributes
    ----------
    n_samples : Monte Carlo joint samples (II-B.3: 100,000).
    voxel_mm : isotropic voxel edge (II-B.3: 10 mm).
    grid_origin : "rbf" — voxel edges at integer multiples of ``voxel_mm`` from the RBF origin;
        "samples" — edges start at the smallest sampled tip coordinate.
    n_directions : IK map directions (II-B.3: 100).
    cone_half_angle_rad : half-angle of the IK direction cone about +y. The thesis's "cone of
        90°" reads as a 90° apex (45° half-angle, default) or a 90° half-angle (a hemisphere).
    ik_normalisation : "max" — reachable count over the largest count of any voxel (III-1:
        "relatively large amount ... compared to others", default); "n_directions" — the share
        of the ``n_directions`` vectors.
    opaque_threshold : quality above which a voxel is drawn opaque (III-1: 0.4).
    """

    n_samples: int = 100_000
    voxel_mm: float = 10.0
    grid_origin: str = "rbf"
    n_directions: int = 100
    cone_half_angle_rad: float = np.pi / 4
    ik_normalisation: str = "max"
    opaque_threshold: float = 0.4

    def __post_init__(self):
        if self.grid_origin not in ("rbf", "samples"):
            raise ValueError(f"grid_origin: expected 'rbf' or 'samples', got {self.grid_origin!r}")
        if self.ik_normalisation not in ("max", "n_directions"):
            raise ValueError(
                f"ik_normalisation: expected 'max' or 'n_directions', got {self.ik_normalisation!r}"
            )
        if self.voxel_mm <= 0 or self.n_samples <= 0 or self.n_directions <= 0:
            raise ValueError("voxel_mm, n_samples and n_directions must be positive")
        if not 0 < self.cone_half_angle_rad <= np.pi:
            raise ValueError("cone_half_angle_rad must lie in (0, π]")


@dataclasses.dataclass(frozen=True, eq=False)
class VoxelGrid:
    """A scalar quality per occupied voxel of a regular grid in RBF.

    Attributes
    ----------
    origin_mm : (3,) RBF position of the corner of voxel (0, 0, 0), mm.
    voxel_mm : edge length, mm.
    indices : (M, 3) int voxel indices of the occupied voxels.
    quality : (M,) quality in [0, 1] per occupied voxel; finite (checked on construction).
    counts : (M,) samples (Monte Carlo) or reachable directions (IK) per voxel.
    name : what the quality measures.
    """

    origin_mm: np.ndarray
    voxel_mm: float
    indices: np.ndarray
    quality: np.ndarray
    counts: np.ndarray
    name: str = ""

    def __post_init__(self):
        q = np.asarray(self.quality, dtype=float)
        if q.shape != (len(self.indices),) or not np.all(np.isfinite(q)):
            raise ValueError(
                f"quality: expected {len(self.indices)} finite values (one per voxel), got "
                f"shape {q.shape} with {int(np.sum(~np.isfinite(q)))} NaN/inf; a quality "
                "that divides by a zero spread must define the value instead"
            )

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def centres_mm(self) -> np.ndarray:
        """(M, 3) RBF centres of the occupied voxels, mm."""
        return self.origin_mm + (self.indices + 0.5) * self.voxel_mm

    @property
    def volume_l(self) -> float:
        """Occupied volume in litres (voxel count × voxel volume)."""
        return len(self) * self.voxel_mm**3 / 1e6

    def index_of(self, points_mm) -> np.ndarray:
        """Integer voxel indices (..., 3) of RBF points (..., 3)."""
        return np.floor((np.asarray(points_mm, float) - self.origin_mm) / self.voxel_mm).astype(
            np.int64
        )

    def voxel_number(self, points_mm) -> np.ndarray:
        """Row of ``indices`` holding each RBF point (...), −1 where no occupied voxel does.

        Vectorised: voxel indices are numbered in their bounding box (``np.ravel_multi_index``)
        and found in the sorted numbers of the occupied voxels (``np.searchsorted``).
        """
        pts = np.asarray(points_mm, float)
        ix = self.index_of(pts).reshape(-1, 3)
        out = np.full(len(ix), -1, dtype=np.int64)
        if len(self) == 0:
            return out.reshape(pts.shape[:-1])
        lo = self.indices.min(axis=0)
        dims = self.indices.max(axis=0) - lo + 1
        rel = ix - lo
        inside = np.all((rel >= 0) & (rel < dims), axis=1)
        keys = np.ravel_multi_index(tuple((self.indices - lo).T), dims)
        order = np.argsort(keys)
        query = np.ravel_multi_index(tuple(rel[inside].T), dims)
        at = np.searchsorted(keys[order], query)
        at = np.minimum(at, len(keys) - 1)
        hit = keys[order][at] == query
        found = np.full(len(query), -1, dtype=np.int64)
        found[hit] = order[at[hit]]
        out[inside] = found
        return out.reshape(pts.shape[:-1])

    def quality_at(self, points_mm) -> np.ndarray:
        """Quality (...) of the voxel holding each RBF point; 0 outside the workspace."""
        n = self.voxel_number(points_mm)
        return np.where(n >= 0, self.quality[np.maximum(n, 0)] if len(self) else 0.0, 0.0)

    def mask(self, threshold: float) -> VoxelGrid:
        """The voxels whose quality is at least ``threshold`` (Algorithm 1's workspace mask)."""
        keep = self.quality >= threshold
        return dataclasses.replace(
            self,
            indices=self.indices[keep],
            quality=self.quality[keep],
            counts=self.counts[keep],
            name=f"{self.name} >= {threshold:g}",
        )

    def contains(self, points_mm) -> np.ndarray:
        """Boolean (...): the point lies in an occupied voxel of this grid."""
        return self.voxel_number(points_mm) >= 0

    def save(self, path: str | Path) -> Path:
        """Write the grid to ``path`` (.npz)."""
        path = Path(path)
        np.savez_compressed(
            path,
            origin_mm=self.origin_mm,
            voxel_mm=self.voxel_mm,
            indices=self.indices,
            quality=self.quality,
            counts=self.counts,
            name=self.name,
        )
        return path

    @classmethod
    def load(cls, path: str | Path) -> VoxelGrid:
        """Read a grid written by ``save``."""
        with np.load(Path(path)) as data:
            return cls(
                origin_mm=data["origin_mm"],
                voxel_mm=float(data["voxel_mm"]),
                indices=data["indices"],
                quality=data["quality"],
                counts=data["counts"],
                name=str(data["name"]),
            )

    def to_frame(self):
        """A pandas DataFrame: centre x, y, z (mm), quality, count per voxel."""
        import pandas as pd

        c = self.centres_mm
        return pd.DataFrame(
            {
                "x_mm": c[:, 0],
                "y_mm": c[:, 1],
                "z_mm": c[:, 2],
                "quality": self.quality,
                "count": self.counts,
            }
        )


def sample_configurations(n: int, rng: np.random.Generator, model: RobotModel = SUNRAM7):
    """``n`` joint configurations (n, 5) drawn uniformly within the joint limits."""
    return rng.uniform(model.lower, model.upper, size=(n, 5))


def _grid_origin(tips: np.ndarray, settings: WorkspaceSettings) -> np.ndarray:
    if settings.grid_origin == "rbf":
        return np.zeros(3)
    return tips.min(axis=0)


def monte_carlo_map(
    rng: np.random.Generator,
    settings: WorkspaceSettings = WorkspaceSettings(),
    model: RobotModel = SUNRAM7,
):
    """The Monte Carlo quality map (II-B.3, eq. 10, Fig. 9).

    Returns
    -------
    grid : VoxelGrid
        quality = standard deviation (population, ``ddof=0``) of the angles θ_i between
        each direction in a voxel and the voxel's mean direction (eq. 10), normalised by its
        largest value over the voxels (III-1). A voxel with one sample has no spread and
        scores 0; if no voxel has any spread, every voxel scores 0 (never 0/0 = NaN).
    tips : ndarray (n, 3)
        The sampled tip positions, RBF mm (for the centre-region share).
    """
    q = sample_configurations(settings.n_samples, rng, model)
    tips, dirs = forward(q, model, check=False)
    origin = _grid_origin(tips, settings)
    idx = np.floor((tips - origin) / settings.voxel_mm).astype(np.int64)
    voxels, inverse, counts = np.unique(idx, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    mean = np.zeros((len(voxels), 3))
    np.add.at(mean, inverse, dirs)
    mean /= np.linalg.norm(mean, axis=1, keepdims=True)
    # eq. 10: cos θ_i = v_i · v_m / (|v_i| |v_m|)
    theta = np.arccos(np.clip(np.sum(dirs * mean[inverse], axis=1), -1.0, 1.0))
    # std of θ per voxel in two passes (mean, then squared deviations): the one-pass
    # E[θ²] − E[θ]² cancels to ~1e-9 rad of noise where the spread is near 0
    mean_theta = np.bincount(inverse, theta, len(voxels)) / counts
    dev = theta - mean_theta[inverse]
    std = np.sqrt(np.bincount(inverse, dev * dev, len(voxels)) / counts)
    # III-1 normalises by the largest spread. A voxel holding one sample has std 0 (its one
    # direction is its mean); when no voxel spreads at all (e.g. every voxel holds one
    # sample) there is nothing to normalise by, and every voxel scores 0 instead of 0/0.
    top = std.max()
    quality = std / top if top > 0 else np.zeros_like(std)
    grid = VoxelGrid(
        origin_mm=origin,
        voxel_mm=settings.voxel_mm,
        indices=voxels,
        quality=quality,
        counts=counts,
        name="Monte Carlo: normalised std of angle",
    )
    return grid, tips


def cone_directions(n: int, half_angle_rad: float) -> np.ndarray:
    """``n`` unit vectors (n, 3) spread evenly in a cone about +y (``fibonacci_directions``)."""
    return fibonacci_directions(n, half_angle_rad)


def ik_quality_map(
    workspace: VoxelGrid,
    settings: WorkspaceSettings = WorkspaceSettings(),
    model: RobotModel = SUNRAM7,
) -> VoxelGrid:
    """The IK quality map (II-B.3, Fig. 10): share of cone directions reachable per voxel.

    For each voxel centre of ``workspace`` (the Monte Carlo workspace), ``inverse_batch`` is
    solved for ``settings.n_directions`` directions in the cone; quality = the reachable count
    normalised by ``settings.ik_normalisation`` (the largest count, or ``n_directions``).
    """
    dirs = cone_directions(settings.n_directions, settings.cone_half_angle_rad)
    centres = workspace.centres_mm
    result = inverse_batch(centres[:, None, :], dirs[None, :, :], model)
    counts = result.reachable.sum(axis=1)
    scale = settings.n_directions if settings.ik_normalisation == "n_directions" else counts.max()
    return VoxelGrid(
        origin_mm=workspace.origin_mm,
        voxel_mm=workspace.voxel_mm,
        indices=workspace.indices,
        quality=counts / max(scale, 1),
        counts=counts,
        name="IK: share of cone directions reachable",
    )
