"""The ``sufleca`` command.

Each subcommand lives in its own module of this package, which exposes ``register(subparsers)``
(adds its parser and sets ``func``). ``main`` turns a ``SuflecaError`` (invalid input) into exit
code 2 with one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import SuflecaError

# Subcommand modules, in the order ``sufleca --help`` lists them.
COMMAND_MODULES = ("demo", "align", "pool", "data", "train", "eval", "bench", "index", "retrieve")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sufleca", description="9D CAD-to-image alignment (SUFLECA).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"{__name__}.{name}":
                continue  # a command not built yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except SuflecaError as exc:
        print(f"sufleca {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sufleca {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
