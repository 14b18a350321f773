"""The twin's world as one spec (issue 18): everything the lab may do differently from the
twin the loop was built in, as numbers or ``[low, high]`` ranges, loadable from JSON.

``World`` is a frozen tree of four sections (``robot``, ``tissue``, ``imaging``,
``calibration``) whose keys are the JSON interface (units in the names). A numeric field is
either a number (the same in every procedure) or a ``[low, high]`` range drawn uniformly from
the procedure's own seed: once per procedure, or per move / per insertion / per frame where
the field says so (``World.draw(rng) -> Drawn`` makes the per-procedure draws and keeps the
rest as ranges for the physics to draw; ``Drawn.to_dict()`` is the JSON echo).

``World.preset("thesis")`` is today's twin exactly (``RobotErrorModel.thesis()``, the default
``RealtimeSettings``, the 10 % frame drop, the default scene, a rigid needle, a still lesion, no
air): every pinned number keeps its value. ``"ideal"`` is the thesis world with a perfect robot
(the old ``--preset ideal``); ``"lab"`` and ``"harsh"`` set every field, at plausible and at edge
ranges (each field's ``presets`` say where a value comes from). The tissue fields and the
bubbles reach the twin through ``Drawn.tissue`` (``world.tissue``, ``world.artefacts``), the
B0-dependent artefact through ``Drawn.realtime_settings``.

Fields whose physics the twin does not have yet (``FIELDS[...]["modelled"]`` False) are
accepted by the spec, but a twin built from a world where any of them is not neutral is
refused with ``NotModelledError`` (``World.require_modelled``): no world claims physics the
twin does not simulate.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from ..errors import SunramError

__all__ = [
    "WorldError",
    "NotModelledError",
    "RobotWorld",
    "TissueWorld",
    "ImagingWorld",
    "CalibrationWorld",
    "World",
    "Drawn",
    "PRESET_NAMES",
    "FIELDS",
    "world_table",
    "preset_and_world",
]


class WorldError(SunramError, ValueError):
    """A world file or value that cannot be used (names the key, what was expected, what came)."""


class NotModelledError(WorldError, NotImplementedError):
    """A world asks for physics the twin does not model yet (names the field)."""


PRESET_NAMES = ("thesis", "ideal", "lab", "harsh")
_INF = math.inf


def _f(
    default,
    doc,
    unit,
    domain,
    *,
    kind="number",
    per="procedure",
    modelled=True,
    neutral=None,
    presets=None,
):
    """A World field: metadata for validation, docs, the README table and refusals.

    domain : (low, high, low_open, high_open) for numbers; ``kind`` "number", "bool",
        "decimals" (null or an integer), "count" (an integer or an integer range).
    presets : {"lab": (value, source), "harsh": (value, source)}.
    """
    return dataclasses.field(
        default=default,
        metadata={
            "doc": doc,
            "unit": unit,
            "domain": domain,
            "kind": kind,
            "per": per,
            "modelled": modelled,
            "neutral": default if neutral is None else neutral,
            "presets": presets or {},
        },
    )


_NONNEG = (0.0, _INF, False, False)
_ANY = (-_INF, _INF, False, False)
_UNIT = (0.0, 1.0, False, False)


def _sources(lab, lab_src, harsh, harsh_src):
    return {"lab": (lab, lab_src), "harsh": (harsh, harsh_src)}


@dataclasses.dataclass(frozen=True)
class RobotWorld:
    """The robot's errors (``world.robot_error``, terms (a)-(e))."""

    j3_shortfall_steps: object = _f(
        4.927,
        "J3 stops this many steps short of its set-point, on the side it came from (c); "
        "per procedure, or per J3 move with j3_shortfall_per_move",
        "steps",
        _NONNEG,
        presets=_sources(
            (3.0, 7.0), "guess: ± 2 steps about the thesis fit (4.93)",
            (0.0, 10.0), "guess: 0 to twice the thesis fit",
        ),
    )
    j3_shortfall_per_move: bool = _f(
        False,
        "true: J3's shortfall is drawn anew from its range at every J3 move (not repeatable)",
        "-",
        None,
        kind="bool",
        presets=_sources(False, "repeatable part: one shortfall per procedure", True, "guess"),
    )
    j4_sag_steps: object = _f(
        3.0,
        "J4 sits this many steps beyond its set-point, lowering the tip (b); per procedure, "
        "or per J4 move with j4_sag_per_move",
        "steps",
        _NONNEG,
        presets=_sources(
            (2.0, 4.0), "thesis IV-E: 'three steps lower', ± 1 step guessed",
            (0.0, 6.0), "thesis IV-E: 'about six steps for J4' (calibration and navigation)",
        ),
    )
    j4_sag_per_move: bool = _f(
        False,
        "true: J4's sag is drawn anew from its range at every J4 move (not repeatable)",
        "-",
        None,
        kind="bool",
        presets=_sources(True, "random part: sag varies with the load per move (guess)", True,
                         "guess"),
    )
    zero_offset_steps_sd: object = _f(
        0.5 / math.sqrt(3.0),
        "SD of each joint's homing offset, uniform in ±√3·sd steps (a): the thesis's "
        "'between successive steps' is ±0.5 step, sd 0.2887",
        "steps",
        _NONNEG,
        presets=_sources(
            0.5 / math.sqrt(3.0), "thesis IV-E, [22]: ±0.5 step",
            1.0 / math.sqrt(3.0), "guess: ±1 step (a homing that slips one step)",
        ),
    )
    missed_step_rate: object = _f(
        0.02,
        "probability that a J5 step commanded in tissue is missed (d)",
        "1",
        _UNIT,
        presets=_sources((0.0, 0.05), "guess about the twin's 2 %", (0.0, 0.1), "guess"),
    )
    deflection_mm_at_50mm: object = _f(
        4.217,
        "lateral needle deflection 50 mm into tissue (∝ depth²) (e); a range is drawn per "
        "insertion",
        "mm",
        _NONNEG,
        per="insertion",
        presets=_sources(
            (2.5, 6.0), "guess about the thesis fit (4.22)",
            (0.0, 8.0), "guess: up to twice the thesis fit",
        ),
    )
    deflection_azimuth_sd_deg: object = _f(
        0.0,
        "SD of the deflection's direction about the needle, around gravity's: the azimuth is "
        "drawn per insertion (Gaussian, this SD)",
        "deg",
        (0.0, 180.0, False, False),
        presets=_sources(20.0, "guess", 60.0, "guess"),
    )


