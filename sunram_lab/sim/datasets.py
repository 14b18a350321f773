"""Scan recipes of ``datasets/recipes/*.json`` and the ``sunram-lab datasets`` command.

A recipe file holds seeds and parameters, never voxels::

    {"name": ..., "description": ..., "provenance": ...,
     "defaults": {<ScanRecipe fields>},
     "scans": [{"name": ..., "seed": ..., <overrides>}, ...]}

``load_recipes(name)`` merges each scan over the defaults into a ``ScanRecipe``.
``sunram-lab datasets build`` renders them as DICOM series with a ``truth.json`` each into
an ignored cache (default ``datasets/cache/<set>/<scan>/``); ``sunram-lab datasets list``
shows the sets.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from .scans import RENDER_VERSION, ScanRecipe, write_scan

__all__ = [
    "RECIPES_DIR",
    "CACHE_DIR",
    "recipe_sets",
    "load_recipe_file",
    "load_recipes",
    "build",
    "add_arguments",
    "run",
]

_DATASETS = Path(__file__).resolve().parents[2] / "datasets"
#: where the recipe files live
RECIPES_DIR = _DATASETS / "recipes"
#: default output of ``sunram-lab datasets build`` (git-ignored)
CACHE_DIR = _DATASETS / "cache"


def recipe_sets(recipes_dir: str | Path | None = None) -> list[str]:
    """Names of the recipe sets (the files' stems), sorted."""
    folder = RECIPES_DIR if recipes_dir is None else Path(recipes_dir)
    return sorted(p.stem for p in folder.glob("*.json"))


def _recipe_path(name: str, recipes_dir) -> Path:
    folder = RECIPES_DIR if recipes_dir is None else Path(recipes_dir)
    path = Path(name) if str(name).endswith(".json") else folder / f"{name}.json"
    if not path.exists():
        raise FileNotFoundError(
            f"recipe set {name!r} not found at {path}; known sets: {recipe_sets(folder)} "
            "(install sunram_lab from its checkout: pip install -e .)"
        )
    return path


def load_recipe_file(name: str, recipes_dir: str | Path | None = None) -> dict:
    """The parsed recipe file ``name`` (a set name or a path to a .json file)."""
    return json.loads(_recipe_path(name, recipes_dir).read_text())


def load_recipes(name: str, recipes_dir: str | Path | None = None) -> list[ScanRecipe]:
    """The scans of recipe set ``name`` as ``ScanRecipe`` objects, in file order.

    Parameters
    ----------
    name : set name ("table_iv_trials", "calibration_32", "stress") or a path to a .json.
    recipes_dir : folder of the sets; default ``datasets/recipes`` of the checkout.

    Raises
    ------
    FileNotFoundError : no such set (the message lists the known ones).
    ValueError : a scan with unknown fields, a bad value or a duplicate name.

    Examples
    --------
    >>> len(load_recipes("table_iv_trials"))
    15
    """
    doc = load_recipe_file(name, recipes_dir)
    defaults = doc.get("defaults", {})
    recipes = []
    for i, scan in enumerate(doc["scans"]):
        try:
            recipes.append(ScanRecipe.from_dict({**defaults, **scan}))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"recipe set {name!r}, scan #{i}: {exc}") from exc
    names = [r.name for r in recipes]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"recipe set {name!r}: duplicate scan names {dupes}")
    return recipes


def build(
    sets=None, out: str | Path | None = None, force: bool = False, only=None, log=print
) -> list[Path]:
    """Render the recipe ``sets`` (default: all) as DICOM + ``truth.json`` under ``out``.

    A scan whose folder holds a ``truth.json`` written from the same recipe by the same
    ``scans.RENDER_VERSION`` is skipped unless ``force``. ``only`` restricts to scans whose
    name is in it. Writes ``out/<set>/index.json`` (scan names, recipes). Returns the scan
    folders.
    """
    out = CACHE_DIR if out is None else Path(out)
    sets = recipe_sets() if not sets else list(sets)
    folders = []
    for set_name in sets:
        doc = load_recipe_file(set_name)
        recipes = load_recipes(set_name)
        if only:
            recipes = [r for r in recipes if r.name in set(only)]
        set_dir = out / set_name
        for n, recipe in enumerate(recipes, start=1):
            folder = set_dir / recipe.name
            truth_file = folder / "truth.json"
            if not force and truth_file.exists():
                old = json.loads(truth_file.read_text())
                if old.get("recipe") == recipe.to_dict() and (
                    old.get("render_version") == RENDER_VERSION
                ):
                    log(f"{set_name} {n}/{len(recipes)} {recipe.name}: up to date")
                    folders.append(folder)
                    continue
            t0 = time.perf_counter()
            write_scan(recipe, folder)
            log(f"{set_name} {n}/{len(recipes)} {recipe.name}: {time.perf_counter() - t0:.1f} s")
            folders.append(folder)
        set_dir.mkdir(parents=True, exist_ok=True)
        index = {
            "name": set_name,
            "description": doc.get("description", ""),
            "provenance": doc.get("provenance", ""),
            "scans": [r.to_dict() for r in recipes],
        }
        (set_dir / "index.json").write_text(json.dumps(index, indent=1))
    return folders


def add_arguments(parser) -> None:
    """``sunram-lab datasets {list, build}``."""
    sub = parser.add_subparsers(dest="action", required=True)
    sub.add_parser("list", help="the recipe sets and their scans")
    b = sub.add_parser("build", help="render the recipes as DICOM into the cache")
    b.add_argument("--out", type=Path, default=None, help=f"output folder (default {CACHE_DIR})")
    b.add_argument(
        "--set",
        dest="sets",
        action="append",
        choices=recipe_sets(),
        help="recipe set to build (repeatable; default: all)",
    )
    b.add_argument("--scan", dest="only", action="append", help="only this scan (repeatable)")
    b.add_argument("--force", action="store_true", help="rebuild scans that are up to date")


def run(args) -> int:
    if args.action == "list":
        for name in recipe_sets():
            doc = load_recipe_file(name)
            recipes = load_recipes(name)
            print(f"{name}: {len(recipes)} scans — {doc.get('description', '')}")
            for r in recipes:
                print(f"  {r.name:32s} seed {r.seed:5d}  {r.description}")
        return 0
    build(args.sets, args.out, force=args.force, only=args.only)
    return 0
