"""A needle filter honest about a 2-D slice (issue 19.2), on filterpy.

The thesis's filter (``feedback.kalman``, eq. 24-31) takes a segmented tip and base as a full 3-D
measurement. A real-time slice does not measure that: the across-slice coordinate of a point
segmented in it is the slice's own position. This filter measures per slice only what the slice
holds, and carries the systematic tip offset as a bias state.

**Not the loop's filter yet** (measured, seeds 1000-1019, closed loop, wired in place of
``NeedleTracker`` on a branch): on the thesis world it meets issue 19's targets (median 0.45 mm,
p95 0.87 mm, 100 % verified, no false verification), but in the ``lab`` world with the needle
finder and the lesion followed it is worse than today's loop (median 2.58 against 1.55 mm, and
2 false verifications against 0): the lab's systematic measurement errors (bloom offsets,
bending against a straight-needle model) are not in its ``R``, so its ``P`` is overconfident
there. The next step is a measurement-bias term tied to the needle finder's artefact
calibration. The thesis's filter stays as it is for the Table VI replay and the loop.

State (9,)
----------
``x = (p, o, b)``, all in RBF:

``p`` (3) the needle tip, mm;
``o`` (3) the needle direction, kept **on the unit sphere**: after every prediction and every
    update ``o ← o / |o|`` and the covariance is projected with the Jacobian of that map,
    ``G = blockdiag(I, (I − ô ôᵀ) / |o|, I)``, ``P ← G P Gᵀ`` (so ``P``'s direction block has
    no variance along ``ô``: a unit vector does not vary in length). The renormalisation is the
    documented choice over a 2-angle parametrisation: the state stays the thesis's ``(p, o)``
    with the bias appended, and the prediction of eq. 28 stays linear.
``b`` (3) the **bias**: the systematic tip offset at the target depth, ``b = p − FK(q)``, the
    physical tip minus the nominal (commanded) tip there. Zero offsets, J4's sag, J3's
    shortfall on its one side, J5's missed steps and the bending at that depth all sit in it;
    the loop learnt it ad hoc (``final``/``offset``); here it is a state with its own prior
    (``bias_prior_variance_mm2``) and its own process noise (a slow random walk:
    ``bias_walk_variance_mm2`` per re-orientation, i.e. per re-insertion).

Predictions (filterpy ``predict``: ``x⁻ = F x + B u``, ``P⁻ = F P Fᵀ + Q``)
---------------------------------------------------------------------------
``"reorientation"`` (the first frame of an insertion): ``(p, o)⁻ = x_planned`` with
    ``C_w`` (the thesis's eq. 27 with ``F = 0``, ``B = I``), ``b`` carried with
    ``P_bb + Q_b`` (the random walk); ``F = blockdiag(0, 0, I)``, ``B = [I₆; 0]``.
``"insertion"`` (J5 advanced ``advance_mm``, ``control`` (6,) the rest of the commanded
    change): ``p⁻ = p + control_p + advance·o``, ``o⁻ = o + control_o``, ``b⁻ = b``;
    ``F = [[I, a I, 0], [0, I, 0], [0, 0, I]]``, ``Q = blockdiag(C_w, 0)`` (eq. 28-29 with the
    bias appended).
``"still"`` (another frame of the needle standing still): ``F = I``, ``Q`` the still needle's
    (``still_position_variance_mm2``, ``still_direction_variance``).

The bias enters through ``couple(nominal_tip)``, once per insertion on arriving at the target
depth: the pseudo-measurement ``0 = p − b − FK(q) + ε`` (``H = [I, 0, −I]``, ``z = FK(q)``,
``R = bias_pose_variance_mm2 · I``: how far the offset at this pose may differ from the one
the bias holds). With the broad prior of a first insertion it learns ``b`` from ``p``; on a
re-insertion it gives the tip at the target depth the prior the last insertion learnt, across
the slice too; every target-depth frame then updates ``b`` through the correlation.

Measurement per slice (``SliceMeasurement``)
--------------------------------------------
The slice's read axis ``r`` (along the needle) and phase axis ``h`` (across the needle, in the
slice), mapped to RBF through the calibration (``slice_measurement``). The segmented tip gives
two in-plane coordinates, ``r·tip`` and ``h·tip`` (``H`` rows ``[rᵀ, 0, 0]``, ``[hᵀ, 0, 0]``);
the segmented base gives its in-plane coordinates too, of which the one across the needle,
``h·base``, is a measurement of the needle: the base is the point ``λ`` behind the tip on the
needle, ``h·base = h·(p − λ o)`` (``H`` row ``[hᵀ, −λ hᵀ, 0]``, ``λ = |tip − base|`` the
chord), a measurement of the direction in the slice. The base's coordinate along the needle is
not: it is where the needle enters the tissue (it sets ``λ``), not a property of the needle's
state, and taking it as one would measure the tip's depth twice with the same error. The
across-slice coordinate of neither point is measured (``H`` has no row along the slice normal).
The cross slice (at right angles, read along the needle, phase along the first slice's normal)
measures the complementary components. ``R = σ² I`` with ``σ`` the segmentation SD
(``LoopPolicy.segmentation_sd_mm``).

Gating (as the thesis filter's, per slice): the base's across coordinate more than
``base_jump_threshold_mm`` from where the prediction puts it drops that row (tip only, 2
components: III-6's base jump); a squared Mahalanobis distance of the components used above
the chi-square ``mahalanobis_probability`` quantile rejects the measurement (the state stays
at the prediction). Every step is recorded (``history``, filterpy's ``Saver``), predictions
alone as well (action "no measurement").

The update is filterpy's ``update`` (Joseph form) with this ``H`` and ``R``; the tests check it
against a hand-written numpy version to 1e-9.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
from filterpy.common import Saver
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update
from scipy.stats import chi2

from .. import frames
from ..errors import FeedbackError

__all__ = [
    "SLICE_STATE_DIM",
    "SLICE_MODES",
    "SliceKalmanSettings",
    "SliceMeasurement",
    "slice_measurement",
    "slice_rows",
    "slice_transition",
    "unit_direction_projection",
    "SliceTracker",
]

SLICE_STATE_DIM = 9
SLICE_MODES = ("reorientation", "insertion", "still")
_I3 = np.eye(3)
_Z3 = np.zeros((3, 3))


def _check_positive(name: str, value, *, allow_zero: bool = False) -> None:
    ok = isinstance(value, int | float) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise FeedbackError(
            f"SliceKalmanSettings.{name}: expected a finite value {'>= 0' if allow_zero else '> 0'}"
            f", got {value!r}"
        )


@dataclasses.dataclass(frozen=True)
class SliceKalmanSettings:
    """Noise and gating of the slice filter.

    Attributes
    ----------
    process_position_variance_mm2, process_direction_variance : ``C_w`` of an insertion stage
        and of a re-orientation's prior (III-6's 10 mm² and 0.0025, as the thesis filter).
    still_position_variance_mm2, still_direction_variance : ``Q`` between frames of the still
        needle (``LoopPolicy.static_process_variance_mm2`` in the loop).
    segmentation_sd_mm : one-σ error of an in-plane coordinate of a segmented tip or base, mm
        (``R = σ² I``; ``LoopPolicy.segmentation_sd_mm`` in the loop).
    bias_prior_variance_mm2 : prior variance of each bias component before anything is
        learnt, mm² (the open loop's offsets are several millimetres: III-5's 8.81 mm).
    bias_walk_variance_mm2 : the bias's random walk per re-orientation (a re-aimed pose's
        offset differs a little from the last one's: J5's missed steps accumulate), mm².
    bias_pose_variance_mm2 : ``R`` of the bias coupling ``p − b = FK(q)`` at the target depth
        (the offset at this pose against the bias), mm².
    gating : apply the base-jump and Mahalanobis checks.
    mahalanobis_probability : chi-square quantile of the gate (0.999).
    base_jump_threshold_mm : the base's across coordinate this far from its prediction drops
        it, mm (``math.inf`` disables).
    """

    process_position_variance_mm2: float = 10.0
    process_direction_variance: float = 0.0025
    still_position_variance_mm2: float = 0.01
    still_direction_variance: float = 1e-6
    segmentation_sd_mm: float = 0.5
    bias_prior_variance_mm2: float = 100.0
    bias_walk_variance_mm2: float = 4.0
    bias_pose_variance_mm2: float = 0.25
    gating: bool = True
    mahalanobis_probability: float = 0.999
    base_jump_threshold_mm: float = 3.0

    def __post_init__(self):
        for name in (
            "process_position_variance_mm2",
            "process_direction_variance",
            "segmentation_sd_mm",
            "bias_prior_variance_mm2",
            "bias_pose_variance_mm2",
            "base_jump_threshold_mm",
        ):
            _check_positive(name, getattr(self, name))
        for name in (
            "still_position_variance_mm2",
            "still_direction_variance",
            "bias_walk_variance_mm2",
        ):
            _check_positive(name, getattr(self, name), allow_zero=True)
        if not isinstance(self.gating, bool):
            raise FeedbackError(f"SliceKalmanSettings.gating: expected a bool, got {self.gating!r}")
        p = self.mahalanobis_probability
        if not (isinstance(p, int | float) and 0.0 < p < 1.0):
            raise FeedbackError(
                f"SliceKalmanSettings.mahalanobis_probability: expected a probability in (0, 1), "
                f"got {p!r}"
            )

    def process_covariance(self, mode: str) -> np.ndarray:
        """``Q`` (9, 9) of a prediction in ``mode``."""
        if mode == "still":
            pv, ov, bv = self.still_position_variance_mm2, self.still_direction_variance, 0.0
        elif mode == "insertion":
            pv, ov, bv = self.process_position_variance_mm2, self.process_direction_variance, 0.0
        else:
            pv, ov = self.process_position_variance_mm2, self.process_direction_variance
            bv = self.bias_walk_variance_mm2
        return np.diag([pv] * 3 + [ov] * 3 + [bv] * 3)

    def threshold_sq(self, dof: int) -> float:
        """The gate's chi-square quantile for ``dof`` components (inf when gating is off)."""
        if not self.gating:
            return math.inf
        return float(chi2.ppf(self.mahalanobis_probability, dof))