@dataclasses.dataclass(frozen=True)
class TissueWorld:
    """The needle-tissue interaction (``world.tissue``: bending, the lesion's motion, tracks)."""

    tip_response_in_tissue: object = _f(
        1.0,
        "fraction of an in-tissue J1-J4 change that moves the tip (the rest bends the shaft); "
        "1 is a rigid pivot. The tip goes r times the rigid pivot's way from where the needle "
        "went in; the shaft in tissue curves (offset ∝ depth²), so the frames show a curve "
        "(world.tissue)",
        "1",
        _UNIT,
        presets=_sources(
            (0.5, 0.9), "thesis IV-F: in-tissue adjustments 'led to significant bending'; "
            "the share is a guess",
            (0.2, 0.6), "guess: most of an in-tissue move goes into bending",
        ),
    )
    target_push_mm_per_10mm: object = _f(
        0.0,
        "the lesion is pushed along the needle while the tip is within 15 mm of it, this many "
        "mm per 10 mm of advance (recovers on retraction; world.tissue)",
        "mm/10 mm",
        _NONNEG,
        presets=_sources(
            (0.5, 1.5), "issue 18: a lesion that moves 1-3 mm (0.75-2.25 mm pushed by the time "
            "the tip is level with it); thesis IV: lesion movement by deformation",
            (1.5, 3.0), "guess: 2.25-4.5 mm at the lesion (REFERENCES.md: targets move)",
        ),
    )
    target_lateral_shift_mm: object = _f(
        0.0,
        "the lesion moves across the needle by up to this much during an insertion "
        "(direction per insertion; recovers on retraction; world.tissue)",
        "mm",
        _NONNEG,
        presets=_sources(
            (0.5, 1.5), "issue 18: a lesion that moves 1-3 mm (with the push); guess",
            (1.5, 3.0), "guess: the lab's top to twice it (REFERENCES.md: targets move)",
        ),
    )
    track_after_retraction: bool = _f(
        False,
        "true: an insertion leaves an air-filled track, dark in every later frame through it "
        "(the needle's radius, along its path at its deepest; world.tissue)",
        "-",
        None,
        kind="bool",
        presets=_sources(
            True, "REFERENCES.md: tracks of earlier insertions show dark in gel phantoms",
            True, "REFERENCES.md",
        ),
    )


