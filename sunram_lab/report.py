"""What a notebook reproduces, written where ``sunram-lab reproduce`` collects it.

A notebook makes one ``Report`` and hands it its tables (CSV), figures (PNG) and every
"thesis value | our value" comparison, each with a **verdict** saying what kind of agreement
it is (``VERDICTS``). Files go to ``$SUNRAM_LAB_REPORTS/<notebook>/`` (default ``reports/`` in
the working directory): ``comparisons.csv`` (what the final table of ``reproduce`` is built
from), ``figures.json`` (each figure's thesis caption) and ``settings.json`` (seeds and the
notebook's parameters).

>>> import tempfile, os
>>> os.environ["SUNRAM_LAB_REPORTS"] = tempfile.mkdtemp()
>>> r = Report("00_doctest", settings={"SEED": 7})
>>> del os.environ["SUNRAM_LAB_REPORTS"]
>>> r.compare("centre-region share", thesis=17.78, ours=17.74, unit="%", source="III-1",
...           verdict="reproduced", tolerance=0.5)
>>> row = r.comparisons().iloc[0]
>>> float(row["ours"]), row["verdict"], bool(row["within"])
(17.74, 'reproduced', True)
>>> r.check()  # every reproduced / by-construction number within its tolerance
>>> print(r.verdicts().to_string(index=False))  # what nbval compares: no digits of ours
           quantity    verdict tolerance within
centre-region share reproduced      ±0.5   True
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterable
from pathlib import Path

import pandas as pd

__all__ = [
    "Report",
    "Comparison",
    "reports_dir",
    "VERDICTS",
    "CHECKED_VERDICTS",
    "out_of_tolerance",
]

#: the kinds of agreement, and what each means
VERDICTS = {
    "reproduced": "an independent outcome of the method, within the stated tolerance",
    "consistent by construction": (
        "fitted to or derived from the thesis's own printed values: agreement checks "
        "consistency, not the method"
    ),
    "documented deviation": "close but different, with the reading that explains it",
    "not reproducible": "not reproducible from what the thesis prints (the reason says why)",
    "beyond the thesis": "ours only: the thesis has no such number",
}
#: verdicts whose numbers must stay within their tolerance (``reproduce --check``)
CHECKED_VERDICTS = ("reproduced", "consistent by construction")

COLUMNS = [
    "notebook",
    "quantity",
    "thesis",
    "ours",
    "unit",
    "source",
    "verdict",
    "tolerance",
    "within",
    "reason",
]


@dataclasses.dataclass(frozen=True)
class Comparison:
    """One number beside the thesis's, with its verdict: what a study hands a notebook.

    The study that computes a number also says what kind of agreement it is (``verdict``),
    within what (``tolerance``) and why (``reason``); the notebook only passes the list to
    ``Report.record``. The fields are ``Report.compare``'s parameters.

    >>> Comparison("voxels", 5100, 5094, "voxels", "III-1", verdict="reproduced", tolerance=60)
    Comparison(quantity='voxels', thesis=5100, ours=5094, unit='voxels', source='III-1', note='', verdict='reproduced', tolerance=60, reason='')
    """

    quantity: str
    thesis: float | None
    ours: float
    unit: str = ""
    source: str = ""
    note: str = ""
    verdict: str = "beyond the thesis"
    tolerance: float | tuple[float, float] | None = None
    reason: str = ""


def reports_dir() -> Path:
    """The root folder for reproduced tables and figures."""
    return Path(os.environ.get("SUNRAM_LAB_REPORTS", "reports")).resolve()


def _tolerance_text(tolerance) -> str:
    if tolerance is None:
        return ""
    if isinstance(tolerance, tuple):
        lo, hi = tolerance
        return f"[{lo:g}, {hi:g}]"
    return f"±{tolerance:g}"


def _within(thesis, ours: float, tolerance) -> bool | None:
    if tolerance is None:
        return None
    if isinstance(tolerance, tuple):
        lo, hi = tolerance
        return bool(lo <= ours <= hi)
    return bool(abs(ours - thesis) <= tolerance)


def _check_tolerance(quantity: str, thesis, tolerance) -> None:
    if isinstance(tolerance, tuple):
        if len(tolerance) != 2 or not all(math.isfinite(float(b)) for b in tolerance):
            raise ValueError(f"{quantity!r}: tolerance (lo, hi) must be two finite bounds")
        return
    if not (math.isfinite(float(tolerance)) and float(tolerance) >= 0):
        raise ValueError(f"{quantity!r}: tolerance must be a finite number >= 0, got {tolerance}")
    if thesis is None:
        raise ValueError(
            f"{quantity!r}: a ± tolerance needs the thesis value; pass bounds (lo, hi) instead"
        )


class Report:
    """Collects one notebook's tables, figures and comparisons with the thesis.

    Parameters
    ----------
    notebook : the notebook's stem, e.g. "01_kinematics_and_workspace".
    settings : the seeds and parameters the run used (shown in the report).
    """

    def __init__(self, notebook: str, settings: dict | None = None):
        self.notebook = notebook
        self.folder = reports_dir() / notebook
        self.folder.mkdir(parents=True, exist_ok=True)
        self._rows: list[dict] = []
        self._figures: dict[str, str] = {}
        self._path = self.folder / "comparisons.csv"
        for stale in (self._path, self.folder / "figures.json"):
            if stale.exists():
                stale.unlink()
        self.settings = dict(settings or {})
        (self.folder / "settings.json").write_text(json.dumps(self.settings, default=str))

    def table(self, frame: pd.DataFrame, name: str) -> pd.DataFrame:
        """Save a reproduced table as ``<name>.csv``; returns it for display."""
        frame.to_csv(self.folder / f"{name}.csv")
        return frame

    def figure(self, fig, name: str, caption: str | None = None, dpi: int = 110):
        """Save a figure as ``<name>.png`` with the thesis's caption (default: the caption of
        the thesis figure ``name`` names, e.g. "fig_9", from ``thesis.figure_caption``)."""
        from . import thesis

        fig.savefig(self.folder / f"{name}.png", dpi=dpi, bbox_inches="tight")
        if caption is None:
            caption = thesis.figure_caption(name)
        self._figures[name] = caption or ""
        (self.folder / "figures.json").write_text(json.dumps(self._figures, indent=1))
        return fig

    def compare(
        self,
        quantity: str,
        thesis,
        ours,
        unit: str = "",
        source: str = "",
        note: str = "",
        *,
        verdict: str,
        tolerance: float | tuple[float, float] | None = None,
        reason: str = "",
    ) -> None:
        """Record one number beside the thesis's (``thesis`` may be None) with its verdict.

        Parameters
        ----------
        verdict : one of ``VERDICTS``.
        tolerance : for "reproduced" and "consistent by construction" (required there): a
            number (|ours − thesis| <= tolerance, in ``unit``) or bounds (lo, hi) on ours.
        reason : one line: why this verdict (required for "documented deviation" and "not
            reproducible"); ``note`` is kept as a fallback for older calls.

        Raises
        ------
        ValueError
            An unknown verdict, a checked verdict without a tolerance, a deviation without a
            reason, or a non-finite ``ours``.
        """
        if verdict not in VERDICTS:
            raise ValueError(
                f"{quantity!r}: verdict must be one of {list(VERDICTS)}, got {verdict!r}"
            )
        ours = float(ours)
        if not math.isfinite(ours):
            raise ValueError(f"{quantity!r}: our value is {ours}; a comparison needs a number")
        reason = reason or note
        if verdict in CHECKED_VERDICTS:
            if tolerance is None:
                raise ValueError(f"{quantity!r}: verdict {verdict!r} needs a tolerance")
            _check_tolerance(quantity, thesis, tolerance)
        elif verdict in ("documented deviation", "not reproducible") and not reason:
            raise ValueError(f"{quantity!r}: verdict {verdict!r} needs a one-line reason")
        self._rows.append(
            {
                "notebook": self.notebook,
                "quantity": quantity,
                "thesis": None if thesis is None else float(thesis),
                "ours": ours,
                "unit": unit,
                "source": source,
                "verdict": verdict,
                "tolerance": _tolerance_text(tolerance),
                "within": _within(None if thesis is None else float(thesis), ours, tolerance),
                "reason": reason,
            }
        )
        pd.DataFrame(self._rows, columns=COLUMNS).to_csv(self._path, index=False)

    def record(self, comparisons: Comparison | Iterable[Comparison]) -> None:
        """Record a study's ``Comparison`` (or a list of them) through ``compare``."""
        items = [comparisons] if isinstance(comparisons, Comparison) else list(comparisons)
        for c in items:
            if not isinstance(c, Comparison):
                raise TypeError(f"record: expected Comparison objects, got {type(c).__name__}")
            self.compare(**dataclasses.asdict(c))

    def comparisons(self) -> pd.DataFrame:
        """The comparisons recorded so far, as a table."""
        return pd.DataFrame(self._rows, columns=COLUMNS)

    def verdicts(self) -> pd.DataFrame:
        """Each compared number's verdict, tolerance and pass/fail, without the numbers.

        Everything in it is exact by nature (names, verdicts, stated tolerances, True/False),
        so it is the same on every machine: the notebooks print it in a cell that nbval
        compares (``# NBVAL_CHECK_OUTPUT``), while the numbers themselves, which differ in
        their last digits from one CPU and library build to another, are checked here by
        value against their tolerance (``check``).
        """
        table = self.comparisons()[["quantity", "verdict", "tolerance", "within"]].copy()
        table["within"] = table["within"].map(
            lambda v: "" if v is None or (isinstance(v, float) and math.isnan(v)) else str(bool(v))
        )
        return table

    def check(self) -> None:
        """Raise AssertionError naming every checked number outside its tolerance."""
        bad = out_of_tolerance(self.comparisons())
        if len(bad):
            raise AssertionError(
                "out of tolerance: "
                + "; ".join(
                    f"{r.quantity}: ours {r.ours:g} vs thesis {r.thesis} ({r.tolerance} {r.unit})"
                    for r in bad.itertuples()
                )
            )


def out_of_tolerance(table: pd.DataFrame) -> pd.DataFrame:
    """The rows of a comparisons table with a checked verdict that left their tolerance."""
    if table.empty:
        return table
    checked = table["verdict"].isin(CHECKED_VERDICTS)
    within = table["within"].map(lambda v: str(v).strip().lower() == "true")
    return table[checked & ~within]
