"""The ``casa`` command: one entry point, one module per subcommand.

Each subcommand module exposes ``add_parser(subparsers)``, which registers an
argparse sub-parser and sets ``func=run`` on it. Modules are imported here, but they
import heavy libraries (torch, nerfstudio, trimesh) only inside ``run`` so that
``casa --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import List, Optional

from casa_plugin.experiments.stages import USER_ERROR_EXIT_CODE

#: subcommand modules, in the order ``casa --help`` lists them
SUBCOMMANDS = [
    "casa_plugin.cli.synth",
    "casa_plugin.cli.convert",
    "casa_plugin.cli.priors",
    "casa_plugin.cli.precompute",
    "casa_plugin.cli.train",
    "casa_plugin.cli.extract_mesh",
    "casa_plugin.cli.evaluate",
    "casa_plugin.cli.regions",
    "casa_plugin.cli.report",
    "casa_plugin.cli.ablate",
    "casa_plugin.cli.demo",
]


class CasaError(RuntimeError):
    """An error the user can act on; printed as one line without a traceback; ``casa`` exits with
    ``exit_code``."""

    exit_code = USER_ERROR_EXIT_CODE


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="casa",
        description="CASA-SDF tools: synthetic scenes, training recipes, mesh extraction, evaluation, demo.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in SUBCOMMANDS:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except CasaError as err:
        print(f"casa {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    return int(result or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
