"""``export-fmu``: build an FMI 2.0 FMU (Model Exchange + Co-Simulation) of a spec (docs/export_fmu.md)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from halfcar_opt.cli_options import add_damper_option, add_spec_option, damper_choice
from halfcar_opt.outputs import add_force_option


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``export-fmu`` sub-command."""
    p = sub.add_parser(
        "export-fmu",
        help="export a spec as an FMI 2.0 FMU (Model Exchange + Co-Simulation)",
        description="Build an FMI 2.0 FMU for a spec and a damper law from the same C as "
        "export-c: Model Exchange and Co-Simulation (RK4 substeps in doStep) in one file, "
        "every spec parameter a tunable FMU parameter, inputs and outputs with the spec's "
        "units and descriptions. The binary is compiled with the system C compiler for "
        "this platform (linux64); the C sources ship inside the FMU too.",
    )
    add_spec_option(p)
    add_damper_option(p)
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="FILE.fmu",
        help="the FMU file to write (an existing file needs --force)",
    )
    add_force_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Build the FMU and print what it holds and how to run it."""
    from halfcar_opt.export_c.fmu import CS_STEP_MAX, export_fmu
    from halfcar_opt.outputs import atomic_file, check_file

    out = check_file(args.out, args.overwrite, "--out", ("fmu",))
    assert out is not None  # --out is required
    damper = damper_choice(args.spec, args.damper)
    with atomic_file(out) as tmp:  # the FMU under its name only once it is complete
        export = replace(export_fmu(args.spec, damper, tmp), path=out)
    print(
        f"wrote {export.path}: FMI 2.0 Model Exchange + Co-Simulation FMU of '{export.identifier}' "
        f"with damper law '{export.law.name}', binary for {export.platform}"
    )
    print(
        f"inputs:      {', '.join(f'u.{q.name} [{q.unit}]' for q in export.spec.inputs) or 'none'}"
    )
    print(
        f"outputs:     y.<channel> for {len(export.spec.outputs)} channels "
        f"({', '.join(y.name for y in export.spec.outputs[:4])}, ...)"
    )
    print(
        f"parameters:  p.<name> (tunable), cs_step_max = {CS_STEP_MAX:g} s (RK4 substep bound of doStep)"
    )
    print(f"check it:    python -c \"import fmpy; fmpy.dump('{export.path}')\"")
    return 0
