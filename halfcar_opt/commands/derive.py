"""``derive``: regenerate ``generated/`` from specs, or ``--check`` that it is up to date."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``derive`` sub-command."""
    p = sub.add_parser("derive", help="derive equations from specs and regenerate generated/",
                       description="Derive the equations of motion of each spec (Lagrange, SymPy) and "
                       "write the Python, C and Markdown backends into generated/<model>/.")
    p.add_argument("specs", nargs="*", metavar="SPEC",
                   help="spec names (halfcar, quartercar, ...) or .toml paths; default: every shipped spec")
    p.add_argument("--check", action="store_true",
                   help="write nothing; exit 1 naming the stale files if generated/ does not match its specs")
    p.add_argument("--out", type=Path, default=None,
                   help="output directory (default: the package's generated/)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Generate or check; returns 1 when ``--check`` finds stale files."""
    from derive.generate import GENERATED_DIR, generate, shipped_specs, stale_files, write

    out_dir = args.out or GENERATED_DIR
    specs = args.specs or shipped_specs()
    stale_all = []
    for spec in specs:
        gen = generate(spec)
        if args.check:
            stale = stale_files(gen, out_dir)
            stale_all += stale
            state = f"STALE ({len(stale)} file(s))" if stale else "up to date"
            print(f"{gen.spec.name}: {state}")
        else:
            written = write(gen, out_dir)
            print(f"{gen.spec.name}: derived and generated in {gen.seconds:.2f} s, "
                  f"{len(written)} of {len(gen.files)} file(s) changed in {out_dir / gen.spec.name}")
    if stale_all:
        print("stale generated files (run `python -m halfcar_opt derive` and commit):")
        for path in stale_all:
            print(f"  {path}")
        return 1
    return 0
