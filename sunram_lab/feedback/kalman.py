"""The needle-state Kalman filter of thesis II-F (eq. 24-31), on filterpy, with gating.

The state is ``x = (p, o)``: the needle tip ``p`` in RBF (mm) and the needle direction ``o``
(RBF, dimensionless, unit when it comes from eq. 24 or a plan). The measurement matrix is
``H = I``: a measurement ``z`` is a tip and a direction, built from a segmented tip and base by
``measurement_from_segment`` (eq. 24).

Two modes predict the state (eq. 27-29):

``"reorientation"``
    The needle was retracted, the joints re-calibrated to the estimate and moved back to the plan:
    ``x⁻ = x_planned`` (eq. 27 with ``F = 0``, ``B = I``, ``u = x_planned``) and ``P⁻ = C_w``.
``"insertion"``
    The needle advanced ``advance_mm`` along J5, i.e. along ``o``: ``x⁻ = F x`` with
    ``F = [[I, advance_mm·I], [0, I]]`` (eq. 28, the thesis's 10 mm as default) and
    ``P⁻ = F P Fᵀ + C_w`` (eq. 29).

Then ``v = z − H x⁻`` (eq. 30), ``K = P⁻ Hᵀ (H P⁻ Hᵀ + C_v)⁻¹`` (eq. 31), ``x = x⁻ + K v``
(eq. 25) and ``P = (I − K H) P⁻`` (eq. 26). filterpy computes eq. 26 in Joseph form,
``(I − KH) P⁻ (I − KH)ᵀ + K C_v Kᵀ``, which equals eq. 26 for this (optimal) gain and stays
symmetric; the tests check the two against each other to 1e-12.

The step never renormalises ``o`` (the thesis does not); ``normalised_direction`` does, where a
caller needs a unit direction (a joint target, an angle).

Gating (``GatingSettings``, off by default so the defaults are the thesis's filter) is the
outlier handling IV-F asks for:

* **base jump**: III-6 found that the segmented needle base jumped at iteration 3 although the
  insertion was straight, which "hugely influences the measured orientation". When the base of a
  measurement lies more than ``base_jump_threshold_mm`` from the reference base (the tracker uses
  the mean of the bases accepted so far), the direction part of ``z`` is dropped and only the tip
  updates the state (``H = [I 0]``).
* **Mahalanobis distance**: ``d² = vᵀ S⁻¹ v`` with ``S = H P⁻ Hᵀ + C_v`` follows a chi-square
  distribution with ``dim z`` degrees of freedom when the filter's noise model holds; a
  measurement with ``d²`` above the ``mahalanobis_probability`` quantile (0.999: 22.46 for six
  components, 16.27 for three) is rejected (the state stays at the prediction) or down-weighted
  (``C_v`` scaled by ``d²/threshold``, so the inflated distance sits at the threshold).

Every step returns its ``GateDecision``; nothing is dropped silently.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal

import numpy as np
from filterpy.common import Saver
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update
from scipy.stats import chi2

from ..errors import FeedbackError

__all__ = [
    "MODES",
    "STATE_DIM",
    "KalmanSettings",
    "GatingSettings",
    "GateDecision",
    "KalmanUpdate",
    "kalman_step",
    "insertion_transition",
    "measurement_from_segment",
    "normalised_direction",
    "check_state",
    "NeedleTracker",
]

STATE_DIM = 6
MODES = ("reorientation", "insertion")
_OUTLIER_ACTIONS = ("reject", "down-weight")
_I6 = np.eye(STATE_DIM)
_H_POSITION = np.eye(3, STATE_DIM)


def _check_variance(name: str, value, *, allow_zero: bool) -> None:
    ok = isinstance(value, int | float) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise FeedbackError(
            f"{name}: expected a finite variance {bound}, got {value!r}; pass a number such as "
            "the thesis's defaults (process 10 mm² / 0.0025, measurement 1 mm² / 0.05)"
        )


@dataclasses.dataclass(frozen=True)
class GatingSettings:
    """Outlier handling of the filter (IV-F's proposal; not in the thesis's filter).

    Attributes
    ----------
    enabled : apply the two checks below; False (default) gives the thesis's filter exactly.
    mahalanobis_probability : chi-square quantile of the squared Mahalanobis distance above which
        a measurement is an outlier (0.999: d² > 22.46 for the six components); None turns the
        distance test off and keeps the base-jump check (the test presumes that ``C_v``
        describes the measurement, which a direction in mm, eq. 24 read literally, breaks).
    outlier_action : ``"reject"`` (keep the prediction) or ``"down-weight"`` (scale ``C_v`` by
        ``d² / threshold``).
    base_jump_threshold_mm : a base farther than this from the reference base drops the
        measured direction (tip-only update). ``math.inf`` disables the check. 3 mm: a base
        segmented with the tip's error (1.28 mm mean orthogonal distance, III-5, i.e. about
        1.0 mm per axis across the needle) stays within it of the mean of the earlier bases
        about 95 % of the time; a mis-detected entry point several millimetres off does not.
    """

    enabled: bool = False
    mahalanobis_probability: float | None = 0.999
    outlier_action: Literal["reject", "down-weight"] = "reject"
    base_jump_threshold_mm: float = 3.0

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise FeedbackError(f"GatingSettings.enabled: expected a bool, got {self.enabled!r}")
        p = self.mahalanobis_probability
        if p is not None and not (isinstance(p, int | float) and 0.0 < p < 1.0):
            raise FeedbackError(
                f"GatingSettings.mahalanobis_probability: expected a probability in (0, 1), "
                f"got {p!r}; 0.999 rejects one in a thousand good measurements, None turns "
                "the test off"
            )
        if self.outlier_action not in _OUTLIER_ACTIONS:
            raise FeedbackError(
                f"GatingSettings.outlier_action: expected one of {_OUTLIER_ACTIONS}, "
                f"got {self.outlier_action!r}"
            )
        b = self.base_jump_threshold_mm
        if not (isinstance(b, int | float) and b > 0 and not math.isnan(b)):
            raise FeedbackError(
                f"GatingSettings.base_jump_threshold_mm: expected a length > 0 (math.inf to "
                f"disable), got {b!r}"
            )

    def threshold_sq(self, dof: int) -> float:
        """The chi-square quantile for ``dof`` measured components (inf when turned off)."""
        if not self.enabled or self.mahalanobis_probability is None:
            return math.inf
        return _chi2_quantile(float(self.mahalanobis_probability), int(dof))


@dataclasses.dataclass(frozen=True)
class KalmanSettings:
    """Noise of the needle filter; the defaults are III-6's.

    Attributes
    ----------
    process_position_variance_mm2 : diagonal of ``C_w`` for the tip, mm² (III-6: 10 mm²).
    process_direction_variance : diagonal of ``C_w`` for the direction (III-6: 0.0025).
    measurement_position_variance_mm2 : diagonal of ``C_v`` for the tip, mm² (III-6: 1 mm²).
    measurement_direction_variance : diagonal of ``C_v`` for the direction (III-6: 0.05).
    gating : the outlier handling, off by default.

    III-6 says the filter "was initialized with variances 10 mm² and 0.0025"; in eq. 29 these are
    the process noise ``C_w`` (in re-orientation ``P⁻ = C_w`` is all there is of the prior).
    """

    process_position_variance_mm2: float = 10.0
    process_direction_variance: float = 0.0025
    measurement_position_variance_mm2: float = 1.0
    measurement_direction_variance: float = 0.05
    gating: GatingSettings = GatingSettings()

    def __post_init__(self):
        _check_variance(
            "process_position_variance_mm2", self.process_position_variance_mm2, allow_zero=False
        )
        _check_variance(
            "process_direction_variance", self.process_direction_variance, allow_zero=False
        )
        _check_variance(
            "measurement_position_variance_mm2",
            self.measurement_position_variance_mm2,
            allow_zero=True,
        )
        _check_variance(
            "measurement_direction_variance", self.measurement_direction_variance, allow_zero=True
        )
        if not isinstance(self.gating, GatingSettings):
            raise FeedbackError(
                f"KalmanSettings.gating: expected a GatingSettings, got {type(self.gating)}"
            )

    @property
    def process_covariance(self) -> np.ndarray:
        """``C_w`` (6, 6), read-only: diag(σ²_p, σ²_p, σ²_p, σ²_o, σ²_o, σ²_o)."""
        return _diagonal(
            (self.process_position_variance_mm2,) * 3 + (self.process_direction_variance,) * 3
        )

    @property
    def measurement_covariance(self) -> np.ndarray:
        """``C_v`` (6, 6), read-only: diag(σ²_p, σ²_p, σ²_p, σ²_o, σ²_o, σ²_o)."""
        return _diagonal(
            (self.measurement_position_variance_mm2,) * 3
            + (self.measurement_direction_variance,) * 3
        )


@functools.lru_cache(maxsize=256)
def _diagonal(values: tuple[float, ...]) -> np.ndarray:
    """A read-only diagonal matrix, built once per set of variances (the settings are frozen)."""
    matrix = np.diag(np.asarray(values, dtype=float))
    matrix.flags.writeable = False
    return matrix


@functools.lru_cache(maxsize=64)
def _chi2_quantile(probability: float, dof: int) -> float:
    return float(chi2.ppf(probability, dof))


@dataclasses.dataclass(frozen=True)
class GateDecision:
    """What the gate did with one measurement.

    Attributes
    ----------
    action : ``"accepted"``, ``"down-weighted"`` or ``"rejected"``.
    components : ``"full"`` (tip and direction used) or ``"position"`` (direction dropped after
        a base jump).
    mahalanobis_sq : squared Mahalanobis distance of the components used, before any
        down-weighting.
    threshold_sq : the chi-square quantile it was compared with (inf when gating is off).
    dof : number of measurement components used (6 or 3).
    base_jump_mm : the base's distance from the reference base as passed in (nan when unknown).
    measurement_scale : factor applied to ``C_v`` (1 accepted, d²/threshold down-weighted,
        inf rejected).
    reason : one sentence for a log.
    """

    action: Literal["accepted", "down-weighted", "rejected"]
    components: Literal["full", "position"]
    mahalanobis_sq: float
    threshold_sq: float
    dof: int
    base_jump_mm: float
    measurement_scale: float
    reason: str

    @property
    def used(self) -> bool:
        """True when the measurement changed the state (accepted or down-weighted)."""
        return self.action != "rejected"


@dataclasses.dataclass(frozen=True, eq=False)
class KalmanUpdate:
    """One filter step.

    Attributes
    ----------
    x : (6,) posterior state (eq. 25): tip RBF mm, direction.
    P : (6, 6) posterior covariance (eq. 26).
    x_prior : (6,) prediction ``x⁻`` (eq. 27).
    P_prior : (6, 6) predicted covariance ``P⁻`` (eq. 29, ``C_w`` in re-orientation).
    innovation : (6,) ``v = z − x⁻`` (eq. 30), all six components even when some were not used.
    gain : (6, 6) the gain applied to ``v`` (eq. 31); columns of unused components are zero, and
        the whole matrix is zero for a rejected measurement.
    decision : the gate's ``GateDecision``.
    mode : the prediction mode.
    """

    x: np.ndarray
    P: np.ndarray
    x_prior: np.ndarray
    P_prior: np.ndarray
    innovation: np.ndarray
    gain: np.ndarray
    decision: GateDecision
    mode: str


def _check_vector(value, name: str, size: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise FeedbackError(f"{name}: expected {size} numbers, got {value!r} ({exc})") from None
    if arr.shape != (size,):
        raise FeedbackError(
            f"{name}: expected shape ({size},), got {arr.shape}; pass "
            + ("(p_x, p_y, p_z, o_x, o_y, o_z)" if size == 6 else "(x, y, z) in RBF mm")
        )
    if not np.isfinite(arr).all():
        raise FeedbackError(f"{name}: expected finite values, got {arr.tolist()}")
    return arr


def check_state(x, P=None) -> tuple[np.ndarray, np.ndarray | None]:
    """Validate a state (6,) and optionally its covariance (6, 6); return float64 copies.

    Raises
    ------
    FeedbackError
        on a wrong shape, a non-finite value, or a covariance that is not symmetric with a
        non-negative diagonal.
    """
    x = _check_vector(x, "x", STATE_DIM)
    if P is None:
        return x, None
    try:
        P = np.asarray(P, dtype=float)
    except (TypeError, ValueError) as exc:
        raise FeedbackError(f"P: expected a (6, 6) covariance, got {P!r} ({exc})") from None
    if P.shape != (STATE_DIM, STATE_DIM):
        raise FeedbackError(f"P: expected shape (6, 6), got {P.shape}")
    if not np.isfinite(P).all():
        raise FeedbackError("P: expected finite values, got NaN or inf")
    scale = max(1.0, float(np.abs(P).max()))
    if float(np.abs(P - P.T).max()) > 1e-9 * scale or (P.diagonal() < 0).any():
        raise FeedbackError(
            "P: expected a symmetric covariance with a non-negative diagonal; symmetrise it "
            "with (P + P.T) / 2 or start from KalmanSettings().process_covariance"
        )
    return x, P.copy()


def insertion_transition(advance_mm: float = 10.0) -> np.ndarray:
    """``F`` of eq. 28 (6, 6): the tip advances ``advance_mm`` along the direction."""
    return _transition(float(advance_mm)).copy()


@functools.lru_cache(maxsize=64)
def _transition(advance_mm: float) -> np.ndarray:
    F = np.eye(STATE_DIM)
    F[:3, 3:] = advance_mm * np.eye(3)  # eq. 28 (10 mm in the thesis)
    F.flags.writeable = False
    return F


def normalised_direction(x) -> np.ndarray:
    """The state with its direction scaled to unit length: (6,) ``(p, o/|o|)``.

    The filter leaves ``o`` as the weighted average of eq. 25 makes it (a little shorter than
    unit when prediction and measurement disagree); use this before turning the state into a
    joint target or an angle.

    Raises
    ------
    FeedbackError
        when ``x`` is not a finite (6,) vector or its direction has zero length.
    """
    x = _check_vector(x, "x", STATE_DIM)
    norm = float(np.linalg.norm(x[3:]))
    if norm < 1e-12:
        raise FeedbackError(
            f"x: the direction (x[3:] = {x[3:].tolist()}) has zero length and cannot be "
            "normalised; the measurement and prediction point in opposite directions"
        )
    out = x.copy()
    out[3:] /= norm
    return out


def measurement_from_segment(tip_rbf_mm, base_rbf_mm, *, normalise: bool = True) -> np.ndarray:
    """Measurement ``z`` (6,) from a segmented needle tip and base in RBF (eq. 24).

    Parameters
    ----------
    tip_rbf_mm : (3,) segmented needle tip, RBF mm.
    base_rbf_mm : (3,) segmented needle base (the point of entry into tissue), RBF mm.
    normalise : divide ``o = p_tip − p_base`` by its length (default). Eq. 24 prints the
        difference itself; ``normalise=False`` keeps that literal reading (``o`` in mm), which the
        Table VI replay study compares.

    Returns
    -------
    z : (6,) ``(p_tip, o)``.

    Raises
    ------
    FeedbackError
        on a wrong shape, a non-finite value, or tip and base closer than 1e-9 mm.

    Examples
    --------
    >>> measurement_from_segment([0.0, 20.0, 0.0], [0.0, 10.0, 0.0]).tolist()
    [0.0, 20.0, 0.0, 0.0, 1.0, 0.0]
    """
    tip = _check_vector(tip_rbf_mm, "tip_rbf_mm", 3)
    base = _check_vector(base_rbf_mm, "base_rbf_mm", 3)
    o = tip - base  # eq. 24
    length = float(np.linalg.norm(o))
    if length < 1e-9:
        raise FeedbackError(
            f"tip_rbf_mm and base_rbf_mm coincide ({tip.tolist()}): a direction needs a tip "
            "and a base apart; check the segmentation"
        )
    if normalise:
        o = o / length
    return np.concatenate([tip, o])


def _check_mode(mode) -> None:
    if mode not in MODES:
        raise FeedbackError(
            f"mode: expected one of {MODES}, got {mode!r}; 'reorientation' after a retraction and "
            "re-calibration, 'insertion' after a J5 advance"
        )


def kalman_step(
    x,
    P,
    z,
    *,
    mode: str,
    x_planned=None,
    advance_mm: float = 10.0,
    settings: KalmanSettings = KalmanSettings(),  # noqa: B008 (frozen, immutable)
    base_jump_mm: float | None = None,
    check: bool = True,
) -> KalmanUpdate:
    """One predict-and-update step of the needle filter (eq. 25-31).

    Parameters
    ----------
    x : (6,) previous estimate ``(p, o)``, RBF mm; ignored (may be None) in re-orientation.
    P : (6, 6) its covariance; ignored (may be None) in re-orientation.
    z : (6,) measurement ``(p_tip, o)`` from ``measurement_from_segment`` (H = I).
    mode : ``"reorientation"`` (x⁻ = x_planned, P⁻ = C_w) or ``"insertion"`` (eq. 28-29).
    x_planned : (6,) planned state, required in re-orientation (the control input u of eq. 27).
    advance_mm : J5 advance since the previous estimate (insertion; eq. 28's 10 mm).
    settings : noise (``C_w``, ``C_v``) and gating.
    base_jump_mm : distance of this measurement's base from the reference base (the gate's
        base-jump check; None when unknown, e.g. the first measurement).
    check : validate the inputs (False skips it in hot loops that already did).

    Returns
    -------
    KalmanUpdate
        posterior, prior, innovation, gain and the gate's decision.

    Raises
    ------
    FeedbackError
        on an unknown mode, a missing ``x_planned``/``x``/``P`` for the mode, or arrays of the
        wrong shape or with non-finite values.

    Examples
    --------
    >>> z = measurement_from_segment([0.0, 21.0, 0.0], [0.0, 11.0, 0.0])
    >>> step = kalman_step(None, None, z, mode="reorientation", x_planned=[0, 20, 0, 0, 1, 0])
    >>> round(float(step.x[1]), 4), step.decision.action   # 20 + 10/11 · 1
    (20.9091, 'accepted')
    """
    if check:
        _check_mode(mode)
        z = _check_vector(z, "z", STATE_DIM)
        if mode == "reorientation":
            if x_planned is None:
                raise FeedbackError(
                    "x_planned: required in 'reorientation' mode (eq. 27: x⁻ = x_planned); pass "
                    "the planned (p, o) of this stage"
                )
            x_planned = _check_vector(x_planned, "x_planned", STATE_DIM)
        else:
            if x is None or P is None:
                raise FeedbackError(
                    "x, P: 'insertion' mode predicts from the previous estimate (eq. 28-29) and "
                    "needs both; start with a 'reorientation' step"
                )
            x, P = check_state(x, P)
            if not (isinstance(advance_mm, int | float) and math.isfinite(advance_mm)):
                raise FeedbackError(f"advance_mm: expected a finite length, got {advance_mm!r}")
        if base_jump_mm is not None and not (
            isinstance(base_jump_mm, int | float) and base_jump_mm >= 0
        ):
            raise FeedbackError(
                f"base_jump_mm: expected a distance >= 0 or None, got {base_jump_mm!r}"
            )
    C_w = settings.process_covariance
    C_v = settings.measurement_covariance
    gating = settings.gating

    # Prediction, eq. 27-29 (filterpy.predict: x⁻ = F x + B u, P⁻ = F P Fᵀ + Q).
    if mode == "reorientation":
        # F = 0, B = I, u = x_planned: x⁻ = x_planned, P⁻ = C_w
        x_prior, P_prior = kf_predict(
            np.zeros(STATE_DIM), _I6, F=np.zeros((6, 6)), Q=C_w, u=x_planned, B=_I6
        )
    else:
        x_prior, P_prior = kf_predict(x, P, F=_transition(float(advance_mm)), Q=C_w)

    v = z - x_prior  # eq. 30, H = I
    jump = math.nan if base_jump_mm is None else float(base_jump_mm)
    position_only = gating.enabled and not math.isnan(jump) and jump > gating.base_jump_threshold_mm
    if position_only:
        H, z_used, v_used, R = _H_POSITION, z[:3], v[:3], C_v[:3, :3]
    else:
        H, z_used, v_used, R = _I6, z, v, C_v
    S_inv = np.linalg.inv(H @ P_prior @ H.T + R)  # (H P⁻ Hᵀ + C_v)⁻¹ of eq. 31
    d2 = float(v_used @ S_inv @ v_used)
    dof = H.shape[0]
    threshold = gating.threshold_sq(dof)
    components = "position" if position_only else "full"
    why_jump = (
        f"base jumped {jump:.2f} mm (> {gating.base_jump_threshold_mm} mm): direction dropped; "
        if position_only
        else ""
    )

    if d2 <= threshold:
        action, scale = "accepted", 1.0
        reason = f"{why_jump}d² = {d2:.3g} within the gate"
    elif gating.outlier_action == "reject":
        action, scale = "rejected", math.inf
        reason = f"{why_jump}d² = {d2:.3g} > {threshold:.3g} ({dof} dof): kept the prediction"
    else:
        action, scale = "down-weighted", d2 / threshold
        reason = f"{why_jump}d² = {d2:.3g} > {threshold:.3g} ({dof} dof): C_v × {scale:.3g}"

    gain = np.zeros((STATE_DIM, STATE_DIM))
    if action == "rejected":
        x_post, P_post = x_prior.copy(), P_prior.copy()
    else:
        R_used = R * scale
        # eq. 31, 25 and 26 (filterpy.update; Joseph form of eq. 26)
        x_post, P_post = kf_update(x_prior, P_prior, z_used, R_used, H=H)
        if scale != 1.0:
            S_inv = np.linalg.inv(H @ P_prior @ H.T + R_used)
        K = P_prior @ H.T @ S_inv  # eq. 31, for the record
        gain[:, :dof] = K
    decision = GateDecision(
        action=action,
        components=components,
        mahalanobis_sq=d2,
        threshold_sq=threshold,
        dof=dof,
        base_jump_mm=jump,
        measurement_scale=scale,
        reason=reason,
    )
    return KalmanUpdate(
        x=np.asarray(x_post, dtype=float),
        P=np.asarray(P_post, dtype=float),
        x_prior=np.asarray(x_prior, dtype=float),
        P_prior=np.asarray(P_prior, dtype=float),
        innovation=v,
        gain=gain,
        decision=decision,
        mode=mode,
    )


class _StepRecord:
    """The per-step quantities a ``Saver`` records (its ``__dict__`` is what gets saved)."""

    def __init__(self):
        self.x = np.full(STATE_DIM, np.nan)
        self.P = np.full((STATE_DIM, STATE_DIM), np.nan)
        self.x_prior = np.full(STATE_DIM, np.nan)
        self.P_prior = np.full((STATE_DIM, STATE_DIM), np.nan)
        self.z = np.full(STATE_DIM, np.nan)
        self.base_rbf_mm = np.full(3, np.nan)
        self.innovation = np.full(STATE_DIM, np.nan)
        self.gain = np.full((STATE_DIM, STATE_DIM), np.nan)
        self.mahalanobis_sq = np.nan
        self.base_jump_mm = np.nan
        self.action = ""
        self.components = ""
        self.mode = ""


class NeedleTracker:
    """The filter as an object for notebooks and the loop: state, reference base and history.

    The history is kept by filterpy's ``Saver`` over a record of each step; after the run
    ``tracker.history.to_array()`` turns ``history.x`` etc. into arrays (n, 6), (n, 6, 6), ...
    Recorded keys: ``x, P, x_prior, P_prior, z, base_rbf_mm, innovation, gain, mahalanobis_sq,
    base_jump_mm, action, components, mode``. ``tracker.updates`` holds the ``KalmanUpdate``
    objects themselves.

    The reference base for the base-jump check is the mean of the bases of the measurements
    whose direction was used so far (IV-F: outliers "from the mean base position").

    Parameters
    ----------
    settings : noise and gating.
    x, P : optional starting state (needed only if the first step is an insertion).

    Examples
    --------
    >>> tracker = NeedleTracker()
    >>> plan = [0, 20, 0, 0, 1, 0]
    >>> up = tracker.step([0, 21, 0], [0, 11, 0], mode="reorientation", x_planned=plan)
    >>> up = tracker.step([0, 31, 0], [0, 11, 0], mode="insertion")
    >>> tracker.history.to_array(); tracker.history.x.shape
    (2, 6)
    """

    def __init__(
        self,
        settings: KalmanSettings = KalmanSettings(),  # noqa: B008 (frozen, immutable)
        *,
        x=None,
        P=None,
        normalise_measurement: bool = True,
    ):
        if not isinstance(settings, KalmanSettings):
            raise FeedbackError(f"settings: expected KalmanSettings, got {type(settings)}")
        self.settings = settings
        self.normalise_measurement = normalise_measurement
        if x is not None or P is not None:
            if x is None or P is None:
                raise FeedbackError(
                    "x, P: give both a starting state and its covariance, or neither"
                )
            x, P = check_state(x, P)
        self.x = x
        self.P = P
        self._bases: list[np.ndarray] = []
        self._record = _StepRecord()
        self.history = Saver(self._record)
        self.updates: list[KalmanUpdate] = []

    @property
    def reference_base_rbf_mm(self) -> np.ndarray | None:
        """(3,) mean of the bases whose direction the filter used, None before the first."""
        return None if not self._bases else np.mean(self._bases, axis=0)

    def step(
        self,
        tip_rbf_mm,
        base_rbf_mm,
        *,
        mode: str,
        x_planned=None,
        advance_mm: float = 10.0,
        control=None,
        settings: KalmanSettings | None = None,
    ) -> KalmanUpdate:
        """Build z from a segmented tip and base (eq. 24), filter it, record the step.

        See ``kalman_step`` for the modes and what is raised. ``control`` (6,) is added to the
        state before the insertion prediction (a control input beyond eq. 28's advance: what a
        commanded joint change does to the needle); ``settings`` replaces the tracker's noise
        and gating for this step only (the loop's per-chord direction variance, the still
        needle's process noise). Without either, this is eq. 24-31 as they stand.
        """
        z = measurement_from_segment(tip_rbf_mm, base_rbf_mm, normalise=self.normalise_measurement)
        base = np.asarray(base_rbf_mm, dtype=float)
        ref = self.reference_base_rbf_mm
        jump = None if ref is None else float(np.linalg.norm(base - ref))
        up = kalman_step(
            self._controlled(mode, control),
            self.P,
            z,
            mode=mode,
            x_planned=x_planned,
            advance_mm=advance_mm,
            settings=self._settings(settings),
            base_jump_mm=jump,
        )
        if up.decision.used and up.decision.components == "full":
            self._bases.append(base)
        self.x, self.P = up.x, up.P
        rec = self._record
        rec.x, rec.P, rec.x_prior, rec.P_prior = up.x, up.P, up.x_prior, up.P_prior
        rec.z, rec.base_rbf_mm, rec.innovation, rec.gain = z, base, up.innovation, up.gain
        rec.mahalanobis_sq = up.decision.mahalanobis_sq
        rec.base_jump_mm = up.decision.base_jump_mm
        rec.action, rec.components, rec.mode = up.decision.action, up.decision.components, mode
        self.history.save()
        self.updates.append(up)
        return up

    def predict(
        self,
        *,
        mode: str,
        x_planned=None,
        advance_mm: float = 10.0,
        control=None,
        settings: KalmanSettings | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The prediction alone (eq. 27-29 without the update: no needle was measured); the new
        state and covariance, recorded in the history like a step (``action`` "no measurement",
        ``z`` and the update's quantities NaN) but not in ``updates``.

        ``"reorientation"``: x = x_planned, P = C_w (eq. 27, 29), the tracker (re)started at the
        plan; ``"insertion"``: x = F (x + control), P = F P Fᵀ + C_w (eq. 28-29). ``control``
        and ``settings`` as in ``step``.

        Raises
        ------
        FeedbackError
            on an unknown mode, a missing ``x_planned`` in re-orientation or a missing state in
            insertion.
        """
        _check_mode(mode)
        settings = self._settings(settings)
        C_w = settings.process_covariance
        if mode == "reorientation":
            if x_planned is None:
                raise FeedbackError(
                    "x_planned: required in 'reorientation' mode (eq. 27: x⁻ = x_planned)"
                )
            u = _check_vector(x_planned, "x_planned", STATE_DIM)
            x, P = kf_predict(np.zeros(STATE_DIM), _I6, F=np.zeros((6, 6)), Q=C_w, u=u, B=_I6)
        else:
            if self.x is None or self.P is None:
                raise FeedbackError(
                    "x, P: an 'insertion' prediction needs a state; start with a "
                    "'reorientation' step or predict"
                )
            F = _transition(float(advance_mm))
            x, P = kf_predict(self._controlled(mode, control), self.P, F=F, Q=C_w)
        self.x, self.P = np.asarray(x, dtype=float), np.asarray(P, dtype=float)
        rec = self._record
        rec.x, rec.P, rec.x_prior, rec.P_prior = self.x, self.P, self.x, self.P
        rec.z = np.full(STATE_DIM, np.nan)
        rec.base_rbf_mm = np.full(3, np.nan)
        rec.innovation = np.full(STATE_DIM, np.nan)
        rec.gain = np.full((STATE_DIM, STATE_DIM), np.nan)
        rec.mahalanobis_sq = rec.base_jump_mm = np.nan
        rec.action, rec.components, rec.mode = "no measurement", "", mode
        self.history.save()
        return self.x, self.P

    def track(self, measured, **kwargs) -> tuple[np.ndarray, np.ndarray, str]:
        """``step`` with ``measured = (tip, base)``, ``predict`` with None; (x, P, action), the
        action the gate's or "no measurement". Keywords as in ``step``."""
        if measured is None:
            x, P = self.predict(**kwargs)
            return x, P, "no measurement"
        up = self.step(measured[0], measured[1], **kwargs)
        return up.x, up.P, up.decision.action

    def _settings(self, settings: KalmanSettings | None) -> KalmanSettings:
        if settings is None:
            return self.settings
        if not isinstance(settings, KalmanSettings):
            raise FeedbackError(f"settings: expected KalmanSettings, got {type(settings)}")
        return settings

    def _controlled(self, mode: str, control):
        """The state with the control input added (insertion only; re-orientation ignores x)."""
        if control is None or mode != "insertion" or self.x is None:
            return self.x
        return self.x + _check_vector(control, "control", STATE_DIM)
