"""Point-based registration (thesis II-C.2, eq. 11-16) and its error model (FRE, TRE).

Two estimators of the similarity ``to ≈ s R from + t``:

* ``procrustes_thesis``: eq. 11-16 as printed: scale as the ratio of the Frobenius norms of
  the centred sets (eq. 12-13), rotation ``R = UV'`` from the SVD of the cross-covariance
  (eq. 14-15), composed as ``T = T_RBF R s T_DCS`` (eq. 16). It has no reflection guard
  (a mirrored point set gives det R = −1), and its scale is the least-squares one only
  when the fit is perfect.
* ``procrustes``: the least-squares similarity (Umeyama 1991): the same rotation with the
  sign of the smallest singular direction fixed so that det R = +1, and the scale
  ``s = tr(Σ D) / ||A_from||²_F`` that minimises eq. 11. **The pipeline uses this one.**

On noise-free data both give the same transform (tested). Registration is done in PCS
(right-handed, DICOM LPS): DCS (eq. 23) is left-handed, so a proper rotation cannot map
it onto RBF; ``rbf_from_dcs = rbf_from_pcs @ pcs_from_dcs`` is derived afterwards.

The error model (Fitzpatrick, West & Maurer 1998): FLE is the error of locating one
fiducial, FRE the fit's residual, TRE the error at a target not used in the fit. For N
fiducials and isotropic FLE, ⟨FRE²⟩ ≈ (1 − p/(3N)) FLE² with p the transform's degrees of
freedom (6 rigid, 7 similarity), and ⟨TRE²(r)⟩ ≈ FLE²/N (1 + ⅓ Σ_k d_k²/f_k²) for a rigid
fit. ``expected_tre_mm`` propagates FLE through the linearised fit (rigid or similarity);
for the rigid case it equals Fitzpatrick's formula (``expected_tre_fitzpatrick_mm``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import frames
from ..errors import CalibrationError

__all__ = [
    "check_point_pairs",
    "procrustes",
    "procrustes_thesis",
    "residuals_mm",
    "fre_mm",
    "fle_from_fre_mm",
    "expected_tre_mm",
    "expected_tre_fitzpatrick_mm",
    "Registration",
    "register",
]


def check_point_pairs(points_from, points_to, min_points: int = 3):
    """Validate two (N, 3) point sets of the same N >= ``min_points``; return float arrays."""
    a = frames.check_points(points_from, "points_from")
    b = frames.check_points(points_to, "points_to")
    if a.ndim != 2 or b.ndim != 2:
        raise ValueError(f"expected (N, 3) point sets, got {a.shape} and {b.shape}")
    if a.shape != b.shape:
        raise ValueError(f"point sets differ in shape: {a.shape} and {b.shape}; pair them first")
    if len(a) < min_points:
        raise CalibrationError(
            f"a similarity fit needs at least {min_points} point pairs, got {len(a)}"
        )
    a0 = a - a.mean(axis=0)
    if np.linalg.matrix_rank(a0, tol=1e-6 * max(1.0, np.abs(a0).max())) < 2:
        raise CalibrationError("the points are collinear: the rotation about their line is free")
    return a, b


def procrustes_thesis(points_from, points_to) -> np.ndarray:
    """The thesis's Procrustes (eq. 11-16), faithfully: ``to_from_from`` (4, 4).

    Parameters
    ----------
    points_from : (N, 3) e.g. marker positions in DCS (the thesis's A_DCS), mm.
    points_to : (N, 3) the same markers' ground truth (A_RBF), mm.

    Notes
    -----
    With the centred sets as 3×N matrices, eq. 15 takes ``SVD(A_DCS A'_RBF) = U Σ V'`` and
    ``R = U V'``; that R acts on row vectors (``a' R``), so on column vectors it is
    ``(U V')' = V U'``. No reflection guard: mirrored data give det R = −1.
    """
    a, b = check_point_pairs(points_from, points_to)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    a0, b0 = (a - ca).T, (b - cb).T  # 3 x N (eq. 11's A_DCS, A_RBF, centred)
    s = np.linalg.norm(b0, "fro") / np.linalg.norm(a0, "fro")  # eq. 12-13
    u, _, vt = np.linalg.svd((s * a0) @ b0.T)  # eq. 14: SVD of A_DCS A'_RBF
    r_rows = u @ vt  # eq. 15, acting on row vectors
    rotation = r_rows.T
    # eq. 16: T = T_RBF · R s · T_DCS (translations to and from the centroids)
    t_rbf = frames.make_transform(None, cb)
    t_dcs = frames.make_transform(None, -ca)
    return t_rbf @ frames.make_transform(s * rotation) @ t_dcs


def procrustes(points_from, points_to, scale: bool = True) -> np.ndarray:
    """Least-squares similarity (or rigid) ``to_from_from`` (4, 4) with det R = +1.

    Minimises eq. 11, ``Σ ||s R a_i + t − b_i||²`` (Umeyama 1991).

    Parameters
    ----------
    points_from, points_to : (N, 3) paired points, N >= 3, not collinear, mm.
    scale : fit the scale (similarity, the thesis's choice); False gives a rigid fit.

    Raises
    ------
    CalibrationError : fewer than 3 pairs, or collinear points.

    Examples
    --------
    >>> import numpy as np
    >>> a = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3.]])
    >>> np.round(procrustes(a, 2 * a + 1), 6)[:3, 3]
    array([1., 1., 1.])
    """
    a, b = check_point_pairs(points_from, points_to)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    a0, b0 = a - ca, b - cb
    u, sig, vt = np.linalg.svd(b0.T @ a0 / len(a))  # cross-covariance, to x from
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:  # reflection guard
        d[-1] = -1.0
    rotation = u @ np.diag(d) @ vt
    s = float(np.sum(sig * d) / np.mean(np.sum(a0**2, axis=1))) if scale else 1.0
    return frames.make_transform(s * rotation, cb - s * rotation @ ca)


def residuals_mm(to_from_from, points_from, points_to) -> np.ndarray:
    """(N,) distances ``|T a_i − b_i|`` in mm: the per-fiducial registration residuals."""
    return np.linalg.norm(frames.apply(to_from_from, points_from) - np.asarray(points_to), axis=-1)


def fre_mm(to_from_from, points_from, points_to) -> float:
    """Fiducial registration error: RMS of the residuals (mm)."""
    return float(np.sqrt(np.mean(residuals_mm(to_from_from, points_from, points_to) ** 2)))


def fle_from_fre_mm(fre: float, n_points: int, dof: int = 7) -> float:
    """FLE (RMS, mm) estimated from an observed FRE: FLE² ≈ FRE² / (1 − dof/(3N)).

    ``dof`` = 7 for a similarity, 6 for a rigid fit. Returns NaN-free values only: raises
    CalibrationError when N is too small for the estimate (3N <= dof).
    """
    if 3 * n_points <= dof:
        raise CalibrationError(
            f"cannot estimate FLE from FRE with {n_points} points and {dof} degrees of freedom"
        )
    return float(fre / np.sqrt(1.0 - dof / (3.0 * n_points)))


def _skew(v):
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def _jacobian(points, centroid, scale: bool):
    """(..., 3, p) derivative of a mapped point w.r.t. (translation, rotation[, scale])."""
    q = points - centroid
    eye = np.broadcast_to(np.eye(3), q.shape[:-1] + (3, 3))
    blocks = [eye, -_skew(q)]
    if scale:
        blocks.append(q[..., :, None])
    return np.concatenate(blocks, axis=-1)


def expected_tre_mm(fiducials, targets, fle_mm: float, scale: bool = True) -> np.ndarray:
    """Expected TRE (RMS, mm) at ``targets`` for fiducials located with RMS error ``fle_mm``.

    First-order propagation of isotropic, independent FLE through the least-squares fit:
    with J the (3N × p) Jacobian of the fiducials' mapped positions w.r.t. the transform's
    parameters (translation, small rotation, and for a similarity the scale), the parameter
    covariance is σ² (JᵀJ)⁻¹ with σ² = FLE²/3 per axis, and at a target with Jacobian G,
    ⟨TRE²⟩ = σ² tr(G (JᵀJ)⁻¹ Gᵀ). For a rigid fit (``scale=False``) this is Fitzpatrick,
    West & Maurer's (1998) formula.

    Parameters
    ----------
    fiducials : (N, 3) fiducial positions in the frame the targets are in (e.g. RBF), mm.
    targets : (..., 3) target positions, same frame, mm.
    fle_mm : RMS 3D fiducial localisation error, mm.
    scale : True for the similarity fit the pipeline uses.

    Returns (...) expected RMS TRE, mm.
    """
    fid = frames.check_points(fiducials, "fiducials")
    tgt = frames.check_points(targets, "targets")
    centroid = fid.mean(axis=0)
    j = _jacobian(fid, centroid, scale).reshape(-1, 6 + int(scale))
    cov = np.linalg.inv(j.T @ j)  # in units of σ²
    g = _jacobian(tgt, centroid, scale)
    var = np.einsum("...ip,pq,...iq->...", g, cov, g)
    return np.sqrt(var * fle_mm**2 / 3.0)


def expected_tre_fitzpatrick_mm(fiducials, targets, fle_mm: float) -> np.ndarray:
    """Fitzpatrick, West & Maurer (1998): ⟨TRE²⟩ ≈ FLE²/N (1 + ⅓ Σ_k d_k²/f_k²), rigid fit.

    d_k is the target's distance from principal axis k of the fiducial configuration and f_k
    the RMS distance of the fiducials from that axis. Returns (...) RMS TRE, mm.
    """
    fid = frames.check_points(fiducials, "fiducials")
    tgt = frames.check_points(targets, "targets")
    q = fid - fid.mean(axis=0)
    _, _, vt = np.linalg.svd(q, full_matrices=False)
    qf = q @ vt.T  # fiducials in principal axes
    qt = (tgt - fid.mean(axis=0)) @ vt.T
    ratio = 0.0
    for k in range(3):
        others = [m for m in range(3) if m != k]
        f2 = np.mean(np.sum(qf[:, others] ** 2, axis=1))
        d2 = np.sum(qt[..., others] ** 2, axis=-1)
        ratio = ratio + d2 / f2
    return np.sqrt(fle_mm**2 / len(fid) * (1.0 + ratio / 3.0))


@dataclasses.dataclass(frozen=True, eq=False)
class Registration:
    """A fitted ``rbf_from_pcs`` with its residuals and error model.

    Attributes
    ----------
    rbf_from_pcs : (4, 4) similarity PCS (LPS) mm -> RBF mm.
    rbf_from_dcs : (4, 4) ``rbf_from_pcs @ pcs_from_dcs`` (contains a reflection: DCS is
        left-handed).
    names : marker names used in the fit.
    points_pcs_mm : (N, 3) their detected positions, PCS.
    points_rbf_mm : (N, 3) their ground truth, RBF.
    residuals_mm : (N,) |rbf_from_pcs · p − truth| per marker.
    fre_mm : RMS of the residuals.
    scale : the fitted scale (1 for a perfectly calibrated scanner).
    fle_mm : FLE estimated from the FRE (``fle_from_fre_mm``); NaN-free, may be 0.
    """

    rbf_from_pcs: np.ndarray
    rbf_from_dcs: np.ndarray
    names: tuple[str, ...]
    points_pcs_mm: np.ndarray
    points_rbf_mm: np.ndarray
    residuals_mm: np.ndarray
    fre_mm: float
    scale: float
    fle_mm: float

    @property
    def fitted_rbf_mm(self) -> np.ndarray:
        """(N, 3) the detected markers mapped to RBF."""
        return frames.apply(self.rbf_from_pcs, self.points_pcs_mm)

    def expected_tre_mm(self, targets_rbf_mm, fle_mm: float | None = None) -> np.ndarray:
        """Expected RMS TRE (mm) at RBF targets (..., 3) of this similarity fit: FLE propagated
        to first order through the fit's 7 parameters (``expected_tre_mm`` with
        ``scale=True``; not Fitzpatrick's rigid formula, for which see
        ``expected_tre_rigid_mm``). FLE defaults to the fit's estimate."""
        fle = self.fle_mm if fle_mm is None else fle_mm
        return expected_tre_mm(self.points_rbf_mm, targets_rbf_mm, fle, scale=True)

    def expected_tre_rigid_mm(self, targets_rbf_mm, fle_mm: float | None = None) -> np.ndarray:
        """Fitzpatrick, West & Maurer's (1998) rigid-fit formula at RBF targets (..., 3), mm:
        ⟨TRE²⟩ ≈ FLE²/N (1 + ⅓ Σ_k d_k²/f_k²), with the same FLE as ``expected_tre_mm``.

        The fit is a similarity, so this is a reference beside ``expected_tre_mm`` (which
        propagates FLE through the similarity, its scale included, and is never smaller):
        it is what the same markers and FLE would give a rigid fit.
        """
        fle = self.fle_mm if fle_mm is None else fle_mm
        return expected_tre_fitzpatrick_mm(self.points_rbf_mm, targets_rbf_mm, fle)

    def target_errors_mm(self, targets_pcs_mm, targets_rbf_true_mm) -> np.ndarray:
        """True TRE (mm) at targets whose PCS and RBF positions are both known (simulation)."""
        return np.linalg.norm(
            frames.apply(self.rbf_from_pcs, targets_pcs_mm) - np.asarray(targets_rbf_true_mm),
            axis=-1,
        )


