"""Command-line dispatcher: one sub-command per module in :mod:`halfcar_opt.commands`."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from derive.errors import SpecError
from halfcar_opt.errors import UserError

#: Sub-command modules, in the order ``--help`` lists them.
COMMAND_MODULES = [
    "halfcar_opt.commands.derive",
    "halfcar_opt.commands.simulate",
    "halfcar_opt.commands.paper",
    "halfcar_opt.commands.fit",
    "halfcar_opt.commands.optimize",
    "halfcar_opt.commands.study",
    "halfcar_opt.commands.export_c",
    "halfcar_opt.commands.export_fmu",
    "halfcar_opt.commands.diagnose",
    "halfcar_opt.commands.prove",
    "halfcar_opt.commands.bench",
]

EXIT_USER_ERROR = 2


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every registered sub-command."""
    parser = argparse.ArgumentParser(
        prog="python -m halfcar_opt",
        description="Symbolic half-car suspension models: derivation, simulation, "
        "fitting, optimal damping and C export.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv``, run the command, and turn user errors into exit code 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USER_ERROR
    import time

    t0 = time.perf_counter()
    try:
        code = int(args.func(args) or 0)
        # one honest wall-clock time for the whole command (model loading, compiling, writing)
        print(
            f"{args.command}{' ' + args.what if getattr(args, 'what', None) else ''}: "
            f"{time.perf_counter() - t0:.1f} s in all",
            file=sys.stderr,
        )
        return code
    except (UserError, SpecError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except BrokenPipeError:  # output piped into head & co.
        return 0
    except OSError as exc:  # a file the user named cannot be read or written
        name = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {name}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
