"""Scan recipes (the shipped ``data/recipes/*.json``) and the DICOM cache they build into.

A recipe file holds seeds and parameters, never voxels::

    {"name": ..., "description": ..., "provenance": ...,
     "defaults": {<ScanRecipe fields>},
     "scans": [{"name": ..., "seed": ..., <overrides>}, ...]}

``load_recipes(name)`` merges each scan over the defaults into a ``ScanRecipe``.
``sunram-lab datasets build`` renders them as DICOM series with a ``truth.json`` each into
a cache (default ``datasets/cache/<set>/<scan>/`` under the working directory, or
``$SUNRAM_LAB_CACHE``); ``sunram-lab datasets list`` shows the sets.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from ..data import data_file
from .scans import RENDER_VERSION, ScanRecipe, write_scan

__all__ = [
    "RECIPES_DIR",
    "CACHE_DIR",
    "recipe_sets",
    "load_recipe_file",
    "load_recipes",
    "build",
    "cache_dir",
]

#: where the recipe files live (package data)
RECIPES_DIR = data_file("recipes")
#: default output of ``sunram-lab datasets build``, relative to the working directory
CACHE_DIR = Path("datasets") / "cache"


def cache_dir() -> Path:
    """The cache folder: ``$SUNRAM_LAB_CACHE`` if set, else ``datasets/cache`` (git-ignored)."""
    return Path(os.environ.get("SUNRAM_LAB_CACHE", CACHE_DIR)).resolve()


def recipe_sets(recipes_dir: str | Path | None = None) -> list[str]:
    """Names of the recipe sets (the files' stems), sorted."""
    folder = RECIPES_DIR if recipes_dir is None else Path(recipes_dir)
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json"))


def _recipe_path(name: str, recipes_dir) -> Path:
    folder = RECIPES_DIR if recipes_dir is None else Path(recipes_dir)
    path = Path(name) if str(name).endswith(".json") else folder.joinpath(f"{name}.json")
    if not path.is_file():
        raise FileNotFoundError(
            f"recipe set {name!r} not found at {path}; known sets: {recipe_sets(folder)} "
            "(give a set name from that list or the path of a recipe .json file)"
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
    recipes_dir : folder of the sets; default the shipped ``data/recipes``.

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
    out = cache_dir() if out is None else Path(out)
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