def register(points_pcs_mm, points_rbf_mm, names, pcs_from_dcs) -> Registration:
    """Similarity registration PCS -> RBF (``procrustes``) with residuals, FRE and FLE.

    Parameters
    ----------
    points_pcs_mm : (N, 3) detected marker centres, PCS mm, N >= 4 (a similarity has 7
        degrees of freedom; with 3 points nothing is left to check it).
    points_rbf_mm : (N, 3) their ground truth, RBF mm.
    names : N marker names.
    pcs_from_dcs : (4, 4) the scan's geometry (eq. 23).

    Raises
    ------
    CalibrationError : fewer than 4 pairs or a degenerate layout.
    """
    a, b = check_point_pairs(points_pcs_mm, points_rbf_mm, min_points=4)
    rbf_from_pcs = procrustes(a, b, scale=True)
    res = residuals_mm(rbf_from_pcs, a, b)
    fre = float(np.sqrt(np.mean(res**2)))
    return Registration(
        rbf_from_pcs=rbf_from_pcs,
        rbf_from_dcs=rbf_from_pcs @ frames.check_transform(pcs_from_dcs, "pcs_from_dcs"),
        names=tuple(names),
        points_pcs_mm=a,
        points_rbf_mm=b,
        residuals_mm=res,
        fre_mm=fre,
        scale=float(np.cbrt(np.linalg.det(rbf_from_pcs[:3, :3]))),
        fle_mm=fle_from_fre_mm(fre, len(a), dof=7),
    )
