"""Data shipped inside the package, read with ``importlib.resources`` so an installed wheel has
them: ``robot/sunram7.json`` (Table I), ``thesis/*.csv`` (the published numbers, with
provenance in ``thesis/README.md``), ``recipes/*.json`` (the simulated scan sets)."""

from importlib.resources import files
from importlib.resources.abc import Traversable

__all__ = ["data_file"]


def data_file(*parts: str) -> Traversable:
    """The shipped file ``parts`` (e.g. ``data_file("thesis", "table_v.csv")``)."""
    node = files(__name__)
    for part in parts:
        node = node.joinpath(part)
    return node