class SliceMeasurement(NamedTuple):
    """One segmented needle in one slice, in RBF.

    Attributes
    ----------
    tip, base : (3,) the segmented tip and base, RBF mm (their across-slice coordinate is the
        slice's position: not used).
    read, phase : (3,) unit, the slice's read (along the needle) and phase (across it, in the
        slice) axes in RBF.
    """

    tip: np.ndarray
    base: np.ndarray
    read: np.ndarray
    phase: np.ndarray


def slice_measurement(tip_rbf_mm, base_rbf_mm, plane, rbf_from_pcs) -> SliceMeasurement:
    """The ``SliceMeasurement`` of a tip and base segmented in ``plane`` (a ``ScanPlane``, the
    frame's plane as reported), its axes mapped to RBF through ``rbf_from_pcs``."""
    t = frames.check_transform(rbf_from_pcs, "rbf_from_pcs")
    return SliceMeasurement(
        np.asarray(tip_rbf_mm, float).copy(),
        np.asarray(base_rbf_mm, float).copy(),
        frames.apply_direction(t, plane.read),
        frames.apply_direction(t, plane.phase),
    )


def slice_rows(m: SliceMeasurement) -> tuple[np.ndarray, np.ndarray]:
    """``(z (3,), H (3, 9))`` of a slice measurement (module docstring): the tip's read and
    phase coordinates and the base's phase coordinate."""
    r, h = np.asarray(m.read, float), np.asarray(m.phase, float)
    tip, base = np.asarray(m.tip, float), np.asarray(m.base, float)
    lam = float(np.linalg.norm(tip - base))
    z = np.array([r @ tip, h @ tip, h @ base])
    H = np.zeros((3, SLICE_STATE_DIM))
    H[0, :3] = r
    H[1, :3] = h
    H[2, :3] = h
    H[2, 3:6] = -lam * h
    return z, H


