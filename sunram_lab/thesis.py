"""The thesis's published numbers, read from ``datasets/thesis/*.csv`` (never typed into a cell).

Each CSV has a sibling ``<name>.md`` (or a ``source`` column) saying where in the thesis its
numbers come from. ``load("table_v")`` returns a DataFrame; ``value("workspace_centre_share")``
returns one number of the ``results_<topic>.csv`` files (Section III's numeric results,
columns ``key, value, unit, source``).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

__all__ = ["THESIS_DIR", "load", "value", "results"]

THESIS_DIR = Path(__file__).resolve().parents[1] / "datasets" / "thesis"


def load(name: str) -> pd.DataFrame:
    """Table ``name`` (file stem in datasets/thesis, e.g. "table_v") as a DataFrame."""
    path = THESIS_DIR / f"{name}.csv"
    if not path.exists():
        known = sorted(p.stem for p in THESIS_DIR.glob("*.csv"))
        raise KeyError(f"no thesis table {name!r} in {THESIS_DIR}; known: {known}")
    return pd.read_csv(path)


def results() -> pd.DataFrame:
    """Section III's numeric results from every ``results_*.csv``, indexed by ``key``."""
    frames = [pd.read_csv(p) for p in sorted(THESIS_DIR.glob("results_*.csv"))]
    table = pd.concat(frames, ignore_index=True).set_index("key")
    duplicated = table.index[table.index.duplicated()].tolist()
    if duplicated:
        raise ValueError(f"thesis results: keys defined twice: {duplicated}")
    return table


def value(key: str) -> float:
    """One published number of the ``results_*.csv`` files by its key (units, source there)."""
    table = results()
    if key not in table.index:
        raise KeyError(f"no published result {key!r}; known: {sorted(table.index)}")
    return float(table.loc[key, "value"])
