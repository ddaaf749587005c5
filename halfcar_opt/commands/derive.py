"""``derive``: regenerate ``generated/`` from specs, or ``--check`` that it is up to date.

Where it writes without ``--out`` (docs/derive.md): inside a source checkout (``pyproject.toml``
and ``.git`` next to the package) into the committed ``generated/``, which ``derive`` exists to
regenerate; in an installed package into the user cache ``$HALFCAR_OPT_CACHE/generated`` (default
``~/.cache/halfcar_opt/generated``), never into the installed package.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from halfcar_opt.outputs import add_force_option


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``derive`` sub-command."""
    p = sub.add_parser(
        "derive",
        help="derive equations from specs and regenerate generated/",
        description="Derive the equations of motion of each spec (Lagrange, SymPy) and "
        "write the Python, C and Markdown backends into generated/<model>/.",
    )
    p.add_argument(
        "specs",
        nargs="*",
        metavar="SPEC",
        help="spec names (halfcar, quartercar, ...) or .toml paths; default: every shipped spec",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="write nothing; exit 1 naming the stale files if generated/ does not match its specs",
    )
    p.add_argument(
        "--out",
        default=None,
        help="output folder (default: generated/ in a source checkout, else the user cache "
        "$HALFCAR_OPT_CACHE/generated); a non-empty --out folder needs --force",
    )
    add_force_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Generate or check; returns 1 when ``--check`` finds stale files."""
    from derive.generate import GENERATED_DIR, generate, shipped_specs, stale_files, write
    from halfcar_opt.engine.progress import DELAY, bar
    from halfcar_opt.outputs import cache_dir, check_folder

    if args.out is not None:
        out_dir = Path(args.out) if args.check else check_folder(args.out, args.overwrite, "--out")
    elif args.check or in_source_checkout(GENERATED_DIR):
        out_dir = GENERATED_DIR
    else:
        out_dir = cache_dir() / "generated"
        print(
            f"note: installed package, writing into the user cache {out_dir} (use --out to choose)"
        )
    specs = args.specs or shipped_specs()
    stale_all = []
    with bar(len(specs), "derive", "spec", delay=DELAY) as progress:  # on a terminal, after 5 s
        for spec in specs:
            gen = generate(spec)
            if args.check:
                stale = stale_files(gen, out_dir)
                stale_all += stale
                state = f"STALE ({len(stale)} file(s))" if stale else "up to date"
                print(f"{gen.spec.name}: {state}")
            else:
                written = write(gen, out_dir)
                print(
                    f"{gen.spec.name}: derived and generated in {gen.seconds:.2f} s, "
                    f"{len(written)} of {len(gen.files)} file(s) changed in {out_dir / gen.spec.name}"
                )
            progress.update(1)
    if stale_all:
        print("stale generated files (run `python -m halfcar_opt derive` and commit):")
        for path in stale_all:
            print(f"  {path}")
        return 1
    return 0


def in_source_checkout(generated_dir: Path) -> bool:
    """True when ``generated_dir``'s parent holds ``pyproject.toml`` and ``.git`` (a source checkout)."""
    root = generated_dir.resolve().parent
    return (root / "pyproject.toml").is_file() and (root / ".git").exists()
