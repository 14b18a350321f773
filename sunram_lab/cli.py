"""The ``sunram-lab`` command: one subcommand per module that owns it.

Each subcommand lives beside the code it drives, in a module with ``add_arguments(parser)``
and ``run(args) -> int``; this file only routes.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: subcommand -> (module, one-line help)
COMMANDS = {
    "reproduce": ("sunram_lab.reproduce", "run every notebook headless and write reports/"),
    "datasets": ("sunram_lab.sim.datasets", "build the simulated scans of datasets/ into a cache"),
    "calibrate": ("sunram_lab.calibration.command", "detect markers in a scan and register it"),
    "discretise": ("sunram_lab.robot.discretise_command", "integer steps for a tip and direction"),
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="sunram-lab", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    modules = {}
    for name, (module_name, help_text) in COMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and module_name.startswith(exc.name):
                continue  # that part of the toolkit is not installed in this checkout
            raise
        modules[name] = module
        module.add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    args = parser.parse_args(argv)
    return int(modules[args.command].run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
