"""``fit damper FILE``: fit damper force-velocity laws to bench data (see docs/fit_damper.md).

The lead wires it under ``fit``: ``register_damper(fit_subparsers)`` adds the ``damper``
sub-sub-command, whose ``func`` is :func:`run_damper`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

MAX_ORDER = 15  # monomials beyond this are too ill-conditioned to fit in double precision


def _order(text: str) -> int | None:
    """``--order``: an integer 0..MAX_ORDER, or ``auto`` (None: cross-validated choice)."""
    if text == "auto":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected an integer >= 0 or 'auto', got {text!r}"
        ) from None
    if not 0 <= value <= MAX_ORDER:
        raise argparse.ArgumentTypeError(
            f"expected an integer from 0 to {MAX_ORDER} or 'auto', got {text!r} (higher-order polynomials "
            "are ill-conditioned; the seed uses 7)"
        )
    return value


def register_damper(fit_subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``damper`` to the sub-parsers of a ``fit`` parser; returns the new parser."""
    from halfcar_opt.fit.damper_options import (
        CONSTRAINTS,
        DISPLACEMENT_UNITS,
        FORCE_UNITS,
        VELOCITY_UNITS,
    )
    from halfcar_opt.outputs import add_force_option

    p = fit_subparsers.add_parser(
        "damper",
        help="fit damper laws F(v) to bench data (pairs or time series)",
        description="Fit linear, polynomial, constrained and (when the force shows memory) "
        "Bouc-Wen damper laws to velocity/force pairs or a bench time series; print a table, "
        "write a damper law for simulate and the optimiser.",
    )
    p.add_argument(
        "file",
        metavar="FILE",
        help="bench data: CSV with a header row, Parquet, MATLAB .mat or MDF4 (docs/recordings.md)",
    )
    g = p.add_argument_group("columns and units (guessed when not given)")
    g.add_argument("--velocity", metavar="COL", help="velocity column (guess: v, vel, velocity)")
    g.add_argument("--force", metavar="COL", help="force column (guess: F, force)")
    g.add_argument("--displacement", metavar="COL", help="displacement column (guess: D, x, disp)")
    g.add_argument(
        "--voltage",
        metavar="COL",
        help="control-voltage column [V] of an MR damper: also fit the voltage-dependent "
        "Bouc-Wen law (bouc_wen_voltage), which --out-spec then writes",
    )
    g.add_argument("--time", metavar="COL", help="time column [s] (guess: t, time)")
    g.add_argument(
        "--map", metavar="OLD=NEW,...", help="rename columns first, e.g. Kraft=F,Geschw=v"
    )
    g.add_argument(
        "--fs",
        type=float,
        metavar="HZ",
        help="sampling frequency of a time series without a time column",
    )
    g.add_argument("--velocity-unit", choices=list(VELOCITY_UNITS), default="m/s")
    g.add_argument("--force-unit", choices=list(FORCE_UNITS), default="N")
    g.add_argument("--displacement-unit", choices=list(DISPLACEMENT_UNITS), default="m")
    g.add_argument(
        "--differentiate",
        action="store_true",
        help="velocity from the displacement even when a velocity column exists",
    )
    g.add_argument(
        "--cutoff",
        type=float,
        metavar="HZ",
        help="low-pass cutoff of the differentiator (default fs/10)",
    )
    m = p.add_argument_group("models")
    m.add_argument(
        "--order",
        type=_order,
        default=7,
        metavar="N|auto",
        help="polynomial order (default 7 as the seed), or auto: cross-validated",
    )
    m.add_argument(
        "--constraint",
        choices=list(CONSTRAINTS),
        default="none",
        help="passive (F v >= 0), monotone (dF/dv >= 0), split (compression and "
        "rebound polynomials); the constrained fit becomes the law written",
    )
    m.add_argument(
        "--cycles",
        action="store_true",
        help="sinusoidal test: fit per-half-cycle peak force against peak velocity",
    )
    m.add_argument(
        "--no-dynamic",
        action="store_true",
        help="do not fit a Bouc-Wen law even when hysteresis is detected",
    )
    m.add_argument(
        "--validate",
        metavar="FILE2",
        help="score every model on a second record (same columns and units)",
    )
    o = p.add_argument_group("output")
    o.add_argument("--out-law", metavar="FILE.toml", help="damper law for simulate/optimise")
    o.add_argument("--out-dynamic", metavar="FILE.toml", help="the Bouc-Wen fit ([dynamic])")
    o.add_argument(
        "--out-spec",
        metavar="FILE.toml",
        help="the Bouc-Wen fit as a bench spec (simulate --inputs and export-c run it)",
    )
    o.add_argument("--plot", metavar="FILE.png", help="force-velocity figure")
    o.add_argument("--json", metavar="FILE", help="models, hysteresis evidence, validation")
    o.add_argument("--table", metavar="FILE.csv", help="the fit table as CSV")
    add_force_option(o, ("--overwrite",))
    p.set_defaults(func=run_damper)
    return p