@dataclasses.dataclass(frozen=True)
class ImagingWorld:
    """The real-time frames (``world.realtime``) and the scanner's reports."""

    snr: object = _f(
        10.0,
        "PVC signal over the per-channel Rician noise σ (``REALTIME_SNR``)",
        "1",
        (0.0, _INF, True, False),
        presets=_sources(
            (6.0, 20.0), "the segmentation study's 6 and 20 (realtime.py)",
            (4.0, 8.0), "guess: below the study's lowest 6",
        ),
    )
    drop_rate: object = _f(
        0.1,
        "probability that a real-time frame is lost",
        "1",
        (0.0, 1.0, False, True),
        presets=_sources((0.05, 0.2), "guess", (0.2, 0.4), "guess"),
    )
    latency_s: object = _f(
        (0.15, 0.35),
        "acquisition-to-delivery latency, drawn per frame (frames stay in order)",
        "s",
        _NONNEG,
        per="frame",
        presets=_sources(
            (0.15, 0.35), "realtime.py: image-based tracking latency of real-time MRI",
            (0.3, 0.8), "guess",
        ),
    )
    needle_contrast: object = _f(
        1.0,
        "darkness of the needle's susceptibility void relative to today's (0: invisible)",
        "1",
        _UNIT,
        presets=_sources((0.6, 1.0), "guess", (0.3, 0.7), "guess"),
    )
    bloom_radius_mm: object = _f(
        3.0,
        "radius of the dark ball of the artefact at the tip (0: none)",
        "mm",
        _NONNEG,
        presets=_sources((2.0, 4.0), "guess about the twin's 3 mm", (0.0, 5.0), "guess"),
    )
    bloom_offset_along_mm: object = _f(
        0.0,
        "the bloom's centre beyond the physical tip, along the needle",
        "mm",
        _ANY,
        presets=_sources(
            (-1.0, 1.0), "thesis III-5: segmentation 1.28 ± 0.61 mm from the needle",
            (-2.0, 2.0), "issue 18: a 2 mm shift",
        ),
    )
    bloom_offset_across_mm: object = _f(
        0.0,
        "the bloom's centre off the needle, across it (towards the scanner's +z, B0)",
        "mm",
        _ANY,
        presets=_sources(
            (-0.6, 0.6), "thesis III-5: the segmentation's SD 0.61 mm",
            (-1.5, 1.5), "guess",
        ),
    )
    artefact_width_b0_dependent: bool = _f(
        False,
        "true: the void's width and the bloom scale with the sine of the needle's angle to B0 "
        "(the scanner's z; today's sizes at right angles, the void never below the needle's "
        "Ø 2.1 mm; world.artefacts)",
        "-",
        None,
        kind="bool",
        presets=_sources(
            True, "REFERENCES.md: width and bloom grow with the angle between needle and B0",
            True, "REFERENCES.md",
        ),
    )
    bubbles_per_frame: object = _f(
        0,
        "dark round air bubbles in the phantom (1-4 mm, fixed in the phantom, drawn once per "
        "procedure): half on the planned needle path, so a frame through the needle cuts "
        "about this many, the rest within 15 mm of it (world.artefacts)",
        "count",
        _NONNEG,
        kind="count",
        presets=_sources(
            (0, 2), "REFERENCES.md: air bubbles show dark in gel phantoms; the count is a guess",
            (3, 6), "guess",
        ),
    )
    reported_plane_decimals: object = _f(
        None,
        "the scanner reports the slice position rounded to this many decimals of a mm "
        "(null: exact)",
        "decimals",
        (0, 6, False, False),
        kind="decimals",
        presets=_sources(2, "issue 18: a reported plane at 0.01 mm", 1, "guess"),
    )


