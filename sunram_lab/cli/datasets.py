"""``sunram-lab datasets {list, build}``: the simulated scan sets and their DICOM cache."""

from __future__ import annotations

from pathlib import Path

from ..world.datasets import build, load_recipe_file, load_recipes, recipe_sets

__all__ = ["HELP", "EXIT_CODES", "add_arguments", "run"]

HELP = "list the simulated scan sets, or build them as DICOM into a cache"
EXIT_CODES = {0: "done"}


def add_arguments(parser) -> None:
    """``sunram-lab datasets {list, build}``."""
    sub = parser.add_subparsers(dest="action", required=True)
    sub.add_parser("list", help="the recipe sets and their scans")
    b = sub.add_parser("build", help="render the recipes as DICOM into the cache")
    b.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default: $SUNRAM_LAB_CACHE, else ./datasets/cache)",
    )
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
