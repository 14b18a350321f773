"""Which candidate is which marker: correspondence by the constellation's own geometry.

The thesis pairs detected markers with the ground truth by a closest-pair algorithm
(L. Marx et al. [28]) and fails when debris adds candidates. Here the pairing uses what a
rigid or similarity motion cannot change: the distances between markers. A backtracking
search assigns each marker a candidate (or none) so that every assigned pair's distance
matches the constellation's within ``tolerance_mm`` (times the scale prior); among the
assignments with the most markers it keeps the one whose proper (det +1) similarity fit has
the smallest residual. Distances cannot tell a constellation from its mirror image; the
proper fit can, so a mirrored assignment loses.

An accepted pairing is unique: the runner-up is kept, and when a second assignment with as
many markers also fits within the tolerance, about as well, but puts the constellation
elsewhere (a different transform), ``CalibrationError`` names the ambiguity instead of
guessing. The six
markers of Table III are not symmetric, but four of them are: red, blue, yellow and cyan map
onto yellow, cyan, red and blue under a 180 deg turn about the vertical axis x = 0, y = 95 mm,
so with green and purple missing the scan cannot tell the robot from its turned twin.

Robust to extra candidates (debris, phantom lumps) and to missing markers down to
``min_matched``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import frames
from ..errors import CalibrationError
from .registration import procrustes, residuals_mm

__all__ = ["Correspondence", "match_markers"]


@dataclasses.dataclass(frozen=True)
class Correspondence:
    """A pairing of candidates with markers.

    Attributes
    ----------
    candidate_of_marker : (M,) int, the candidate index of each marker, −1 when missing.
    rms_mm : RMS residual of the similarity fit over the matched markers.
    scale : that fit's scale.
    n_assignments : geometrically consistent assignments with the most markers examined.
    runner_up_rms_mm : RMS of the best other assignment with as many markers (it gives the
        same transform, e.g. a debris candidate beside a marker), NaN when there is none.
    """

    candidate_of_marker: np.ndarray
    rms_mm: float
    scale: float
    n_assignments: int
    runner_up_rms_mm: float = float("nan")

    @property
    def matched(self) -> np.ndarray:
        """(M,) bool: marker found."""
        return self.candidate_of_marker >= 0

    @property
    def n_matched(self) -> int:
        return int(self.matched.sum())


def _assignments(d_cand, d_mark, tol, min_matched, limit):
    """All maximal consistent assignments (lists of candidate index or −1 per marker)."""
    n_mark, n_cand = d_mark.shape[0], d_cand.shape[0]
    best_count = [min_matched]
    found: list[tuple[int, list[int]]] = []

    def extend(m, assign, used, count):
        if len(found) >= limit:
            return
        remaining = n_mark - m
        if count + remaining < best_count[0]:
            return
        if m == n_mark:
            if count > best_count[0]:
                best_count[0] = count
                found.clear()
            found.append((count, list(assign)))
            return
        for c in range(n_cand):
            if used[c]:
                continue
            ok = True
            for m2 in range(m):
                c2 = assign[m2]
                if c2 >= 0 and abs(d_cand[c, c2] - d_mark[m, m2]) > tol:
                    ok = False
                    break
            if ok:
                used[c] = True
                assign.append(c)
                extend(m + 1, assign, used, count + 1)
                assign.pop()
                used[c] = False
        assign.append(-1)  # marker m missing
        extend(m + 1, assign, used, count)
        assign.pop()

    extend(0, [], [False] * n_cand, 0)
    return [a for count, a in found if count == best_count[0]]


def match_markers(
    candidates_pcs_mm,
    markers_rbf_mm,
    names=None,
    tolerance_mm: float = 3.0,
    min_matched: int = 4,
    scale_range: tuple[float, float] = (0.9, 1.1),
    max_assignments: int = 20000,
    rival_factor: float = 2.0,
) -> Correspondence:
    """Pair candidates (any frame, mm) with the known markers by their mutual distances.

    Parameters
    ----------
    candidates_pcs_mm : (N, 3) candidate centres, e.g. PCS mm (order: best first).
    markers_rbf_mm : (M, 3) the constellation's ground truth, RBF mm.
    names : M marker names (for the error message).
    tolerance_mm : largest disagreement of a pair distance with the constellation's.
    min_matched : fewest markers a pairing must contain (4: a similarity has 7 degrees of
        freedom, so 4 is the fewest that still checks itself).
    scale_range : accepted scale of the similarity (both frames are in mm).
    max_assignments : cap on the consistent assignments examined.
    rival_factor : a second assignment with as many markers, a fit within ``tolerance_mm``
        and a different transform makes the pairing ambiguous unless its RMS exceeds
        ``rival_factor`` x the best's + 0.5 mm (a symmetric subset fits its rivals equally
        well; a near-symmetric one, red/blue/purple/cyan, leaves a rival ~2 mm worse).

    Raises
    ------
    CalibrationError : fewer than ``min_matched`` markers can be paired; the message names
        the candidates found and the largest pairing. Also when the pairing is ambiguous
        (a symmetric subset of markers): the message names the markers and the swap.
    """
    cand = frames.check_points(candidates_pcs_mm, "candidates_pcs_mm").reshape(-1, 3)
    mark = frames.check_points(markers_rbf_mm, "markers_rbf_mm").reshape(-1, 3)
    names = tuple(names) if names is not None else tuple(f"marker {i}" for i in range(len(mark)))
    if len(cand) < min_matched:
        raise CalibrationError(
            f"found {len(cand)} marker candidate(s), need at least {min_matched} of the "
            f"{len(mark)} markers ({', '.join(names)}); candidates at "
            f"{np.round(cand, 1).tolist()} mm. Check that the markers are in the field of view."
        )
    d_cand = np.linalg.norm(cand[:, None] - cand[None], axis=-1)
    d_mark = np.linalg.norm(mark[:, None] - mark[None], axis=-1)
    fits = []
    n_examined = 0
    # a scale other than 1 (a miscalibrated gradient) stretches distances: try the prior's
    # ends too when nothing matches at 1
    for s in (1.0, scale_range[0], scale_range[1]):
        options = _assignments(d_cand, d_mark * s, tolerance_mm, min_matched, max_assignments)
        for assign in options:
            a = np.asarray(assign)
            ok = a >= 0
            n_examined += 1
            try:
                t = procrustes(cand[a[ok]], mark[ok])
            except CalibrationError:
                continue
            scale = float(np.cbrt(np.linalg.det(t[:3, :3])))
            if not scale_range[0] <= scale <= scale_range[1]:
                continue
            rms = float(np.sqrt(np.mean(residuals_mm(t, cand[a[ok]], mark[ok]) ** 2)))
            if rms > tolerance_mm:  # distances agree but no proper motion fits: a mirror image
                continue
            fits.append(((-int(ok.sum()), rms), a, rms, scale, t))
        if fits:
            break
    if not fits:
        raise CalibrationError(
            f"could not pair at least {min_matched} of the {len(mark)} markers "
            f"({', '.join(names)}) with the {len(cand)} candidates found at "
            f"{np.round(cand, 1).tolist()} mm: no subset has the constellation's distances "
            f"within {tolerance_mm} mm and a proper (not mirrored) similarity fit. Check the "
            f"scan covers the base plate and that positions are in PCS, not DCS."
        )
    fits.sort(key=lambda f: f[0])
    (key, a, rms, scale, t) = fits[0]
    runner_up = float("nan")
    for key2, a2, rms2, _, t2 in fits[1:]:
        if key2[0] != key[0]:
            break  # fewer markers: not a rival
        if _moved_apart_mm(t, t2, mark) > tolerance_mm and rms2 <= rival_factor * rms + 0.5:
            raise CalibrationError(_ambiguity_message(a, a2, rms, rms2, names, tolerance_mm))
        if np.isnan(runner_up):
            runner_up = rms2
    return Correspondence(
        candidate_of_marker=a,
        rms_mm=rms,
        scale=scale,
        n_assignments=n_examined,
        runner_up_rms_mm=runner_up,
    )


def _moved_apart_mm(t1, t2, mark) -> float:
    """Largest distance between where two fits (marker frame from candidate frame) put the
    markers in the candidates' frame."""
    return float(
        np.max(
            np.linalg.norm(
                frames.apply(frames.invert(t1), mark) - frames.apply(frames.invert(t2), mark),
                axis=-1,
            )
        )
    )


def _ambiguity_message(a, a2, rms, rms2, names, tolerance_mm) -> str:
    """Name the markers of an ambiguous (symmetric) pairing and how the rivals swap them."""
    found = [names[m] for m in np.flatnonzero(a >= 0)]
    # rival: candidate a[m] is marker m in the best pairing, marker m2 in the other
    marker_in_rival = {int(c): m2 for m2, c in enumerate(a2) if c >= 0}
    swaps = [
        f"{names[m]}<->{names[marker_in_rival[int(c)]]}"
        for m, c in enumerate(a)
        if c >= 0 and int(c) in marker_in_rival and marker_in_rival[int(c)] > m
    ]
    return (
        f"markers {', '.join(found)} found form a symmetric subset; the pairing is ambiguous: "
        f"two pairings fit within {tolerance_mm} mm (RMS {rms:.2f} mm and {rms2:.2f} mm"
        + (f", swapping {', '.join(swaps)}" if swaps else "")
        + ") and put the robot in different places: rescan with more markers in the field "
        "of view"
    )
