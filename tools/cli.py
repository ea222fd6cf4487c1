"""``ammr``: the command line. One module per subcommand, each with ``add_subparser()``.

Errors from the :class:`~ammr.errors.AmmrError` family print ``error: ...`` and exit 1;
``--debug`` shows the traceback instead. Ctrl-C exits 130 without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from ammr import __version__
from ammr.errors import AmmrError

# Subcommand modules under ammr.tools, imported when the parser is built. Each defines
# add_subparser(subparsers) and sets a `func(args) -> int` default on its parser; heavy
# imports happen inside func, so `ammr --help` stays fast.
SUBCOMMANDS = ("spec", "urdf", "plant", "bridge", "ros", "demo", "log", "kernel", "soak", "mutants")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ammr", description="ammr-hil: firmware bridge and HIL rig for the AMMR robot")
    parser.add_argument("--version", action="version", version=f"ammr-hil {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in SUBCOMMANDS:
        importlib.import_module(f"ammr.tools.{name}_cmd").add_subparser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except AmmrError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if args.debug:
            raise
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
