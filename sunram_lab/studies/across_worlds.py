"""The closed loop across worlds (issues 18-19): the same procedures in the ``thesis``, ``lab``
and ``harsh`` worlds, open and closed, against issue 19's targets; and what each part of the loop
contributes (one ``LoopPolicy`` field changed at a time).

The seeds are stated and split: the loop was tuned on seeds below 2000 (the tests pin seeds
0-19 of the thesis world; the loop's engineers tuned on 1000-1019) and on 4000-4099 (the
artefact calibration, ``closed_loop.calibrate_finder``, in the thesis and lab worlds); the
numbers reported here come from ``REPORT_SEED`` on (5000, 5001, ...), which no one tuned on.

A *success* is a procedure that is verified at the target (``outcome ==
"at_target_verified"``) *and* whose true tip is within 1.5 mm of the lesion where the lesion is
at that moment; an unverified procedure never counts (``closed_loop.summary``). A *false
verification* is a verified procedure whose true tip is more than 2 mm off: the one number that
must be zero in every world.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from .. import thesis
from ..feedback.policy import unverified_cause
from ..report import Comparison
from ..world.spec import World
from .closed_loop import ProcedureSettings, run_shared, run_variants, summary

__all__ = [
    "REPORT_SEED",
    "WORLDS",
    "TARGETS",
    "AT_MOST",
    "AT_MOST_IN",
    "is_upper_bound",
    "unseen_needle_world",
    "ABLATIONS",
    "AcrossWorldsSettings",
    "run_worlds",
    "world_table",
    "against_targets",
    "shortfalls",
    "unverified_reasons",
    "run_ablation",
    "ablation_table",
    "FIELD_GROUPS",
    "world_without",
    "run_attribution",
    "first_seeds",
    "attribution_table",
    "world_comparisons",
    "path_error_comparisons",
]

#: the first seed of the reported procedures (the loop was tuned below 2000 and on 4000-4099)
REPORT_SEED = 5000
WORLDS = ("thesis", "lab", "harsh")

#: issue 19's targets per world: the closed loop's median and 95th percentile of the true tip
#: error (mm), the verified share (0-1) and the false verifications (a count); None: report only
TARGETS = {
    "thesis": {"median_mm": 0.6, "p95_mm": 1.2, "verified_share": 0.99, "false_verified": 0},
    "lab": {"median_mm": 1.0, "p95_mm": 2.0, "verified_share": 0.95, "false_verified": 0},
    "harsh": {"median_mm": None, "p95_mm": None, "verified_share": None, "false_verified": 0},
    # the thesis world with a needle the scanner cannot see: nothing may be verified
    "needle unseen": {"median_mm": None, "p95_mm": None, "verified_share": 0.0,
                      "false_verified": 0},
}  # fmt: skip

#: targets that are upper bounds (the measured value at most the target); the rest of the
#: verified shares are lower bounds
AT_MOST = ("median_mm", "p95_mm", "false_verified")
AT_MOST_IN = {"needle unseen": ("verified_share",)}


def is_upper_bound(world: str, key: str) -> bool:
    """Whether ``TARGETS[world][key]`` bounds the measured value from above (``AT_MOST``, and
    ``AT_MOST_IN`` for that world); else from below."""
    return key in AT_MOST or key in AT_MOST_IN.get(world, ())


def unseen_needle_world() -> World:
    """Issue 19's last row: the ``thesis`` world with ``imaging.needle_contrast: 0`` (the needle
    leaves no void and no bloom in any frame), named ``"needle unseen"``; the loop must never
    end verified there."""
    w = World.preset("thesis").replace(**{"imaging.needle_contrast": 0.0})
    return dataclasses.replace(w, name="needle unseen")


#: the loop with one part taken out at a time (``LoopPolicy`` fields)
ABLATIONS = {
    "as built": {},
    "no one-sided approach": {"approach_overshoot_steps": 0},
    "slice nearest sagittal": {"plane_orientation": "scanner"},
    "no in-tissue corrections": {"max_final_adjustments": 0},
    "no cross slice": {"cross_plane": False},
    "one frame at the target": {"final_frames": 1},
    "early re-insertion at 3 mm": {"early_reinsert_tolerance_mm": 3.0},
    "unverified tip held, not re-inserted": {"reinsert_unverified": False},
}


@dataclasses.dataclass(frozen=True)
class AcrossWorldsSettings:
    """The experiment's settings.

    Attributes
    ----------
    worlds : world names or ``World`` objects.
    procedures : procedures per world and loop (seeds ``first_seed`` on).
    first_seed : the first reported seed (``REPORT_SEED``: not tuned on).
    ablation_procedures : procedures per ablated loop (thesis world, the same seeds).
    procedure : the rest of each procedure's settings (its ``world`` is replaced per world):
        by default the loop as built for worlds it was not tuned in, the needle finder
        (``segmenter="finder"``) and the lesion followed in the frames (``track_lesion``), and
        a lesion drawn anew for every procedure (``lesions="drawn"``: 200 procedures meet 200
        lesions, not the phantom's three).
    """

    worlds: tuple = WORLDS
    procedures: int = 200
    first_seed: int = REPORT_SEED
    ablation_procedures: int = 20
    procedure: ProcedureSettings = ProcedureSettings(
        segmenter="finder", artefact_calibration=True, track_lesion=True, lesions="drawn"
    )

    @property
    def seeds(self) -> range:
        return range(self.first_seed, self.first_seed + self.procedures)


def _name(world) -> str:
    return world if isinstance(world, str) else world.name


def run_worlds(
    settings: AcrossWorldsSettings = AcrossWorldsSettings(),  # noqa: B008 (frozen)
    loops=("open", "closed"),
    executor=None,
) -> pd.DataFrame:
    """Every world and loop over ``settings.seeds``: ``run_procedures``' rows with a ``world``
    column (the same seeds in every world and loop). ``loops``: every world's, or a dict world
    name -> loops (``closed_loop.run_shared``: the unseen needle's world, say, closed only,
    beside the others so it shares their scans)."""
    runs = {_name(w): dataclasses.replace(settings.procedure, world=w) for w in settings.worlds}
    if len(runs) < len(settings.worlds):
        names = [_name(w) for w in settings.worlds]
        raise ValueError(f"worlds: expected distinct names, got {names}")
    loops = loops if isinstance(loops, dict) else tuple(loops)
    # one task a seed: its worlds share the scan and its calibration, its loops the plan too
    return run_shared(settings.seeds, runs, loops, column="world", executor=executor)


def _distinct_lesions(t: pd.DataFrame) -> int:
    """How many different lesions the procedures met (by centre, to 0.1 mm, and radius)."""
    if "lesion_centre_rbf_mm" not in t:
        return int(t["lesion"].nunique())
    keys = {
        (*np.round(c, 1), round(float(r), 1))
        for c, r in zip(t["lesion_centre_rbf_mm"], t["lesion_radius_mm"], strict=True)
    }
    return len(keys)


def _uncalibrated_share(segmentation: pd.Series) -> float:
    """The share of procedures whose needle calibration read none of its frames (the rows'
    ``segmentation["artefact_calibrated"]`` False); NaN where no row says (the open loop, a
    segmenter with no calibration)."""
    said = [d["artefact_calibrated"] for d in segmentation if isinstance(d, dict) and d]
    return float(np.mean([not ok for ok in said])) if said else float("nan")


def world_table(table: pd.DataFrame) -> pd.DataFrame:
    """Per world and loop: procedures, distinct lesions, median / p95 / largest true tip error,
    verified share, success share (verified and under 1.5 mm), false verifications, re-insertions
    per procedure; the lesion's movement (mean, mm) where the world moves it; and the share of
    procedures whose needle calibration read none of its frames (``needle_uncalibrated_share``:
    a session refuses to go on then, before the needle moves; the study runs the loop
    uncalibrated, ``closed_loop.calibrate_finder``)."""
    rows = []
    for (world, loop), t in table.groupby(["world", "loop"], sort=False):
        s = summary(t)
        row = {
            "world": world,
            "loop": loop,
            "procedures": len(t),
            "lesions": _distinct_lesions(t),
            "median_mm": s["median_mm"],
            "p95_mm": s["p95_mm"],
            "max_mm": s["max_mm"],
            "verified_share": s["verified_share"],
            "success_share": s["success_share"],
            "false_verified": s["false_verified"],
            "reinsertions_mean": float(t["reinsertions"].mean()),
        }
        if "lesion_moved_mm" in t:
            row["lesion_moved_mm"] = float(np.nanmean(t["lesion_moved_mm"].to_numpy(float)))
        if "segmentation" in t:
            row["needle_uncalibrated_share"] = _uncalibrated_share(t["segmentation"])
        rows.append(row)
    return pd.DataFrame(rows).set_index(["world", "loop"])


def against_targets(worlds: pd.DataFrame) -> pd.DataFrame:
    """Issue 19's targets beside the closed loop's numbers (``world_table``), one row per world
    and target: ``target``, ``measured``, ``met`` (None where the target is report-only)."""
    rows = []
    for world, targets in TARGETS.items():
        if (world, "closed") not in worlds.index:
            continue
        got = worlds.loc[(world, "closed")]
        for key, target in targets.items():
            measured = float(got[key])
            if target is None:
                met = None
            else:
                met = bool(measured <= target if is_upper_bound(world, key) else measured >= target)
            rows.append(
                {
                    "world": world,
                    "quantity": key,
                    "target": target,
                    "measured": measured,
                    "met": met,
                }
            )
    return pd.DataFrame(rows)


def shortfalls(targets: pd.DataFrame) -> list:
    """One line per row of ``against_targets``: the measured value against its target, "met"
    or "MISSED" (or "reported; no target")."""
    lines = []
    for r in targets.itertuples():
        if r.met is None:
            lines.append(f"{r.world}: {r.quantity} = {r.measured:.3g} (reported; no target)")
        else:
            verdict = "met" if r.met else "MISSED"
            lines.append(
                f"{r.world}: {r.quantity} = {r.measured:.3g} against {r.target:g}: {verdict}"
            )
    return lines


def unverified_reasons(table: pd.DataFrame, loop: str = "closed") -> pd.DataFrame:
    """Why the ``loop``'s procedures ended unverified, per world: procedures per cause
    (``feedback.policy.unverified_cause``), their median true tip error (mm) and share of the
    world's procedures."""
    rows = []
    for world, t in table[table["loop"] == loop].groupby("world", sort=False):
        un = t[~t["verified"].astype(bool)]
        causes = un["reason"].map(unverified_cause) if len(un) else pd.Series(dtype=str)
        for cause, g in un.groupby(causes, sort=False):
            rows.append({
                "world": world,
                "cause": cause,
                "procedures": len(g),
                "share": len(g) / len(t),
                "median_true_error_mm": float(g["final_tip_error_mm"].median()),
            })  # fmt: skip
    cols = ["world", "cause", "procedures", "share", "median_true_error_mm"]
    out = pd.DataFrame(rows, columns=cols)
    return out.sort_values(["world", "procedures"], ascending=[True, False]).reset_index(drop=True)


def run_ablation(
    settings: AcrossWorldsSettings = AcrossWorldsSettings(),  # noqa: B008 (frozen)
    variants: dict = ABLATIONS,  # noqa: B006 (read only)
    world="thesis",
    executor=None,
    as_built: pd.DataFrame | None = None,
) -> pd.DataFrame:
    """The closed loop with each variant's ``LoopPolicy`` fields, on the first
    ``ablation_procedures`` reported seeds of ``world``: rows with a ``variant`` column.

    ``as_built``: ``run_worlds``' rows of these ``settings`` (optional). A variant that changes
    nothing (``"as built"``) then takes ``world``'s closed rows of those seeds from it
    (``first_seeds``) instead of running them again: the same procedures, the same rows
    (``compute_s`` aside)."""
    seeds = range(settings.first_seed, settings.first_seed + settings.ablation_procedures)
    base = dataclasses.replace(settings.procedure, world=world)
    reused = {}
    if as_built is not None:
        have = first_seeds(as_built, _name(world), settings, settings.ablation_procedures)
        if sorted(have["seed"]) != list(seeds):
            raise ValueError(
                f"as_built: expected the {_name(world)!r} world's closed rows of seeds "
                f"{seeds.start}-{seeds.stop - 1}, got seeds {sorted(have['seed'])}: run_worlds "
                "with procedures >= ablation_procedures, or leave as_built out"
            )
        have = have.sort_values("seed").drop(columns="world")
        reused = {name: have for name, change in variants.items() if not change}
    ablated = {
        name: dataclasses.replace(base, policy=dataclasses.replace(base.policy, **change))
        for name, change in variants.items()
        if name not in reused
    }  # one preparation a seed, shared by the variants (run_variants)
    ran = run_variants(seeds, ablated, "closed", executor=executor) if ablated else None
    parts = [
        reused[name].assign(variant=name) if name in reused else ran[ran["variant"] == name]
        for name in variants
    ]
    return pd.concat(parts, ignore_index=True)


def ablation_table(table: pd.DataFrame) -> pd.DataFrame:
    """Per variant: successes (verified and under 1.5 mm) of the procedures, median and largest
    true tip error, verified share, false verifications, re-insertions per procedure."""
    rows = []
    for name, t in table.groupby("variant", sort=False):
        s = summary(t)
        rows.append(
            {
                "variant": name,
                "successes": f"{round(s['success_share'] * len(t))} of {len(t)}",
                "median_mm": s["median_mm"],
                "max_mm": s["max_mm"],
                "verified_share": s["verified_share"],
                "false_verified": s["false_verified"],
                "reinsertions_mean": float(t["reinsertions"].mean()),
            }
        )
    return pd.DataFrame(rows).set_index("variant")


#: the world's fields in groups, for ``run_attribution``: each group set back to the reference
#: world's values at a time (which field breaks a target, and by how much).
#:
#: Within "needle artefact", one field breaks the lab's targets (measured 2026-12-18 on tuning
#: seeds 4000-4039, the lab world with one field at the thesis's value, the closed loop: median /
#: p95 / verified of 40): as is 4.77 / 20.3 mm / 2; ``imaging.artefact_width_b0_dependent`` off
#: 1.71 / 8.75 mm / 8; the other four alone change little (contrast 5.26 / 22.3 / 3, bloom radius
#: 7.51 / 22.4 / 2, bloom offset along 5.23 / 20.7 / 0, across 6.35 / 15.8 / 3). The planned
#: lines run 12-77° from B0 (sin 0.22-0.81 on those seeds), so the void thins to the needle and
#: the bloom shrinks by that sine in every lab frame. A finder smoothing less (0.5 or 0.3 mm, not
#: 0.8) did not help on 100 lab seeds: median 5.32 -> 4.56 / 4.64 mm, verified 6 -> 12 / 12,
#: paired Wilcoxon p = 0.56 / 0.66; not kept.
FIELD_GROUPS = {
    "robot errors": (
        "robot.j3_shortfall_steps", "robot.j3_shortfall_per_move", "robot.j4_sag_steps",
        "robot.j4_sag_per_move", "robot.zero_offset_steps_sd", "robot.missed_step_rate",
        "robot.deflection_mm_at_50mm", "robot.deflection_azimuth_sd_deg",
    ),
    "tip response in tissue": ("tissue.tip_response_in_tissue",),
    "lesion pushed": ("tissue.target_push_mm_per_10mm", "tissue.target_lateral_shift_mm"),
    "tracks": ("tissue.track_after_retraction",),
    "needle artefact": (
        "imaging.needle_contrast", "imaging.bloom_radius_mm", "imaging.bloom_offset_along_mm",
        "imaging.bloom_offset_across_mm", "imaging.artefact_width_b0_dependent",
    ),
    "bubbles": ("imaging.bubbles_per_frame",),
    "noise, drops, rounding": (
        "imaging.snr", "imaging.drop_rate", "imaging.latency_s", "imaging.reported_plane_decimals",
    ),
    "table shift, pick": ("calibration.table_shift_mm", "calibration.target_pick_sd_mm"),
}  # fmt: skip


def world_without(world, keys, reference="thesis") -> World:
    """``world`` with the fields ``keys`` (``"section.key"``) at ``reference``'s values."""
    w, ref = World.named(world), World.named(reference).to_dict()
    changes = {}
    for key in keys:
        section, _, name = key.partition(".")
        changes[key] = ref[section][name]
    return w.replace(**changes)


def run_attribution(
    settings: AcrossWorldsSettings = AcrossWorldsSettings(),  # noqa: B008 (frozen)
    world="lab",
    reference="thesis",
    groups: dict = FIELD_GROUPS,  # noqa: B006 (read only)
    procedures: int = 20,
    executor=None,
) -> pd.DataFrame:
    """Which of ``world``'s fields keep the closed loop from its targets: the closed loop in
    ``world`` with one of ``groups`` at a time set back to ``reference``'s values
    (``world_without``), on the first ``procedures`` reported seeds. Rows of
    ``run_procedures`` with a ``group`` column (the group set back)."""
    seeds = range(settings.first_seed, settings.first_seed + procedures)
    runs = {
        name: dataclasses.replace(settings.procedure, world=world_without(world, keys, reference))
        for name, keys in groups.items()
    }  # one task a seed: the groups share its scan and calibration
    return run_shared(seeds, runs, "closed", column="group", executor=executor)


GROUP_COLUMN = "group at the reference's values"


def first_seeds(
    procedures: pd.DataFrame,
    world: str,
    settings: AcrossWorldsSettings,
    n: int,
    loop: str = "closed",
) -> pd.DataFrame:
    """``world``'s ``loop`` rows of ``procedures`` (``run_worlds``) on the first ``n`` reported
    seeds (``settings.first_seed`` on): the world as it is, beside ``run_attribution``'s rows
    on the same seeds (``attribution_table``'s ``full``)."""
    t = procedures[(procedures["world"] == world) & (procedures["loop"] == loop)]
    return t[(t["seed"] >= settings.first_seed) & (t["seed"] < settings.first_seed + n)]


def attribution_table(table: pd.DataFrame, full: pd.DataFrame | None = None) -> pd.DataFrame:
    """Per group set back (``run_attribution``): the closed loop's median, p95, verified share
    and false verifications; with ``full`` (the closed rows of the world as it is, the same
    seeds) a first row ``"none (the world as is)"`` and each median's change against it."""
    parts = [("none (the world as is)", full)] if full is not None else []
    parts += list(table.groupby("group", sort=False))
    rows = []
    for name, t in parts:
        s = summary(t)
        rows.append({
            GROUP_COLUMN: name, "procedures": len(t), "median_mm": s["median_mm"],
            "p95_mm": s["p95_mm"], "verified_share": s["verified_share"],
            "false_verified": s["false_verified"],
        })  # fmt: skip
    out = pd.DataFrame(rows).set_index(GROUP_COLUMN)
    if full is not None:
        out["median_change_mm"] = out["median_mm"] - out["median_mm"].iloc[0]
    return out


def world_comparisons(worlds: pd.DataFrame) -> list:
    """The closed and open loop's numbers per world (beyond the thesis: it does not close the
    loop), each with issue 19's target in its reason where there is one."""
    out = []
    for (world, loop), row in worlds.iterrows():
        targets = TARGETS.get(world, {}) if loop == "closed" else {}

        def reason(key, unit="", scale=1.0, _t=targets, _w=world):
            t = _t.get(key)
            if t is None:
                return ""
            sign = "≤" if is_upper_bound(_w, key) else "≥"
            return f"issue 19's target: {sign} {scale * t:g}{unit}"

        out += [
            Comparison(f"{world}, {loop} loop: median true tip error", None, row["median_mm"],
                       "mm", "IV-F", reason=reason("median_mm", " mm")),
            Comparison(f"{world}, {loop} loop: 95th percentile", None, row["p95_mm"], "mm",
                       "IV-F", reason=reason("p95_mm", " mm")),
            Comparison(f"{world}, {loop} loop: verified", None, 100 * row["verified_share"], "%",
                       "issue 19", reason=reason("verified_share", " %", 100.0)),
            Comparison(f"{world}, {loop} loop: false verifications", None,
                       row["false_verified"], "procedures", "issue 19",
                       reason=reason("false_verified")),
        ]  # fmt: skip
    return out


def path_error_comparisons(procedures: pd.DataFrame) -> list:
    """The open loop's feed-forward path error over the thesis world's procedures beside III-5.

    Parameters
    ----------
    procedures : ``run_worlds``' rows (``path_error_mm``, mm).

    Returns
    -------
    list of ``report.Comparison``: one documented deviation (other lesions and entry points
    than III-5's single path).
    """
    open_loop = procedures.query("world == 'thesis' and loop == 'open'")
    return [
        Comparison(
            "open loop: feed-forward path error over the procedures (thesis world)",
            thesis.value("path_planned_distance_mean"),
            open_loop["path_error_mm"].mean(),
            "mm",
            "III-5",
            verdict="documented deviation",
            reason="other lesions and entry points than III-5's single path; the preset is "
            "fitted on that path",
        )
    ]
