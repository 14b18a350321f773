"""What a notebook reproduces, written where ``sunram-lab reproduce`` collects it.

A notebook makes one ``Report`` and hands it its tables (CSV), figures (PNG) and every
"thesis value | our value" comparison. Files go to ``$SUNRAM_LAB_REPORTS/<notebook>/``
(default ``reports/`` in the working directory); ``comparisons.csv`` there is what the
final table of ``reproduce`` is built from.

>>> import tempfile, os
>>> os.environ["SUNRAM_LAB_REPORTS"] = tempfile.mkdtemp()
>>> r = Report("00_doctest")
>>> del os.environ["SUNRAM_LAB_REPORTS"]
>>> r.compare("centre-region share", thesis=17.78, ours=17.74, unit="%", source="III-1")
>>> float(r.comparisons().iloc[0]["ours"])
17.74
"""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

__all__ = ["Report", "reports_dir"]


def reports_dir() -> Path:
    """The root folder for reproduced tables and figures."""
    return Path(os.environ.get("SUNRAM_LAB_REPORTS", "reports")).resolve()


class Report:
    """Collects one notebook's tables, figures and comparisons with the thesis."""

    def __init__(self, notebook: str):
        self.notebook = notebook
        self.folder = reports_dir() / notebook
        self.folder.mkdir(parents=True, exist_ok=True)
        self._rows: list[dict] = []
        self._path = self.folder / "comparisons.csv"
        if self._path.exists():
            self._path.unlink()

    def table(self, frame: pd.DataFrame, name: str) -> pd.DataFrame:
        """Save a reproduced table as ``<name>.csv``; returns it for display."""
        frame.to_csv(self.folder / f"{name}.csv")
        return frame

    def figure(self, fig, name: str, dpi: int = 110):
        """Save a figure as ``<name>.png``; returns it for display."""
        fig.savefig(self.folder / f"{name}.png", dpi=dpi, bbox_inches="tight")
        return fig

    def compare(
        self, quantity: str, thesis, ours, unit: str = "", source: str = "", note: str = ""
    ) -> None:
        """Record one reproduced number beside the thesis's (``thesis`` may be None)."""
        self._rows.append(
            {
                "notebook": self.notebook,
                "quantity": quantity,
                "thesis": None if thesis is None else float(thesis),
                "ours": float(ours),
                "unit": unit,
                "source": source,
                "note": note,
            }
        )
        pd.DataFrame(self._rows).to_csv(self._path, index=False)

    def comparisons(self) -> pd.DataFrame:
        """The comparisons recorded so far, as a table."""
        return pd.DataFrame(self._rows)
