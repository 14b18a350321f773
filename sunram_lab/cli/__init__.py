"""The ``sunram-lab`` command line: one module per subcommand in this package.

Each module ``sunram_lab.cli.<name>`` has ``HELP`` (one line), ``EXIT_CODES`` (status ->
meaning, shown in its ``--help``), ``add_arguments(parser)`` and ``run(args) -> int``: it parses,
calls the library, prints text or ``--json``, and maps domain errors to its exit codes. This
file only routes. A subcommand module that is missing or fails to import is an error here,
never a silently shorter ``--help``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

__all__ = ["COMMANDS", "main", "build_parser"]

#: the subcommands, in ``--help`` order; each is the module ``sunram_lab.cli.<name>``
COMMANDS = (
    "reproduce",
    "datasets",
    "calibrate",
    "discretise",
    "twin",
    "move",
    "simulate",
    "session",
)


def _epilog(module) -> str:
    codes = getattr(module, "EXIT_CODES", {0: "success"})
    return "exit status: " + "; ".join(f"{code} {meaning}" for code, meaning in codes.items())


def build_parser(names=COMMANDS) -> tuple[argparse.ArgumentParser, dict]:
    """The top-level parser and the imported subcommand modules by name (``names``: the
    subcommands to import and add, all of them by default)."""
    parser = argparse.ArgumentParser(
        prog="sunram-lab",
        description="Research toolkit for MRI-guided robotic breast biopsy with the Sunram 7.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    modules = {}
    for name in names:
        module = importlib.import_module(f"{__name__}.{name}")
        modules[name] = module
        module.add_arguments(
            sub.add_parser(
                name,
                help=module.HELP,
                description=module.HELP,
                epilog=_epilog(module),
                formatter_class=argparse.RawDescriptionHelpFormatter,
            )
        )
    return parser, modules


def main(argv=None) -> int:
    """Run ``sunram-lab`` with ``argv`` (default: the process's arguments); the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    # import only the subcommand asked for: the others pull in the simulator, the twins and
    # the notebooks' stack (2 s of imports before `calibrate` would start); `--help`, no
    # command or an unknown one build the whole parser
    chosen = argv[0] if argv and argv[0] in COMMANDS else None
    parser, modules = build_parser((chosen,) if chosen else COMMANDS)
    args = parser.parse_args(argv)
    return int(modules[args.command].run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
