"""The thesis's published numbers, read from the shipped ``data/thesis/*.csv`` (never typed into
a cell).

``data/thesis/README.md`` says where in the thesis each table comes from; the ``results_*.csv``
files carry a ``source`` column per number. ``load("table_v")`` returns a DataFrame;
``value("workspace_centre_share")`` returns one number of the ``results_<topic>.csv`` files
(Section III's numeric results, columns ``key, value, unit, source``).
"""

from __future__ import annotations

import pandas as pd

from .data import data_file

__all__ = ["THESIS_DIR", "load", "value", "results", "figure_caption"]

#: the shipped folder of published tables (package data)
THESIS_DIR = data_file("thesis")


def load(name: str) -> pd.DataFrame:
    """Table ``name`` (file stem in sunram_lab/data/thesis, e.g. "table_v") as a DataFrame."""
    path = THESIS_DIR.joinpath(f"{name}.csv")
    if not path.is_file():
        raise KeyError(f"no thesis table {name!r}; known: {_stems()}")
    with path.open() as f:
        return pd.read_csv(f)


def _stems(prefix: str = "") -> list[str]:
    names = (p.name for p in THESIS_DIR.iterdir())
    return sorted(n[:-4] for n in names if n.endswith(".csv") and n.startswith(prefix))


def results() -> pd.DataFrame:
    """Section III's numeric results from every ``results_*.csv``, indexed by ``key``."""
    frames = [load(stem) for stem in _stems("results_")]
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


def figure_caption(name: str) -> str:
    """The caption of thesis figure ``name`` ("fig_9", ...), in short; "" for a figure of ours."""
    captions = load("figures").set_index("figure")["caption"]
    return str(captions.get(name, ""))