@dataclasses.dataclass(frozen=True)
class CalibrationWorld:
    """What happens between the calibration scan and the live frames."""

    table_shift_mm: object = _f(
        0.0,
        "length of a rigid shift of the scanner frame between the calibration scan and the "
        "live frames, direction random per procedure (a range: 'up to')",
        "mm",
        _NONNEG,
        presets=_sources((0.0, 1.0), "issue 18: a table shift up to 1 mm", (0.0, 3.0), "guess"),
    )
    target_pick_sd_mm: object = _f(
        0.0,
        "SD (per axis) of the picked target about the lesion's centre",
        "mm",
        _NONNEG,
        presets=_sources(
            0.5, "guess (Table IV's picks scatter ~0.4-0.7 mm)", 1.5, "guess",
        ),
    )


_SECTIONS = {
    "robot": RobotWorld,
    "tissue": TissueWorld,
    "imaging": ImagingWorld,
    "calibration": CalibrationWorld,
}

#: every field by "section.key": its metadata (doc, unit, domain, kind, per, modelled, ...)
FIELDS = {
    f"{s}.{f.name}": dict(f.metadata) for s, cls in _SECTIONS.items()
    for f in dataclasses.fields(cls)
}


def _domain_text(meta) -> str:
    kind = meta["kind"]
    if kind == "bool":
        return "true or false"
    if kind == "decimals":
        lo, hi = meta["domain"][:2]
        return f"null or an integer in [{lo}, {hi}]"
    lo, hi, lo_open, hi_open = meta["domain"]
    if kind == "count":
        what = "an integer ≥ 0"
    elif lo == -_INF and hi == _INF:
        what = "a number"
    elif hi == _INF:
        what = f"a number {'>' if lo_open else '≥'} {lo:g}"
    else:
        what = (
            f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        )
    return f"{what} or [low, high]"


