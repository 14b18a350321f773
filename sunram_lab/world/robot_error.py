"""The twin's robot error model: where the Sunram 7 really is when it was told to be elsewhere.

The thesis ran its planned path open loop and found the planned path 8.81 ± 1.93 mm (mean
orthogonal distance) and 7.48° from the needle in the evaluation scan (III-5). Its discussion
(IV-E) names the causes; each is a term here, a documented parameter of the frozen
``RobotErrorModel``:

(a) **zero offsets** — homing leaves each joint anywhere between two successive steps [22]:
    a per-joint offset uniform in ±``zero_offset_steps`` steps, drawn once per run.
(b) **J4 sag** — "the zero-configuration of J4 practically means that the end-effector is three
    steps lower due to gravity and needle–tissue interaction": J4 sits ``j4_sag_steps`` steps
    further than commanded, in the sense that lowers the tip.
(c) **J3 shortfall** — "J3 did not reach its desired planned path" (III-5): J3 stops
    ``j3_shortfall_steps`` steps short of its set-point, on the side it came from.
(d) **missed steps under load** — each J5 step commanded while the tip is in tissue is missed
    with probability ``missed_step_rate`` (the insertion falls short).
(e) **needle deflection** — "bending in both the needle or the base frame" (IV-E): past the
    entry the needle bends away from its axis, the lateral offset growing with the square of
    the depth in tissue (a cantilever under a distributed load), ``deflection_mm_at_50mm`` at
    50 mm, towards ``deflection_direction_rbf`` (gravity by default).
(f) **calibration error** — the scan-to-robot transform the system uses differs from the true
    one: a rigid perturbation moving points near the target by ``calibration_error_mm``
    (III-5: this trial's calibration had a mean error of 0.47 mm), in a random direction, and
    turning them by up to ``calibration_rotation_deg``.

The random parts (a), (d) and the direction of (f) come from one ``np.random.Generator``
through ``draw_errors``; ``ErrorDraw.nominal`` sets them to their centre (offsets 0, no missed
steps, no calibration error), the case the ``thesis`` preset is fitted on.

The ``thesis`` preset
---------------------
(a) ±0.5 step (IV-E, [22]), (b) 3 steps (IV-E), (f) 0.47 mm (III-5), (d) 2 % of the steps in
tissue; (c) and (e) are not given by the thesis and are **fitted** (consistent by construction)
so that the nominal run of III-5's planned path gives its mean orthogonal distance 8.81 mm and
angle 7.48° (``studies.path_execution.fit_thesis_preset`` reruns the fit): J3 short by
``THESIS_J3_SHORTFALL_STEPS`` and a deflection of ``THESIS_DEFLECTION_MM_AT_50MM``. The SD
(1.93 mm) is not fitted: it follows from the geometry (see the study).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import frames
from ..errors import FeedbackError
from ..robot.kinematics import forward
from ..robot.model import SUNRAM7, RobotModel
from .realtime import Needle, tissue_entry_rbf
from .scene import Scene

__all__ = [
    "TERMS",
    "RobotErrorModel",
    "ErrorDraw",
    "draw_errors",
    "reached_q",
    "true_needle",
    "estimated_calibration",
    "error_budget",
    "move_index",
    "insertion_index",
    "THESIS_J3_SHORTFALL_STEPS",
    "THESIS_DEFLECTION_MM_AT_50MM",
]

#: The error terms, (a)-(f), by name.
TERMS = ("zero_offsets", "j4_sag", "j3_shortfall", "missed_steps", "deflection", "calibration")

#: Fitted to III-5 (8.81 mm, 7.48°) by ``studies.path_execution.fit_thesis_preset``.
THESIS_J3_SHORTFALL_STEPS = 4.927
THESIS_DEFLECTION_MM_AT_50MM = 4.217

_TERM_FIELDS = {
    "zero_offsets": ("zero_offset_steps",),
    "j4_sag": ("j4_sag_steps", "j4_sag_per_move"),
    "j3_shortfall": ("j3_shortfall_steps", "j3_shortfall_per_move"),
    "missed_steps": ("missed_step_rate",),
    "deflection": ("deflection_mm_at_50mm", "deflection_per_insertion", "deflection_azimuth_sd_deg"),
    "calibration": ("calibration_error_mm", "calibration_rotation_deg"),
}


@dataclasses.dataclass(frozen=True)
class RobotErrorModel:
    """The error terms (a)-(f) of the module docstring; zeros give a perfect robot.

    Attributes
    ----------
    zero_offset_steps : (a) half-width of the uniform per-joint zero offset, steps.
    j4_sag_steps : (b) J4 beyond its set-point, steps, in the sense that lowers the tip.
    j3_shortfall_steps : (c) J3 short of its set-point, steps (towards where it came from).
    missed_step_rate : (d) probability that a J5 step commanded in tissue is missed.
    deflection_mm_at_50mm : (e) lateral needle deflection 50 mm into tissue, mm (∝ depth²).
    deflection_direction_rbf : (e) direction of the deflection (made perpendicular to the
        needle), RBF.
    calibration_error_mm : (f) displacement of the calibration's estimate at the target, mm.
    calibration_rotation_deg : (f) rotation of the estimate about the target, degrees.
    j3_shortfall_per_move : (c) optional (low, high) steps: the shortfall drawn anew at every
        J3 move (a run of ticks moving J3 one way), replacing ``j3_shortfall_steps``.
    j4_sag_per_move : (b) optional (low, high) steps: the sag drawn anew at every J4 move
        (held from the start until J4's first move, then per move), replacing ``j4_sag_steps``.
    deflection_per_insertion : (e) optional (low, high) mm at 50 mm, drawn anew per insertion
        (each entry of the tip into tissue), replacing ``deflection_mm_at_50mm``.
    deflection_azimuth_sd_deg : (e) SD of the deflection direction's rotation about the
        needle, drawn per insertion (Gaussian), degrees.

    The per-move and per-insertion draws come from ``ErrorDraw.world_seed`` (so one draw gives
    one history of moves the same errors, whatever order the twin asks them in).
    """

    zero_offset_steps: float = 0.0
    j4_sag_steps: float = 0.0
    j3_shortfall_steps: float = 0.0
    missed_step_rate: float = 0.0
    deflection_mm_at_50mm: float = 0.0
    deflection_direction_rbf: tuple = (0.0, 0.0, -1.0)
    calibration_error_mm: float = 0.0
    calibration_rotation_deg: float = 0.0
    j3_shortfall_per_move: tuple | None = None
    j4_sag_per_move: tuple | None = None
    deflection_per_insertion: tuple | None = None
    deflection_azimuth_sd_deg: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if f.name == "deflection_direction_rbf":
                continue
            if f.name in _RANGE_FIELDS:
                r = getattr(self, f.name)
                if r is not None and not (
                    len(r) == 2 and all(np.isfinite(r)) and 0 <= r[0] <= r[1]
                ):
                    raise FeedbackError(f"{f.name}: expected None or (low, high), 0 ≤ low ≤ high, got {r!r}")
                continue
            v = getattr(self, f.name)
            if not np.isfinite(v) or v < 0:
                raise FeedbackError(f"{f.name}: expected a finite value ≥ 0, got {v!r}")
        if not self.missed_step_rate <= 1:
            raise FeedbackError(
                f"missed_step_rate: expected a probability in [0, 1], got {self.missed_step_rate}"
            )

    @classmethod
    def thesis(cls) -> RobotErrorModel:
        """The preset that reproduces III-5 (see the module docstring for each value's
        provenance)."""
        return cls(
            zero_offset_steps=0.5,
            j4_sag_steps=3.0,
            j3_shortfall_steps=THESIS_J3_SHORTFALL_STEPS,
            missed_step_rate=0.02,
            deflection_mm_at_50mm=THESIS_DEFLECTION_MM_AT_50MM,
            calibration_error_mm=0.47,
            calibration_rotation_deg=0.2,
        )

    def only(self, term: str) -> RobotErrorModel:
        """This model with every term but ``term`` switched off."""
        keep = _TERM_FIELDS[_check_term(term)]
        zero = {f: _off(f) for fs in _TERM_FIELDS.values() for f in fs if f not in keep}
        return dataclasses.replace(self, **zero)

    def without(self, term: str) -> RobotErrorModel:
        """This model with ``term`` switched off."""
        return dataclasses.replace(self, **{f: _off(f) for f in _TERM_FIELDS[_check_term(term)]})


_RANGE_FIELDS = ("j3_shortfall_per_move", "j4_sag_per_move", "deflection_per_insertion")


def _off(field: str):
    """The value that switches a field's term off."""
    return None if field in _RANGE_FIELDS else 0.0


def _check_term(term: str) -> str:
    if term not in _TERM_FIELDS:
        raise FeedbackError(f"unknown error term {term!r}; known: {list(TERMS)}")
    return term


@dataclasses.dataclass(frozen=True, eq=False)
class ErrorDraw:
    """The random parts of one run.

    Attributes
    ----------
    zero_offset_unit : (5,) in [−1, 1]: each joint's zero offset in units of
        ``zero_offset_steps``.
    missed_seed : seed of the missed-step draws (one Bernoulli per J5 step in tissue).
    calibration_direction : (3,) unit direction of the calibration displacement, RBF.
    calibration_axis : (3,) unit axis of the calibration rotation, RBF.
    world_seed : seed of the per-move and per-insertion draws (``RobotErrorModel``'s
        ``*_per_move``, ``deflection_per_insertion``, ``deflection_azimuth_sd_deg``); None:
        derived from ``missed_seed`` (so ``draw_errors`` draws nothing more than it did).
    """

    zero_offset_unit: np.ndarray
    missed_seed: int | None
    calibration_direction: np.ndarray
    calibration_axis: np.ndarray
    world_seed: int | None = None

    def stream(self, kind: int, index: int = 0) -> np.random.Generator:
        """The generator of draw ``index`` of a per-move (kind 3: J3, 4: J4) or per-insertion
        (kind 5) term."""
        seed = self.world_seed if self.world_seed is not None else self.missed_seed
        return np.random.default_rng([0 if seed is None else int(seed), kind, int(index)])

    @classmethod
    def nominal(cls) -> ErrorDraw:
        """The centre of the random terms: no offsets, no missed steps, no calibration error."""
        return cls(np.zeros(5), None, np.zeros(3), np.zeros(3))


def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def draw_errors(rng: np.random.Generator) -> ErrorDraw:
    """Draw the random parts of one run (a, d, f) from ``rng``."""
    return ErrorDraw(
        zero_offset_unit=rng.uniform(-1.0, 1.0, size=5),
        missed_seed=int(rng.integers(2**31)),
        calibration_direction=_unit_vector(rng),
        calibration_axis=_unit_vector(rng),
    )


def reached_q(
    steps,
    errors: RobotErrorModel,
    draw: ErrorDraw,
    in_tissue=None,
    model: RobotModel = SUNRAM7,
) -> np.ndarray:
    """The configurations (P, 5) rad/mm the robot really reaches for commanded steps (P, 5).

    Parameters
    ----------
    steps : (P, 5) int, the commanded set-points in order (a ``DiscretePath.steps``).
    errors : the ``RobotErrorModel``.
    draw : its random parts (``draw_errors`` or ``ErrorDraw.nominal()``).
    in_tissue : (P,) bool, optional: whether the tip is in tissue at each pose (the load of
        (b) is already in the sag; (d) needs it). Default: no pose in tissue.
    model : the robot.

    Returns
    -------
    (P, 5) rad/mm: (a) offsets + (b) J4 sag + (c) J3 short of the set-point on the side it came
    from + (d) J5 steps missed while in tissue, accumulated along the sequence.
    """
    s = np.asarray(steps)
    if s.ndim != 2 or s.shape[1] != 5 or not np.issubdtype(s.dtype, np.integer):
        raise FeedbackError(f"steps: expected (P, 5) integer set-points, got {s.shape} {s.dtype}")
    p = len(s)
    tissue = np.zeros(p, bool) if in_tissue is None else np.asarray(in_tissue, bool).reshape(p)
    true_steps = s.astype(float)
    true_steps += errors.zero_offset_steps * draw.zero_offset_unit  # (a)
    # (b) J4 sag: the sense that lowers the tip (dz/dθ4 < 0 for the Sunram 7: +θ4 pitches down)
    sag = errors.j4_sag_steps
    if errors.j4_sag_per_move is not None:  # (b) drawn anew at every J4 move
        sag = _per_move(s[:, 3], errors.j4_sag_per_move, draw.stream(4))
    true_steps[:, 3] += sag * _lowering_sign(model)
    # (c) J3 short of its set-point, towards the previous set-point of the last J3 move
    last_move = np.zeros(p)
    sign = 0.0
    for i in range(1, p):
        delta = s[i, 2] - s[i - 1, 2]
        if delta != 0:
            sign = float(np.sign(delta))
        last_move[i] = sign
    j3 = errors.j3_shortfall_steps
    if errors.j3_shortfall_per_move is not None:  # (c) drawn anew at every J3 move
        j3 = _per_move(s[:, 2], errors.j3_shortfall_per_move, draw.stream(3))
    shortfall = np.minimum(j3, np.abs(s[:, 2] - s[0, 2]))
    true_steps[:, 2] -= last_move * shortfall
    # (d) missed J5 steps while in tissue, accumulated
    if errors.missed_step_rate > 0 and draw.missed_seed is not None:
        rng = np.random.default_rng(draw.missed_seed)
        missed = 0
        for i in range(1, p):
            delta = int(s[i, 4] - s[i - 1, 4])
            if tissue[i] and delta > 0:
                missed += int(rng.binomial(delta, errors.missed_step_rate))
            true_steps[i, 4] -= missed
    return true_steps * model.step_size


def move_index(joint_steps) -> np.ndarray:
    """(P,) int: for each pose, how many moves of this joint began up to it (0 before the
    first). A move is a run of consecutive poses changing the joint the same way."""
    j = np.asarray(joint_steps)
    delta = np.sign(np.diff(j, prepend=j[:1]))
    prev = np.concatenate([[0], delta[:-1]])
    starts = (delta != 0) & (delta != prev)
    return np.cumsum(starts)


def _per_move(joint_steps, bounds, rng: np.random.Generator) -> np.ndarray:
    """(P,) the value of a per-move term at every pose: draw k (uniform in ``bounds``) from
    the start of move k on (draw 0 before the first move)."""
    idx = move_index(joint_steps)
    values = rng.uniform(bounds[0], bounds[1], size=int(idx[-1]) + 1 if len(idx) else 1)
    return values[idx]


def insertion_index(in_tissue) -> np.ndarray:
    """(P,) int: which insertion each pose belongs to (0 for the first entry into tissue and
    the poses before it; +1 at every later air -> tissue crossing)."""
    t = np.asarray(in_tissue, bool)
    entries = t & ~np.concatenate([[False], t[:-1]])
    return np.maximum(np.cumsum(entries) - 1, 0)


def _lowering_sign(model: RobotModel) -> float:
    """+1 when increasing θ4 lowers the tip at the home pose (pitch = θ3 − θ4), else −1."""
    q0 = np.array(model.home_q, dtype=float)
    q1 = q0.copy()
    q1[3] += model.step_size[3]
    return 1.0 if forward(q1, model)[0][2] < forward(q0, model)[0][2] else -1.0


def true_needle(
    q_true,
    scene: Scene,
    errors: RobotErrorModel,
    model: RobotModel = SUNRAM7,
    length_mm: float = 150.0,
    step_mm: float = 1.0,
    *,
    draw: ErrorDraw | None = None,
    insertion: int = 0,
) -> Needle:
    """The physical needle at the reached configuration ``q_true`` (5,), in RBF.

    FK gives the straight needle; past its entry into the scene's tissue the needle bends by
    (e): lateral offset ``deflection_mm_at_50mm · (s / 50 mm)²`` at depth s, perpendicular to
    the needle, towards ``deflection_direction_rbf``. Arc length is kept to first order.
    With ``deflection_per_insertion`` or ``deflection_azimuth_sd_deg`` the size and the
    direction (turned about the needle) are those of insertion ``insertion``, drawn from
    ``draw.stream(5, insertion)``.
    """
    tip, d = forward(np.asarray(q_true, dtype=float), model)
    straight = Needle.straight(tip, d, length_mm)
    size = errors.deflection_mm_at_50mm
    azimuth = 0.0
    if errors.deflection_per_insertion is not None or errors.deflection_azimuth_sd_deg > 0:
        rng = (draw or ErrorDraw.nominal()).stream(5, insertion)
        lo, hi = errors.deflection_per_insertion or (size, size)
        size = float(rng.uniform(lo, hi))
        azimuth = float(np.radians(rng.normal(0.0, errors.deflection_azimuth_sd_deg)))
    entry = tissue_entry_rbf(scene, straight)
    if entry is None or size == 0:
        return straight
    depth = float((tip - entry) @ d)
    g = np.asarray(errors.deflection_direction_rbf, dtype=float)
    g = g - (g @ d) * d
    if np.linalg.norm(g) < 1e-9 or depth <= 0:
        return straight
    g /= np.linalg.norm(g)
    if azimuth != 0.0:  # turned about the needle (Rodrigues, g ⟂ d)
        g = np.cos(azimuth) * g + np.sin(azimuth) * np.cross(d, g)
    s = np.linspace(0.0, depth, max(2, int(np.ceil(depth / step_mm)) + 1))
    offset = size * (s / 50.0) ** 2
    bent = entry + s[:, None] * d + offset[:, None] * g
    hub = tip - length_mm * d
    return Needle(np.concatenate([hub[None], bent]))


def estimated_calibration(
    rbf_from_pcs_true, errors: RobotErrorModel, draw: ErrorDraw, target_rbf_mm
) -> np.ndarray:
    """The calibration the system uses, (4, 4) PCS -> RBF: the truth perturbed by (f).

    The estimate maps a PCS point to RBF as the truth does, then turns it by
    ``calibration_rotation_deg`` about ``draw.calibration_axis`` through the target and moves
    it by ``calibration_error_mm`` along ``draw.calibration_direction``.
    """
    t = frames.check_transform(rbf_from_pcs_true, "rbf_from_pcs_true")
    c = np.asarray(target_rbf_mm, dtype=float)
    angle = np.radians(errors.calibration_rotation_deg)
    axis = draw.calibration_axis
    if np.linalg.norm(axis) < 1e-12 or angle == 0:
        rot = np.eye(3)
    else:
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)
    shift = errors.calibration_error_mm * draw.calibration_direction
    perturb = frames.make_transform(rot, c - rot @ c + shift)
    return perturb @ t


def error_budget(evaluate, errors: RobotErrorModel, terms=TERMS) -> list[dict]:
    """Each term's contribution to a metric: the model with only that term, and without it.

    Parameters
    ----------
    evaluate : callable(RobotErrorModel) -> dict of numbers (e.g. distance and angle).
    errors : the full model (e.g. ``RobotErrorModel.thesis()``).

    Returns
    -------
    list of rows ``{"term", "<metric> only", "<metric> without"}`` for each term, then
    ``"all"`` and ``"none"`` rows (the full model and a perfect robot).
    """
    full = evaluate(errors)
    none = evaluate(RobotErrorModel())
    rows = []
    for term in terms:
        alone, but = evaluate(errors.only(term)), evaluate(errors.without(term))
        row = {"term": term}
        for k in full:
            row[f"{k} only"] = alone[k]
            row[f"{k} without"] = but[k]
        rows.append(row)
    rows.append(
        {
            "term": "all",
            **{f"{k} only": v for k, v in full.items()},
            **{f"{k} without": none[k] for k in full},
        }
    )
    return rows
