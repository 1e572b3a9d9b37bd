"""The ``sufleca`` command.

Each subcommand lives in its own module of this package, which exposes ``register(subparsers)``
(adds its parser and sets ``func``). ``main`` turns a ``SuflecaError`` (invalid input) into exit
code 2 with one line on stderr, never a traceback; Ctrl-C into exit 130 and SIGTERM (what
``timeout``, batch schedulers and container stops send) into exit 143, both after the command's
own clean-up (its workers stopped, its temporary files left for the next run to remove).

Python's cyclic garbage collector is paused while a one-shot command (``ONE_SHOT_COMMANDS``) runs:
importing torch, numba and scipy makes about 200,000 objects, and the collections that this
growth sets off cost a fresh ``sufleca align`` about 0.5 s (measured by ``bench/bench_startup.py``),
while one alignment makes almost no reference cycles. ``entry`` (the console script and
``python -m sufleca``) also freezes every object before the interpreter exits, so that its last
collection does not walk them all again (another 0.5 s); files are closed and ``atexit`` hooks run
as before. Dataset commands keep the collector running.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import importlib
import os
import signal
import sys
import threading

from ..errors import SuflecaError

# Subcommand modules, in the order ``sufleca --help`` lists them.
COMMAND_MODULES = ("demo", "align", "predict", "fuse", "pool", "data", "train", "eval", "bench", "index",
                   "retrieve", "view", "depth")
# Commands that do one bounded piece of work in one process: the garbage collector pauses while they run.
ONE_SHOT_COMMANDS = frozenset({"align", "demo", "retrieve"})


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The full parser, or with ``only`` one command's (so ``sufleca align`` does not import the
    evaluation or training stacks just to parse its arguments)."""
    parser = argparse.ArgumentParser(prog="sufleca", description="9D CAD-to-image alignment (SUFLECA).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES if only is None else (only,):
        try:
            module = importlib.import_module(f"{__name__}.{name}")
        except ImportError as exc:  # a dependency of that command is missing: say so, keep the others
            if only is not None:
                raise SuflecaError(f"command {name!r} cannot start: {exc}") from None
            print(f"sufleca: command {name!r} unavailable: {exc}", file=sys.stderr)
            continue
        module.register(sub)
    return parser


class Terminated(BaseException):
    """Raised in the main thread by SIGTERM while a command runs (a BaseException, like
    KeyboardInterrupt, so that only clean-up code sees it on its way out)."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


@contextlib.contextmanager
def _collector_paused(pause: bool, exiting: bool):
    """Pause the cyclic garbage collector inside the block when ``pause`` (and it was running).
    On the way out, with ``exiting`` (the process ends next) every object is frozen first, so that
    neither the collector's catch-up nor the interpreter's last collection walks the heap; without
    it the collector is simply restored, so a caller of ``main`` in its own process sees no change."""
    was_enabled = gc.isenabled()
    if pause and was_enabled:
        gc.disable()
    try:
        yield
    finally:
        if exiting:
            gc.freeze()
        if pause and was_enabled:
            gc.enable()


def main(argv: list[str] | None = None, *, exiting: bool = False) -> int:
    """Run one command; its exit code. ``exiting``: the process ends when this returns (the console
    script), see ``_collector_paused``."""
    # torch's OpenMP threads spin while waiting; on a busy 2-core machine that slows every command
    # tenfold (measured). Passive waiting unless the user chose otherwise; torch is imported later.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser(argv[0] if argv and argv[0] in COMMAND_MODULES else None)
    except SuflecaError as exc:
        print(f"sufleca {argv[0]}: error: {exc}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    try:
        with _collector_paused(args.command in ONE_SHOT_COMMANDS, exiting):
            return int(args.func(args) or 0)
    except SuflecaError as exc:
        print(f"sufleca {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sufleca {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"sufleca {args.command}: terminated (SIGTERM)", file=sys.stderr)
        return 128 + signal.SIGTERM
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)


def entry() -> None:
    """The ``sufleca`` console script: ``main``, then every object frozen before the interpreter exits
    (its final collection would walk the whole heap of torch and numba for nothing)."""
    sys.exit(main(exiting=True))


if __name__ == "__main__":
    entry()