def _in_domain(v, meta) -> bool:
    lo, hi, lo_open, hi_open = meta["domain"]
    return (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _check(key: str, v, meta):
    """``v`` validated and normalised (float, (low, high) tuple, bool, int or None)."""
    kind = meta["kind"]

    def refuse():
        return WorldError(f"{key}: expected {_domain_text(meta)}, got {json.dumps(_jsonable(v))}")

    if kind == "bool":
        if not isinstance(v, bool):
            raise refuse()
        return v
    if kind == "decimals":
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not _in_domain(v, meta):
            raise refuse()
        return int(v)
    whole = kind == "count"

    def one(x):
        if not _is_number(x) or not math.isfinite(float(x)):
            raise refuse()
        if whole and float(x) != int(x):
            raise refuse()
        if not _in_domain(float(x), meta):
            raise refuse()
        return int(x) if whole else float(x)

    if isinstance(v, (list, tuple)):
        if len(v) != 2:
            raise refuse()
        lo, hi = one(v[0]), one(v[1])
        if lo > hi:
            raise WorldError(f"{key}: a range [low, high] needs low ≤ high, got [{v[0]}, {v[1]}]")
        return (lo, hi)
    return one(v)


def _jsonable(v):
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def _validated_section(name: str, cls, values: dict):
    known = {f.name: f for f in dataclasses.fields(cls)}
    if not isinstance(values, dict):
        raise WorldError(f"{name}: expected an object of keys, got {json.dumps(_jsonable(values))}")
    for k in values:
        if k not in known:
            raise WorldError(f"{name}.{k}: unknown key; known: {sorted(known)}")
    return cls(
        **{k: _check(f"{name}.{k}", v, known[k].metadata) for k, v in values.items()}
    )


def _is_range(v) -> bool:
    return isinstance(v, tuple)


@dataclasses.dataclass(frozen=True)
class World:
    """The twin's world: ``robot``, ``tissue``, ``imaging``, ``calibration`` (module docstring;
    each field's meaning, unit and domain in its section's docstring and in ``FIELDS``).

    ``World()`` is the thesis world. Build one with ``World.preset(name)`` or
    ``World.from_json(path_or_dict)`` (keys left out keep their thesis value).
    """

    robot: RobotWorld = RobotWorld()
    tissue: TissueWorld = TissueWorld()
    imaging: ImagingWorld = ImagingWorld()
    calibration: CalibrationWorld = CalibrationWorld()
    name: str = "custom"

    def __post_init__(self):
        for s, cls in _SECTIONS.items():
            section = getattr(self, s)
            if not isinstance(section, cls):
                raise WorldError(f"{s}: expected a {cls.__name__}, got {type(section).__name__}")
            for f in dataclasses.fields(cls):
                _check(f"{s}.{f.name}", getattr(section, f.name), f.metadata)

    # -------------------------------------------------------------------- construction

    @classmethod
    def preset(cls, name: str) -> World:
        """A named world: ``"thesis"`` (today's twin), ``"ideal"`` (the thesis world, a perfect
        robot), ``"lab"`` (plausible ranges), ``"harsh"`` (every modelled field at the edge of
        its plausible range). Unmodelled fields stay neutral in every preset."""
        if name not in PRESET_NAMES:
            raise WorldError(f"world preset: expected one of {list(PRESET_NAMES)}, got {name!r}")
        if name == "thesis":
            return cls(name="thesis")
        if name == "ideal":
            robot = RobotWorld(
                j3_shortfall_steps=0.0,
                j4_sag_steps=0.0,
                zero_offset_steps_sd=0.0,
                missed_step_rate=0.0,
                deflection_mm_at_50mm=0.0,
            )
            return cls(robot=robot, name="ideal")
        sections = {}
        for s, scls in _SECTIONS.items():
            values = {}
            for f in dataclasses.fields(scls):
                p = f.metadata["presets"].get(name)
                if p is not None:
                    values[f.name] = p[0]
            sections[s] = scls(**values)
        return cls(**sections, name=name)

    @classmethod
    def from_json(cls, path_or_dict) -> World:
        """A world from a JSON file (path) or an already parsed dict; refuses unknown keys,
        wrong types, low > high and values outside their domain with a message naming the key.
        ``"name"`` (optional) names the world."""
        if isinstance(path_or_dict, dict):
            data, where = path_or_dict, "world"
        else:
            p = Path(path_or_dict)
            try:
                data = json.loads(p.read_text())
            except FileNotFoundError:
                raise WorldError(f"world file {p}: not found (a preset name is one of "
                                 f"{list(PRESET_NAMES)})") from None
            except json.JSONDecodeError as err:
                raise WorldError(f"world file {p}: not JSON ({err})") from None
            where = p.stem
        if not isinstance(data, dict):
            raise WorldError(f"world: expected a JSON object of sections, got {type(data).__name__}")
        for k in data:
            if k not in _SECTIONS and k != "name":
                raise WorldError(f"{k}: unknown section; known: {list(_SECTIONS)} (and name)")
        name = data.get("name", where if where != "world" else "custom")
        if not isinstance(name, str):
            raise WorldError(f"name: expected a string, got {json.dumps(_jsonable(name))}")
        sections = {s: _validated_section(s, c, data.get(s, {})) for s, c in _SECTIONS.items()}
        return cls(**sections, name=name)

    @classmethod
    def named(cls, name_or_path) -> World:
        """A preset by name, else a world file (what ``--world NAME|FILE`` takes)."""
        if isinstance(name_or_path, World):
            return name_or_path
        if str(name_or_path) in PRESET_NAMES:
            return cls.preset(str(name_or_path))
        return cls.from_json(name_or_path)

    def to_dict(self) -> dict:
        """The JSON-ready dict (ranges as [low, high]); ``World.from_json`` reads it back."""
        out = {"name": self.name}
        for s in _SECTIONS:
            section = getattr(self, s)
            out[s] = {
                f.name: _jsonable(getattr(section, f.name)) for f in dataclasses.fields(section)
            }
        return out

    def to_json(self, path=None) -> str:
        """The world as JSON text (written to ``path`` too, when given)."""
        text = json.dumps(self.to_dict(), indent=2)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    def replace(self, **changes) -> World:
        """This world with ``"section.key": value`` changes (validated)."""
        data = self.to_dict()
        for key, v in changes.items():
            s, _, k = key.replace("__", ".").partition(".")
            if s not in _SECTIONS or k not in {f.name for f in dataclasses.fields(_SECTIONS[s])}:
                raise WorldError(f"{key}: unknown key; keys are section.key, e.g. imaging.snr")
            data[s][k] = _jsonable(v)
        return World.from_json(data)

    # -------------------------------------------------------------------- physics

    def unmodelled(self) -> list[str]:
        """The keys of fields the twin does not model that are not at their neutral value."""
        out = []
        for s, cls in _SECTIONS.items():
            for f in dataclasses.fields(cls):
                if not f.metadata["modelled"]:
                    v = getattr(getattr(self, s), f.name)
                    if v != f.metadata["neutral"] and v != (f.metadata["neutral"],) * 2:
                        out.append(f"{s}.{f.name}")
        return out

    def require_modelled(self) -> World:
        """This world, or ``NotModelledError`` naming every field the twin cannot simulate."""
        bad = self.unmodelled()
        if bad:
            values = ", ".join(f"{k} = {json.dumps(_jsonable(self._get(k)))}" for k in bad)
            neutral = ", ".join(f"{k}: {json.dumps(FIELDS[k]['neutral'])}" for k in bad)
            raise NotModelledError(
                f"world {self.name!r}: {values}: not modelled yet in the twin; set {neutral} "
                "(the neutral value) to run it"
            )
        return self

    def _get(self, key: str):
        s, k = key.split(".")
        return getattr(getattr(self, s), k)

    def draw(self, rng: np.random.Generator) -> Drawn:
        """The concrete values of one procedure: every per-procedure range drawn uniformly
        from ``rng`` (in the fixed order of the fields), the table shift's direction and the
        target pick's scatter; per-move, per-insertion and per-frame ranges are kept for the
        physics to draw. Numbers draw nothing."""
        self.require_modelled()
        sections = {}
        for s, cls in _SECTIONS.items():
            section = getattr(self, s)
            values = {}
            for f in dataclasses.fields(cls):
                v = getattr(section, f.name)
                per = f.metadata["per"]
                if s == "robot" and f.name == "j3_shortfall_steps" and section.j3_shortfall_per_move:
                    per = "move"
                if s == "robot" and f.name == "j4_sag_steps" and section.j4_sag_per_move:
                    per = "move"
                if _is_range(v) and per == "procedure":
                    lo, hi = v
                    v = int(rng.integers(lo, hi + 1)) if f.metadata["kind"] == "count" else float(
                        rng.uniform(lo, hi)
                    )
                values[f.name] = v
            sections[s] = cls(**values)
        drawn = World(**sections, name=self.name)
        shift = np.zeros(3)
        if drawn.calibration.table_shift_mm > 0:
            u = rng.standard_normal(3)
            shift = drawn.calibration.table_shift_mm * u / np.linalg.norm(u)
        pick = np.zeros(3)
        if drawn.calibration.target_pick_sd_mm > 0:
            pick = rng.normal(0.0, drawn.calibration.target_pick_sd_mm, 3)
        return Drawn(drawn, shift, pick)


@dataclasses.dataclass(frozen=True, eq=False)
class Drawn:
    """One procedure's concrete world (``World.draw``).

    Attributes
    ----------
    world : the ``World`` with every per-procedure range replaced by its drawn value
        (per-move, per-insertion and per-frame fields keep their range).
    table_shift_pcs_mm : (3,) the scanner frame's shift between calibration and live frames
        (PCS mm): a point of the phantom at PCS p in the calibration scan is at p + shift in
        the live frames.
    target_pick_offset_pcs_mm : (3,) the picked target minus the lesion's centre, PCS mm.
    """

    world: World
    table_shift_pcs_mm: np.ndarray
    target_pick_offset_pcs_mm: np.ndarray

    def to_dict(self) -> dict:
        """The drawn values for the JSON echo (``simulate --json``'s ``"drawn"``)."""
        d = self.world.to_dict()
        d.pop("name")
        d["calibration"]["table_shift_pcs_mm"] = self.table_shift_pcs_mm.tolist()
        d["calibration"]["target_pick_offset_pcs_mm"] = self.target_pick_offset_pcs_mm.tolist()
        return d

    def robot_errors(self, calibration_from=None):
        """The ``RobotErrorModel`` of this draw. The calibration term (f) is not a World
        field: it is taken from ``calibration_from`` (default: the thesis's 0.47 mm, 0.2°)."""
        from .robot_error import RobotErrorModel

        r = self.world.robot
        base = RobotErrorModel.thesis() if calibration_from is None else calibration_from
        kw = {
            "zero_offset_steps": r.zero_offset_steps_sd * math.sqrt(3.0),
            "missed_step_rate": r.missed_step_rate,
            "calibration_error_mm": base.calibration_error_mm,
            "calibration_rotation_deg": base.calibration_rotation_deg,
            "deflection_azimuth_sd_deg": r.deflection_azimuth_sd_deg,
        }
        if _is_range(r.j3_shortfall_steps):
            kw["j3_shortfall_steps"] = r.j3_shortfall_steps[1]
            kw["j3_shortfall_per_move"] = r.j3_shortfall_steps
        else:
            kw["j3_shortfall_steps"] = r.j3_shortfall_steps
        if _is_range(r.j4_sag_steps):
            kw["j4_sag_steps"] = r.j4_sag_steps[1]
            kw["j4_sag_per_move"] = r.j4_sag_steps
        else:
            kw["j4_sag_steps"] = r.j4_sag_steps
        if _is_range(r.deflection_mm_at_50mm):
            kw["deflection_mm_at_50mm"] = r.deflection_mm_at_50mm[1]
            kw["deflection_per_insertion"] = r.deflection_mm_at_50mm
        else:
            kw["deflection_mm_at_50mm"] = r.deflection_mm_at_50mm
        return dataclasses.replace(base, **kw)

    def realtime_settings(self, base=None):
        """The ``RealtimeSettings`` of this draw (SNR, the artefact, the latency)."""
        from .realtime import NeedleArtefact, RealtimeSequence, RealtimeSettings

        im = self.world.imaging
        base = RealtimeSettings() if base is None else base
        lat = im.latency_s if _is_range(im.latency_s) else (im.latency_s, im.latency_s)
        art = base.artefact
        changes = {}
        if im.bloom_radius_mm != art.bloom_radius_mm:
            changes["bloom_radius_mm"] = im.bloom_radius_mm
        if im.needle_contrast != 1.0:
            changes["contrast"] = im.needle_contrast
        if (im.bloom_offset_along_mm, im.bloom_offset_across_mm) != (0.0, 0.0):
            changes["bloom_offset_mm"] = (im.bloom_offset_along_mm, im.bloom_offset_across_mm)
        if im.artefact_width_b0_dependent:
            changes["b0_dependent"] = True
        seq = base.sequence
        if (seq.latency_min_s, seq.latency_max_s) != lat:
            seq = RealtimeSequence(seq.frame_interval_s, lat[0], lat[1])
        artefact = dataclasses.replace(art, **changes) if changes else art
        snr = base.snr if im.snr == RealtimeSettings().snr else im.snr
        if artefact is art and seq is base.sequence and snr == base.snr:
            return base
        assert isinstance(artefact, NeedleArtefact)
        return dataclasses.replace(base, snr=snr, artefact=artefact, sequence=seq)

    def tissue(self, scene, seed, path_rbf=None):
        """The ``world.tissue.Tissue`` of this draw (bending, the lesion's motion, tracks and
        the bubbles, drawn from ``seed`` about the planned ``path_rbf`` = (entry, target) RBF),
        or None in a world where all of it is neutral (today's twin)."""
        from .tissue import tissue_from_world

        return tissue_from_world(self.world, scene, seed, path_rbf)

    @property
    def drop_rate(self) -> float:
        return float(self.world.imaging.drop_rate)

    @property
    def reported_plane_decimals(self) -> int | None:
        return self.world.imaging.reported_plane_decimals

    def live_rbf_from_pcs(self, rbf_from_pcs):
        """(4, 4) PCS -> RBF of the live frames: the calibration scan's, the phantom (with the
        robot on its table) shifted by ``table_shift_pcs_mm`` in the scanner."""
        t = np.asarray(rbf_from_pcs, float)
        if not np.any(self.table_shift_pcs_mm):
            return t
        back = np.eye(4)
        back[:3, 3] = -self.table_shift_pcs_mm
        return t @ back

    def picked_target_pcs(self, lesion_pcs_mm) -> np.ndarray:
        """(3,) the target picked in the scan for a lesion at ``lesion_pcs_mm`` (PCS mm)."""
        c = np.asarray(lesion_pcs_mm, float)
        return c + self.target_pick_offset_pcs_mm if np.any(self.target_pick_offset_pcs_mm) else c


def preset_and_world(name_or_path) -> tuple[str, World | None]:
    """What ``--world NAME|FILE`` (or its alias ``--preset``) runs: ``("thesis" | "ideal",
    None)`` for those two (today's code path, bit for bit), else ``("thesis", world)`` (the
    world sets every modelled field; the calibration term (f) stays the thesis's)."""
    if str(name_or_path) in ("thesis", "ideal"):
        return str(name_or_path), None
    return "thesis", World.named(name_or_path).require_modelled()


def _fmt(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, tuple):
        return f"[{_fmt(v[0])}, {_fmt(v[1])}]"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def world_table() -> str:
    """The README's table of every field: meaning, unit, domain and the presets' values with
    where each lab/harsh value comes from; unmodelled fields say so."""
    worlds = {n: World.preset(n) for n in ("thesis", "lab", "harsh")}
    lines = [
        "| key | meaning | unit | domain | thesis | lab | harsh |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, meta in FIELDS.items():
        cells = []
        for n, w in worlds.items():
            v = _fmt(w._get(key))
            src = meta["presets"].get(n)
            if n != "thesis" and not meta["modelled"]:
                v = f"{v} — **missing: not modelled yet** (refused unless {_fmt(meta['neutral'])})"
            elif src is not None:
                v = f"{v} ({src[1]})"
            cells.append(v)
        per = "" if meta["per"] == "procedure" else f" (per {meta['per']})"
        doc = meta["doc"].replace("|", "/") + per
        lines.append(
            f"| `{key}` | {doc} | {meta['unit']} | {_domain_text(meta)} | "
            + " | ".join(cells)
            + " |"
        )
    return "\n".join(lines)
