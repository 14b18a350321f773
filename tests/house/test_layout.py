"""The house rules, read from the source with ``ast``: floors, no circles, no private imports.

Floors from the bottom: the base (``frames``, ``errors``, ``directions``, ``data``, ``thesis``,
``report``) → the methods (``robot``, ``imaging`` → ``calibration`` → ``planning`` →
``feedback`` → ``hardware``) → (a slot for ``procedure``) → ``world`` (the simulated physics) →
``twin`` (the devices' twins) → ``session``, ``studies``, ``figures``, ``widgets`` → ``cli``.
A module imports nothing above its own floor, not even inside a function (so ``world`` never
imports ``twin``, and no method imports the world).
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "sunram_lab"

#: floor of each top-level part of the package (a module may import its own floor and below)
FLOORS = {
    "frames": 0,
    "errors": 0,
    "directions": 0,
    "data": 0,
    "thesis": 0,
    "report": 0,
    "robot": 1,
    "imaging": 1,
    "calibration": 2,
    "planning": 3,
    "feedback": 4,
    "hardware": 5,
    "procedure": 6,  # the pipeline's spine and the ports the loop and the session call
    "world": 7,
    "twin": 8,
    "session": 9,
    "studies": 9,
    "figures": 9,
    "widgets": 9,
    "cli": 10,
}
#: the packages whose ``__init__`` hands on their public API (``__all__``)
EXPORTING = ("feedback", "hardware", "world", "twin", "session", "figures")


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[str, int, str]]:
    """(imported sunram_lab module, line, imported names) for every import in ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = _module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "sunram_lab":
                    out.append((alias.name, node.lineno, ""))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            if module.split(".")[0] != "sunram_lab":
                continue
            for alias in node.names:
                out.append((module, node.lineno, alias.name))
    return out


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _floor(part: str) -> int:
    if part in FLOORS:
        return FLOORS[part]
    raise AssertionError(f"sunram_lab.{part}: not placed on a floor; add it to FLOORS")


SOURCES = sorted(PACKAGE.rglob("*.py"))


def test_every_module_is_on_a_floor():
    for path in SOURCES:
        part = _part(_module_name(path))
        if part:
            _floor(part)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_upward_import(path):
    part = _part(_module_name(path))
    if not part:
        return
    bad = [
        f"line {line}: imports {module}"
        for module, line, _ in _imports(path)
        if _part(module) and _floor(_part(module)) > FLOORS[part]
    ]
    assert not bad, f"{path.relative_to(PACKAGE)} (floor {FLOORS[part]}) imports upward: {bad}"


@pytest.mark.parametrize("part", EXPORTING)
def test_each_package_exports_its_api(part):
    """Its ``__init__`` names its public API in ``__all__``, and every name there resolves."""
    init = PACKAGE / part / "__init__.py"
    tree = ast.parse(init.read_text())
    names = [
        node
        for node in tree.body
        if isinstance(node, ast.Assign)
        for target in node.targets
        if "__all__" in {getattr(n, "id", "") for n in ast.walk(target)}
    ]
    assert names, f"sunram_lab/{part}/__init__.py has no __all__"
    module = importlib.import_module(f"sunram_lab.{part}")
    missing = [name for name in module.__all__ if not hasattr(module, name)]
    assert not missing, f"sunram_lab.{part}.__all__ names what it does not have: {missing}"
    assert len(module.__all__) == len(set(module.__all__)), f"sunram_lab.{part}.__all__ repeats"


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_private_import_across_modules(path):
    here = _module_name(path)
    bad = [
        f"line {line}: {name} from {module}"
        for module, line, name in _imports(path)
        if name.startswith("_") and not name.startswith("__") and module != here
    ]
    assert not bad, f"{path.relative_to(PACKAGE)} imports private names: {bad}"


def test_no_import_circle():
    graph: dict[str, set[str]] = {}
    for path in SOURCES:
        here = _module_name(path)
        deps = set()
        for module, _, name in _imports(path):
            target = f"{module}.{name}" if f"{module}.{name}" in _all_modules() else module
            if target != here and target in _all_modules():
                deps.add(target)
        graph[here] = deps
    # a package's __init__ re-exporting its modules is not a circle through the package
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for dep in graph.get(node, ()):
            if dep.startswith(node + "."):
                continue
            if state.get(dep) == 1:
                cycle = stack[stack.index(dep) :] + [dep]
                if not any(b.startswith(a + ".") for a, b in zip(cycle, cycle[1:], strict=False)):
                    raise AssertionError("import circle: " + " -> ".join(cycle))
            elif dep not in state:
                visit(dep)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)


_MODULES: set[str] = set()


def _all_modules() -> set[str]:
    if not _MODULES:
        _MODULES.update(_module_name(p) for p in SOURCES)
    return _MODULES


def test_the_checker_sees_an_upward_import(tmp_path, monkeypatch):
    """The rule can fail: a robot module that imports figures inside a function is caught."""
    fake = PACKAGE / "robot" / "kinematics.py"
    source = "def f():\n    from ..figures import workspace_scatter\n"
    path = tmp_path / "kinematics.py"
    path.write_text(source)
    monkeypatch.setattr(Path, "read_text", lambda self, *a, **k: source)
    found = [m for m, _, _ in _imports(fake) if _part(m) and _floor(_part(m)) > FLOORS["robot"]]
    assert found == ["sunram_lab.figures"]


def test_the_checker_sees_the_world_import_a_twin(tmp_path, monkeypatch):
    """The world stands below the twins: a world module importing ``twin`` is caught."""
    fake = PACKAGE / "world" / "scene.py"
    source = "from ..twin.lab import DigitalLab\n"
    monkeypatch.setattr(Path, "read_text", lambda self, *a, **k: source)
    found = [m for m, _, _ in _imports(fake) if _floor(_part(m)) > FLOORS["world"]]
    assert found == ["sunram_lab.twin.lab"]