def run_damper(args: argparse.Namespace) -> int:
    """Run ``fit damper``; user mistakes raise UserError (exit code 2 in the CLI)."""
    import numpy as np

    from halfcar_opt.engine.progress import Steps
    from halfcar_opt.engine.recording import parse_map
    from halfcar_opt.errors import UserError, numerical_warnings
    from halfcar_opt.fit import damper_report as report
    from halfcar_opt.fit.damper import cycle_peaks, fit_damper, load_bench, validate
    from halfcar_opt.outputs import atomic_file, check_file, check_plot
    from halfcar_opt.results import dumps, write_csv

    outs = {
        "law": check_file(args.out_law, args.overwrite, "--out-law"),
        "dynamic": check_file(args.out_dynamic, args.overwrite, "--out-dynamic"),
        "spec": check_file(args.out_spec, args.overwrite, "--out-spec"),
        "plot": check_plot(args.plot, args.overwrite),
        "json": check_file(args.json, args.overwrite, "--json"),
        "table": check_file(args.table, args.overwrite, "--table"),
    }
    options = {
        "velocity": args.velocity,
        "force": args.force,
        "displacement": args.displacement,
        "velocity_unit": args.velocity_unit,
        "force_unit": args.force_unit,
        "displacement_unit": args.displacement_unit,
        "differentiate_displacement": args.differentiate,
        "cutoff": args.cutoff,
        "voltage": args.voltage,
    }
    rename = parse_map(args.map) if args.map else None
    bench = load_bench(args.file, time=args.time, fs=args.fs, rename=rename, **options)
    series = bench if bench.is_series else None
    fit_data = cycle_peaks(bench) if args.cycles else bench
    numerics: list[str] = []
    with Steps("fit damper") as progress:  # a bar with the time left, on a terminal after 5 s
        try:
            with numerical_warnings(numerics):
                result = fit_damper(
                    fit_data,
                    order=args.order,
                    constraint=args.constraint,
                    series=series,
                    bouc_wen=not args.no_dynamic,
                    progress=progress,
                )
        except np.linalg.LinAlgError as exc:
            raise UserError(
                f"{args.file}: the least-squares fit failed numerically ({exc}); check the "
                "columns' units and magnitudes"
            ) from None
        lo, hi = fit_data.velocity_range
        if not np.all(np.isfinite(result.primary.law.force(np.linspace(lo, hi, 201)))):
            raise UserError(
                f"{args.file}: the fitted law '{result.primary.name}' is not finite over "
                f"[{lo:g}, {hi:g}] m/s; nothing written (check the data for outliers)"
            )
        if args.validate:
            progress(f"validation on {Path(args.validate).name}", 1)
            other = load_bench(args.validate, time=args.time, fs=args.fs, rename=rename, **options)
            with numerical_warnings(numerics):
                validate(result, cycle_peaks(other) if args.cycles else other)
    if numerics:
        result.notes.append(
            "numerical warnings during the fit (handled; the reported numbers are "
            "finite): " + "; ".join(numerics)
        )
    print(report.format_report(result))
    dynamic = next((m for m in result.models if m.dynamic is not None), None)
    # the spec carries the voltage-dependent law when it was fitted (--voltage), else the plain one
    spec_law = next((m for m in result.models if m.kind == "bouc_wen_voltage"), dynamic)
    for key, option in (("dynamic", "--out-dynamic"), ("spec", "--out-spec")):
        if outs[key] and (dynamic is None or series is None):
            raise UserError(
                f"{option}: no dynamic law was fitted (no hysteresis detected, "
                "pairs data, or --no-dynamic)"
            )
    writers = {
        "law": lambda path: report.write_law(path, result),
        "dynamic": lambda path: report.write_dynamic(path, dynamic),
        "spec": lambda path: report.write_dynamic_spec(
            path, spec_law, series, str(args.file), stem=Path(args.out_spec).stem
        ),
        "plot": lambda path: report.plot_fit(path, result, fit_data, series),
        "json": lambda path: path.write_text(
            dumps("fit damper", report.to_json(result)), encoding="utf-8"
        ),
        "table": lambda path: write_csv(path, report.fit_table(result), report.TABLE_UNITS),
    }
    for key, path in outs.items():
        if path:
            with atomic_file(path) as tmp:
                writers[key](tmp)
            print(f"wrote {path}")
    return 0
