"""The notebooks' house rule (notebooks/README.md, issue 17): cells only import, run, plot and
hand numbers to ``report``. Verdicts, tolerances and reasons live in the studies
(``report.Comparison`` lists passed to ``report.record``), and a function defined in a notebook
is a function missing from the library."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[2] / "notebooks").glob("[0-9][0-9]_*.ipynb"))


def _code_cells(path: Path) -> list[tuple[int, str]]:
    nb = json.loads(path.read_text(encoding="utf-8"))
    return [
        (i, "".join(c["source"])) for i, c in enumerate(nb["cells"]) if c["cell_type"] == "code"
    ]


def acceptance_logic(source: str) -> list[str]:
    """What in one cell's source is not the notebook's to hold: a ``def`` or ``class``, or a
    ``report.compare(...)`` call (a verdict typed in the notebook)."""
    lines = [ln for ln in source.splitlines() if not ln.lstrip().startswith(("%", "!"))]
    tree = ast.parse("\n".join(lines))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            found.append(f"defines {node.name!r}")
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "compare"
            and isinstance(node.func.value, ast.Name)
            and node.func.value.id == "report"
        ):
            found.append("calls report.compare (a verdict typed in the notebook)")
    return found


def test_there_are_notebooks():
    assert len(NOTEBOOKS) >= 7


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_cells_hold_no_acceptance_logic(path):
    bad = [
        f"cell {i}: {what}" for i, source in _code_cells(path) for what in acceptance_logic(source)
    ]
    assert not bad, (
        f"{path.name}: {bad}; move it into the study (a function returning report.Comparison "
        "objects, recorded with report.record)"
    )


def test_the_checker_sees_a_typed_verdict_and_a_function():
    source = (
        "def _v(key):\n    return key\n"
        "report.compare('x', thesis=1.0, ours=1.0, verdict='reproduced', tolerance=0.1)\n"
    )
    assert acceptance_logic(source) == [
        "defines '_v'",
        "calls report.compare (a verdict typed in the notebook)",
    ]
    assert acceptance_logic("report.record(study.comparisons(table))\nx = [1, 2]\n") == []
