"""``export-c``: write a spec as a standalone C99 library with an example program (docs/export_c.md)."""

from __future__ import annotations

import argparse

from halfcar_opt.cli_options import add_damper_option, add_spec_option, damper_choice
from halfcar_opt.outputs import add_force_option


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``export-c`` sub-command."""
    p = sub.add_parser(
        "export-c",
        help="export a spec as standalone C99 (RK4 step, channels, example)",
        description="Write a standalone C99 library for a spec and a damper law: the generated "
        "equations, a documented API (parameters, equilibrium start, one RK4 step, every "
        "output channel, the damper law), an example program (input CSV -> channel CSV), "
        "a Makefile and a CMakeLists.txt. Only the C standard library and libm are needed.",
    )
    add_spec_option(p)
    add_damper_option(p)
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="folder to write (created if missing; a non-empty folder needs --force, "
        "which replaces the export's files)",
    )
    add_force_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Export and print the files written and how to build and run them."""
    from halfcar_opt.export_c import export_c
    from halfcar_opt.outputs import check_folder, staged_folder

    out = check_folder(args.out, args.overwrite, "--out")
    damper = damper_choice(args.spec, args.damper)
    with staged_folder(out) as stage:
        export = export_c(args.spec, damper, stage)
    print(f"exported model '{export.prefix}' with damper law '{export.law.name}' to {out}:")
    for path in export.files:
        print(f"  {path.name}")
    columns = ",".join(["t", *(q.name for q in export.spec.inputs)])
    print(f"build and run:  make -C {out} && {out}/example INPUT.csv OUTPUT.csv [DT]")
    print(f"input columns:  {columns}")
    return 0
