"""The needle in tissue (issue 18's ``tissue`` fields): bending under in-tissue moves, the lesion
pushed and shifted by the insertion, and the air tracks insertions leave behind.

The thesis names each: "adjustments of the needle whilst inside tissue led to significant
bending of the needle" (IV-F); segmentation during insertion could deal "with movement of the
lesion due to deformation and compression of the breast" (IV, last paragraphs); and in gel
phantoms the tracks of earlier insertions show dark (REFERENCES.md). ``Tissue`` holds one
procedure's values and computes, all deterministic for its ``seed``:

**Bending** (``tip_response`` r, world field ``tissue.tip_response_in_tissue``). While the tip is
in tissue (one insertion: a run of ticks whose nominal tip is in the phantom,
``world.execution.in_tissue_history``), a change of J1-J4 moves the tip by r times what the
rigid pivot would: with ``q_a`` the reached J1-J4 just before the needle went in and the current
J5, the tip is ``FK(q_a) + r · (FK(q) − FK(q_a))``. The rest bends the shaft: the hub stays where
the robot holds it, the part in tissue gets the offset ``(r − 1)(FK(q) − FK(q_a)) · (s/depth)²``
at depth s past the entry (a cantilever's shape, tangent at the entry, on top of the error
model's deflection (e)), so the frames render a curved void and the true tip is where the bent
needle ends. r = 1 is today's rigid pivot (the needle unchanged, bit for bit).

**The lesion** (``push_mm_per_10mm``, ``lateral_shift_mm``, world fields
``tissue.target_push_mm_per_10mm``, ``tissue.target_lateral_shift_mm``). A lesion's position is
a function of the needle *now* (so it recovers elastically when the needle retracts): with the
advance ``a`` of the tip inside the ``zone_mm`` (15 mm) ball about the lesion's rest centre along
the needle (the chord of the needle's line in that ball up to the tip, limited to the depth in
tissue), the lesion moves ``push · a / 10`` along the needle and ``lateral · min(a / h, 1)``
across it (h the chord's half-length: the whole shift once the tip is level with the lesion),
in a direction perpendicular to the needle drawn per insertion from ``seed``. First order: the
zone is about the rest centre. ``lesion_centres`` gives the centres for a needle; ``lesions_at``
along a robot's history (the truth of ``final_tip_error_mm``), and ``frame_world`` the scene a
frame is rendered from (its lesions drawn where they are then).

**Tracks** (``tracks``, world field ``tissue.track_after_retraction``). Each insertion leaves an
air-filled track along the needle's path in tissue at its deepest point; from the moment the
needle has left that insertion (retracted out of tissue, or a later insertion), every frame
through it shows it dark (``world.artefacts.Air``, radius the needle's).

The robot's history is read duck-typed (the world knows no device): an object with
``tick_steps`` (T, 5), ``tick_times_s`` (T,), ``reached_q()`` (T, 5), ``scene``, ``model``,
``needle_at(t)`` and optionally ``tissue_signal`` (``twin.devices.SimulatedRobot``: every 10 Hz
tick). The wire twin's board keeps only the set-points it reached: ``Tissue.on_board`` reads
those (``SetpointHistory``) and gives the needle, the frame's scene and its air at once.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..hardware.controller import home_residual_q
from ..robot.kinematics import forward
from ..robot.model import SUNRAM7
from .artefacts import NEEDLE_RADIUS_MM, Air, Bubbles
from .execution import TISSUE_SIGNAL, in_tissue_history, reached_history
from .realtime import Needle, tissue_entry_rbf
from .robot_error import insertion_index, true_needle
from .scene import Lesions, Scene

__all__ = ["PUSH_ZONE_MM", "Tissue", "SetpointHistory", "bent_needle", "tissue_from_world"]

#: the lesion is pushed while the tip is within this distance of it, mm (issue 18)
PUSH_ZONE_MM = 15.0


def bent_needle(needle: Needle, delta_tip_mm, entry_rbf_mm, direction_rbf, step_mm=1.0) -> Needle:
    """``needle`` with its part past ``entry_rbf_mm`` (along ``direction_rbf``) bent so that its
    tip moves by ``delta_tip_mm`` (3,): offset ``delta · (s / depth)²`` at depth s. A straight
    two-point needle is sampled every ``step_mm`` in tissue first."""
    d = np.asarray(direction_rbf, float)
    entry = np.asarray(entry_rbf_mm, float)
    pts = needle.points_rbf_mm
    s = (pts - entry) @ d
    depth = float(s[-1])
    if depth <= 0:
        return needle
    if len(pts) == 2:
        ss = np.linspace(0.0, depth, max(2, int(np.ceil(depth / step_mm)) + 1))
        pts = np.vstack([pts[:1], entry + ss[:, None] * d])
        s = np.r_[s[0], ss]
    w = np.clip(s / depth, 0.0, 1.0) ** 2
    return Needle(pts + w[:, None] * np.asarray(delta_tip_mm, float))


def _perpendicular_basis(d):
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(d, e1)


@dataclasses.dataclass(frozen=True, eq=False)
class Tissue:
    """One procedure's needle-tissue physics and air (module docstring).

    Attributes
    ----------
    tip_response : r, the share of an in-tissue J1-J4 change the tip follows (1: rigid).
    push_mm_per_10mm : the lesion's push along the needle per 10 mm of advance in the zone.
    lateral_shift_mm : the lesion's largest shift across the needle in an insertion.
    tracks : insertions leave air tracks.
    bubbles : ``world.artefacts.Bubbles`` fixed in the phantom.
    seed : the per-insertion directions of the lateral shift.
    zone_mm : the push zone's radius (``PUSH_ZONE_MM``).
    track_radius_mm : a track's radius (the needle's).
    """

    tip_response: float = 1.0
    push_mm_per_10mm: float = 0.0
    lateral_shift_mm: float = 0.0
    tracks: bool = False
    bubbles: Bubbles = Bubbles()
    seed: int = 0
    zone_mm: float = PUSH_ZONE_MM
    track_radius_mm: float = NEEDLE_RADIUS_MM

    def __post_init__(self):
        if not 0.0 <= self.tip_response <= 1.0:
            raise ValueError(f"tip_response: expected a number in [0, 1], got {self.tip_response}")
        if self.push_mm_per_10mm < 0 or self.lateral_shift_mm < 0:
            raise ValueError("push_mm_per_10mm, lateral_shift_mm: expected numbers ≥ 0")
        object.__setattr__(self, "_cache", {})

    @property
    def moves_lesions(self) -> bool:
        return self.push_mm_per_10mm > 0 or self.lateral_shift_mm > 0

    @property
    def neutral(self) -> bool:
        """True when it changes nothing (a rigid needle, a still lesion, no air)."""
        return self.tip_response == 1.0 and not self.moves_lesions and not self.tracks and not len(
            self.bubbles
        )

    # ------------------------------------------------------------------ pure physics

    def lateral_direction(self, insertion: int, direction_rbf) -> np.ndarray:
        """(3,) unit, perpendicular to ``direction_rbf``: the lateral shift's direction in
        insertion ``insertion`` (its angle about the needle drawn from ``[seed, 31, k]``)."""
        phi = np.random.default_rng([int(self.seed), 31, int(insertion)]).uniform(0.0, 2 * np.pi)
        e1, e2 = _perpendicular_basis(np.asarray(direction_rbf, float))
        return np.cos(phi) * e1 + np.sin(phi) * e2

    def lesion_centres(self, scene: Scene, needle: Needle | None, insertion: int = 0) -> np.ndarray:
        """(L, 3) RBF mm: the scene's lesion centres with ``needle`` where it is (module
        docstring); their rest centres when the needle is out of tissue or nothing moves."""
        rest = np.asarray(scene.lesions.centres_rbf_mm, float)
        if needle is None or not self.moves_lesions or not len(rest):
            return rest.copy()
        entry = tissue_entry_rbf(scene, needle)
        if entry is None:
            return rest.copy()
        tip, d = needle.tip_rbf_mm, needle.tip_direction_rbf
        depth = max(float((tip - entry) @ d), 0.0)
        out = rest.copy()
        lateral = None
        for i, c in enumerate(rest):
            rel = c - tip
            a = float(rel @ d)
            rho2 = float(rel @ rel) - a * a
            if rho2 >= self.zone_mm**2:
                continue
            half = float(np.sqrt(self.zone_mm**2 - rho2))
            adv = min(float(np.clip(half - a, 0.0, 2 * half)), depth)
            if adv <= 0:
                continue
            move = self.push_mm_per_10mm * adv / 10.0 * d
            if self.lateral_shift_mm > 0:
                if lateral is None:
                    lateral = self.lateral_direction(insertion, d)
                move = move + self.lateral_shift_mm * min(adv / half, 1.0) * lateral
            out[i] = c + move
        return out

    def scene_with_lesions(self, scene: Scene, centres) -> Scene:
        """``scene`` with its lesions at ``centres`` (L, 3)."""
        les = scene.lesions
        return scene.replace(lesions=Lesions(centres, les.radii_mm, les.signals))

    # ------------------------------------------------------------------ along a history

    def _history(self, robot):
        ticks = robot.tick_steps
        key = ("history", len(ticks), int(ticks[-1].sum()), float(robot.tick_times_s[-1]))
        h = self._cache.get("history")
        if h is not None and h[0] == key:
            return h[1]
        signal = getattr(robot, "tissue_signal", TISSUE_SIGNAL)
        in_tissue = in_tissue_history(ticks, robot.scene, robot.model, signal)
        ins = insertion_index(in_tissue)
        # the tick each insertion's run in tissue began at (for every tick in tissue)
        starts = np.flatnonzero(in_tissue & ~np.r_[False, in_tissue[:-1]])
        run_start = np.full(len(ticks), -1)
        for s in starts:
            e = s
            while e < len(ticks) and in_tissue[e]:
                e += 1
            run_start[s:e] = s
        hist = {"in_tissue": in_tissue, "insertion": ins, "run_start": run_start,
                "times": robot.tick_times_s, "q": robot.reached_q()}
        self._cache["history"] = (key, hist)
        return hist

    def _tick(self, hist, t_s) -> int:
        return max(int(np.searchsorted(hist["times"], t_s, side="right")) - 1, 0)

    def needle_at(self, robot, t_s: float, needle: Needle) -> Needle:
        """The physical needle at ``t_s`` from the rigid one (``needle``, the robot's error
        model's): bent by the J1-J4 changes since the needle went into tissue."""
        if self.tip_response == 1.0:
            return needle
        hist = self._history(robot)
        i = self._tick(hist, t_s)
        j = int(hist["run_start"][i])
        if j < 0:
            return needle
        q = hist["q"][i]
        qa = np.r_[hist["q"][max(j - 1, 0)][:4], q[4]]
        key = ("bend", tuple(q), tuple(qa))
        if key in self._cache:
            return self._cache[key]
        tip, d = forward(q, robot.model)
        tip_a = forward(qa, robot.model)[0]
        delta = (self.tip_response - 1.0) * (tip - tip_a)
        out = needle
        if np.linalg.norm(delta) > 1e-12:
            entry = tissue_entry_rbf(robot.scene, Needle.straight(tip, d))
            if entry is not None:
                out = bent_needle(needle, delta, entry, d)
        if len(self._cache) > 4096:
            self._cache.clear()
        self._cache[key] = out
        return out

    def insertion_at(self, robot, t_s: float) -> int:
        hist = self._history(robot)
        return int(hist["insertion"][self._tick(hist, t_s)])

    def lesions_at(self, robot, t_s: float, needle: Needle | None = None) -> np.ndarray:
        """(L, 3) RBF mm: where the scene's lesions are at ``t_s`` (the needle then, or
        ``needle`` when given)."""
        if not self.moves_lesions:
            return np.asarray(robot.scene.lesions.centres_rbf_mm, float).copy()
        needle = robot.needle_at(t_s) if needle is None else needle
        return self.lesion_centres(robot.scene, needle, self.insertion_at(robot, t_s))

    def tracks_at(self, robot, t_s: float) -> tuple:
        """The tracks (polylines from the entry to the deepest tip, RBF) of the insertions the
        needle has left by ``t_s``."""
        if not self.tracks:
            return ()
        hist = self._history(robot)
        i = self._tick(hist, t_s)
        tis, ins = hist["in_tissue"][: i + 1], hist["insertion"][: i + 1]
        out = []
        for k in np.unique(ins[tis]):
            if tis[-1] and ins[-1] == k:
                continue  # the needle is still in this one
            ticks = np.flatnonzero(tis & (ins == k))
            deepest = int(ticks[np.argmax(hist["q"][ticks, 4])])
            key = ("track", int(k), deepest)
            if key not in self._cache:
                self._cache[key] = self._track(robot, hist["times"][deepest])
            if self._cache[key] is not None:
                out.append(self._cache[key])
        return tuple(out)

    def _track(self, robot, t_s):
        needle = robot.needle_at(t_s)
        entry = tissue_entry_rbf(robot.scene, needle)
        if entry is None:
            return None
        pts = needle.points_rbf_mm
        d = needle.tip_direction_rbf
        past = pts[(pts - entry) @ d > 1e-6]
        return np.vstack([entry[None], past]) if len(past) else None

    def frame_world(self, robot, t_s: float, needle: Needle | None):
        """``(scene, air)`` a frame acquired at ``t_s`` with ``needle`` is rendered from: the
        lesions where they are then, the bubbles and the tracks left so far (air None when
        there is none)."""
        scene = robot.scene
        if self.moves_lesions and needle is not None:
            ins = self.insertion_at(robot, t_s)
            scene = self.scene_with_lesions(scene, self.lesion_centres(scene, needle, ins))
        air = Air(self.bubbles, self.tracks_at(robot, t_s), self.track_radius_mm)
        return scene, (air if air else None)

    def on_board(self, setpoints, errors, draw, scene: Scene, model=SUNRAM7):
        """``(needle, scene, air)`` now, for the wire twin's board after the set-points it
        reached (P, 5) (``SetpointHistory``: as ``twin.board.board_reached_q``): the physical
        needle (bent), the scene with the lesions where they are, and the frame's air."""
        h = SetpointHistory(self, setpoints, scene, errors, draw, model)
        t = float(len(h.tick_steps) - 1)
        needle = h.needle_at(t)
        return (needle, *self.frame_world(h, t, needle))


class SetpointHistory:
    """A history of set-points reached as ``Tissue`` reads a robot's: set-point i is tick i at
    time i s; in tissue where the nominal tip's signal is above ``tissue_signal`` (the board's
    rule: ``world.execution.TISSUE_SIGNAL``, as in process), reached through the error model plus the zero convention's home residual
    (``hardware.controller.home_residual_q``), as the wire twin's board does."""

    def __init__(self, tissue: Tissue, setpoints, scene: Scene, errors, draw, model=SUNRAM7,
                 tissue_signal: float = TISSUE_SIGNAL):
        self.tissue, self.scene, self.errors, self.draw, self.model = (
            tissue, scene, errors, draw, model)
        self.tissue_signal = float(tissue_signal)
        self.tick_steps = np.asarray(setpoints, dtype=np.int64).reshape(-1, 5)
        self.tick_times_s = np.arange(len(self.tick_steps), dtype=float)
        self._q = reached_history(self.tick_steps, scene, errors, draw, model, self.tissue_signal)
        self._q = self._q + home_residual_q(model)
        self._insertion = insertion_index(
            in_tissue_history(self.tick_steps, scene, model, self.tissue_signal))

    def reached_q(self) -> np.ndarray:
        return self._q

    def needle_at(self, t_s: float) -> Needle:
        i = int(np.clip(np.floor(t_s), 0, len(self._q) - 1))
        rigid = true_needle(self._q[i], self.scene, self.errors, self.model, draw=self.draw,
                            insertion=int(self._insertion[i]))
        return self.tissue.needle_at(self, float(i), rigid)


def tissue_from_world(world, scene: Scene, seed: int, path_rbf=None) -> Tissue | None:
    """The ``Tissue`` of a drawn ``World`` (``spec.Drawn.tissue``): its tissue fields and its
    bubbles (``imaging.bubbles_per_frame``, drawn from ``seed`` about ``path_rbf``); None when
    it is neutral (today's twin)."""
    from .artefacts import draw_bubbles

    t, im = world.tissue, world.imaging
    bubbles = draw_bubbles(np.random.default_rng([int(seed), 41]), scene,
                           int(im.bubbles_per_frame), path_rbf)
    tissue = Tissue(
        tip_response=float(t.tip_response_in_tissue),
        push_mm_per_10mm=float(t.target_push_mm_per_10mm),
        lateral_shift_mm=float(t.target_lateral_shift_mm),
        tracks=bool(t.track_after_retraction),
        bubbles=bubbles,
        seed=int(seed),
    )
    return None if tissue.neutral else tissue