def slice_transition(mode: str, advance_mm: float = 0.0) -> np.ndarray:
    """``F`` (9, 9) of a prediction (module docstring)."""
    if mode == "reorientation":
        return np.block([[_Z3, _Z3, _Z3], [_Z3, _Z3, _Z3], [_Z3, _Z3, _I3]])
    F = np.eye(SLICE_STATE_DIM)
    if mode == "insertion":
        F[:3, 3:6] = float(advance_mm) * _I3
    return F


def unit_direction_projection(x, P) -> tuple[np.ndarray, np.ndarray]:
    """``x`` with ``o`` scaled to unit length and ``P ← G P Gᵀ`` (module docstring)."""
    x = np.asarray(x, float).copy()
    o = x[3:6]
    n = float(np.linalg.norm(o))
    if n < 1e-12:
        raise FeedbackError("the direction has zero length and cannot be kept on the unit sphere")
    u = o / n
    G = np.eye(SLICE_STATE_DIM)
    G[3:6, 3:6] = (_I3 - np.outer(u, u)) / n
    x[3:6] = u
    P = G @ np.asarray(P, float) @ G.T
    return x, 0.5 * (P + P.T)


class _Record:
    def __init__(self):
        self.x = np.full(SLICE_STATE_DIM, np.nan)
        self.P = np.full((SLICE_STATE_DIM, SLICE_STATE_DIM), np.nan)
        self.x_prior = np.full(SLICE_STATE_DIM, np.nan)
        self.P_prior = np.full((SLICE_STATE_DIM, SLICE_STATE_DIM), np.nan)
        self.z = np.full(3, np.nan)
        self.H = np.full((3, SLICE_STATE_DIM), np.nan)
        self.innovation = np.full(3, np.nan)
        self.mahalanobis_sq = np.nan
        self.dof = 0
        self.action = ""
        self.mode = ""


class SliceTracker:
    """The slice filter as an object: state, history, bias (module docstring).

    ``history`` is filterpy's ``Saver`` over each step's record (``x, P, x_prior, P_prior, z,
    H, innovation, mahalanobis_sq, dof, action, mode``; ``history.to_array()`` after the run);
    a prediction without a measurement is recorded with action "no measurement", the bias
    coupling with action "bias coupling".

    Parameters
    ----------
    settings : ``SliceKalmanSettings``.
    bias, bias_P : the bias's prior mean (3,) and covariance (3, 3) (default zero and
        ``bias_prior_variance_mm2 · I``): a re-insertion's tracker starts from the last one's
        (``continued``).

    Examples
    --------
    >>> t = SliceTracker()
    >>> x, P = t.predict(mode="reorientation", x_planned=[0, 0, 0, 0, 0, 1])
    >>> m = SliceMeasurement(np.array([0.3, 0.0, 0.2]), np.array([0.3, 0.0, -19.8]),
    ...                      np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    >>> x, P, action = t.track(m, mode="still")
    >>> round(float(x[1]), 6), action   # across the slice (RBF y): not measured
    (0.0, 'accepted')
    """

    def __init__(
        self,
        settings: SliceKalmanSettings = SliceKalmanSettings(),  # noqa: B008 (frozen)
        *,
        bias=None,
        bias_P=None,
    ):
        if not isinstance(settings, SliceKalmanSettings):
            raise FeedbackError(f"settings: expected SliceKalmanSettings, got {type(settings)}")
        self.settings = settings
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self._bias = np.zeros(3) if bias is None else np.asarray(bias, float).reshape(3).copy()
        self._bias_P = (
            settings.bias_prior_variance_mm2 * np.eye(3)
            if bias_P is None
            else np.asarray(bias_P, float).reshape(3, 3).copy()
        )
        self.coupled = False
        self._record = _Record()
        self.history = Saver(self._record)

    @classmethod
    def continued(cls, previous: SliceTracker | None, settings: SliceKalmanSettings):
        """A new insertion's tracker with the bias (and its covariance) ``previous`` learnt."""
        if previous is None:
            return cls(settings)
        return cls(settings, bias=previous.bias, bias_P=previous.bias_P)

    # -- read-outs

    @property
    def estimate(self) -> np.ndarray:
        """(6,) the needle ``(p, o)``, unit ``o``."""
        return self.x[:6].copy()

    @property
    def bias(self) -> np.ndarray:
        """(3,) the bias ``b`` (before the first prediction: its prior)."""
        return self._bias.copy() if self.x is None else self.x[6:].copy()

    @property
    def bias_P(self) -> np.ndarray:
        """(3, 3) the bias's covariance."""
        return self._bias_P.copy() if self.x is None else self.P[6:, 6:].copy()

    # -- steps

    def predict(
        self,
        *,
        mode: str,
        x_planned=None,
        advance_mm: float = 0.0,
        control=None,
        settings: SliceKalmanSettings | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The prediction alone (module docstring), recorded; returns ``(x, P)``."""
        self._predict(mode, x_planned, advance_mm, control, settings)
        self._save(None, None, None, math.nan, 0, "no measurement", mode, self.x, self.P)
        return self.x.copy(), self.P.copy()

    def couple(self, nominal_tip) -> tuple[np.ndarray, np.ndarray]:
        """The bias coupling at the target depth (module docstring): once per insertion; a
        second call does nothing."""
        if self.coupled:
            return self.x.copy(), self.P.copy()
        if self.x is None:
            raise FeedbackError("couple: predict first (the tracker has no state yet)")
        H = np.hstack([_I3, _Z3, -_I3])
        z = np.asarray(nominal_tip, float).reshape(3)
        R = self.settings.bias_pose_variance_mm2 * _I3
        x0, P0 = self.x.copy(), self.P.copy()
        x, P = kf_update(x0, P0, z, R, H=H)
        self.x, self.P = unit_direction_projection(x, P)
        self.coupled = True
        self._save(z, H, z - H @ x0, math.nan, 3, "bias coupling", "couple", x0, P0)
        return self.x.copy(), self.P.copy()

    def step(
        self,
        measurement: SliceMeasurement,
        *,
        mode: str,
        x_planned=None,
        advance_mm: float = 0.0,
        control=None,
        couple=None,
        settings: SliceKalmanSettings | None = None,
    ) -> tuple[np.ndarray, np.ndarray, str]:
        """Predict (``mode``), couple the bias when ``couple`` (the nominal tip at the target
        depth) is given, then update with one slice's measurement; ``(x, P, action)`` with
        action "accepted", "tip only" (the base jumped) or "rejected"."""
        self._predict(mode, x_planned, advance_mm, control, settings)
        if couple is not None:
            self.couple(couple)
        st = self._settings(settings)
        z, H = slice_rows(measurement)
        x0, P0 = self.x.copy(), self.P.copy()
        v = z - H @ x0
        rows = [0, 1, 2]
        action = "accepted"
        if st.gating and abs(v[2]) > st.base_jump_threshold_mm:
            rows, action = [0, 1], "tip only"
        Hu, zu, vu = H[rows], z[rows], v[rows]
        R = st.segmentation_sd_mm**2 * np.eye(len(rows))
        S = Hu @ P0 @ Hu.T + R
        d2 = float(vu @ np.linalg.solve(S, vu))
        if d2 > st.threshold_sq(len(rows)):
            action = "rejected"
        else:
            x, P = kf_update(x0, P0, zu, R, H=Hu)
            self.x, self.P = unit_direction_projection(x, P)
        self._save(z, H, v, d2, len(rows), action, mode, x0, P0)
        return self.x.copy(), self.P.copy(), action

    def track(self, measured, **kwargs) -> tuple[np.ndarray, np.ndarray, str]:
        """``step`` with a ``SliceMeasurement``, the prediction (and the coupling, when
        ``couple`` is given) alone with None: ``(x, P, action)``."""
        if measured is not None:
            return self.step(measured, **kwargs)
        nominal_tip = kwargs.pop("couple", None)
        x, P = self.predict(**kwargs)
        if nominal_tip is not None:
            x, P = self.couple(nominal_tip)
        return x, P, "no measurement"

    # -- internals

    def _settings(self, settings):
        if settings is None:
            return self.settings
        if not isinstance(settings, SliceKalmanSettings):
            raise FeedbackError(f"settings: expected SliceKalmanSettings, got {type(settings)}")
        return settings

    def _predict(self, mode, x_planned, advance_mm, control, settings) -> None:
        if mode not in SLICE_MODES:
            raise FeedbackError(f"mode: expected one of {SLICE_MODES}, got {mode!r}")
        st = self._settings(settings)
        Q = st.process_covariance(mode)
        if mode == "reorientation":
            if x_planned is None:
                raise FeedbackError("x_planned: required in 'reorientation' mode (eq. 27)")
            u = np.asarray(x_planned, float).reshape(6)
            if self.x is None:
                x, P = np.r_[np.zeros(6), self._bias], np.zeros((9, 9))
                P[6:, 6:] = self._bias_P
            else:
                x, P = self.x, self.P
            B = np.vstack([np.eye(6), np.zeros((3, 6))])
            x, P = kf_predict(x, P, F=slice_transition(mode), Q=Q, u=u, B=B)
        else:
            if self.x is None:
                raise FeedbackError(
                    f"x, P: a '{mode}' prediction needs a state; start with 'reorientation'"
                )
            x = self.x.copy()
            if control is not None and mode == "insertion":
                x[:6] += np.asarray(control, float).reshape(6)
            x, P = kf_predict(x, self.P, F=slice_transition(mode, advance_mm), Q=Q)
        self.x, self.P = unit_direction_projection(x, P)

    def _save(self, z, H, v, d2, dof, action, mode, x_prior, P_prior) -> None:
        rec = self._record
        rec.x, rec.P, rec.x_prior, rec.P_prior = self.x.copy(), self.P.copy(), x_prior, P_prior
        rec.z = np.full(3, np.nan) if z is None else np.asarray(z, float)
        rec.H = np.full((3, SLICE_STATE_DIM), np.nan) if H is None else np.asarray(H, float)
        rec.innovation = np.full(3, np.nan) if v is None else np.asarray(v, float)
        rec.mahalanobis_sq, rec.dof, rec.action, rec.mode = d2, dof, action, mode
        self.history.save()
