"""``bench``: every engine speed figure in one run against the solve_ivp + lambdify baseline (docs/conventions.md §4)."""

from __future__ import annotations

import argparse
from pathlib import Path

from halfcar_opt.outputs import add_force_option


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``bench`` sub-command."""
    p = sub.add_parser(
        "bench",
        help="benchmark every path against the SciPy/lambdify baseline, side by side",
        description="Time the baseline (solve_ivp RK45 + sympy.lambdify), cvodes, rk4 and dp5 warm "
        "and cold, the simulate command, the RMS sweep, the exported C and every other registered "
        "case in one run, at matched accuracy (median of --repeats), with the load average; saves "
        "machine and versions.",
    )
    p.add_argument(
        "--repeats", type=int, default=5, help="repetitions per timing, median taken (default 5)"
    )
    p.add_argument(
        "--json",
        type=Path,
        default=None,
        help="where to write the figures (default: a new benchmarks/results/bench-<UTC time>.json "
        "in the repository; an existing file needs --force)",
    )
    p.add_argument(
        "--only",
        default=None,
        metavar="CASE[,CASE]",
        help="run only these cases (comma list of keys, e.g. dp5_warm,sweep; the baseline is "
        "measured when one of them is compared with it)",
    )
    p.add_argument(
        "--no-export-c", action="store_true", help="skip the exported-C steps/s measurement"
    )
    add_force_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run and print the benchmark; write the JSON."""
    from halfcar_opt.bench.benchmark import RESULTS, format_table, run_benchmark
    from halfcar_opt.bench.cases import results_path
    from halfcar_opt.errors import UserError
    from halfcar_opt.outputs import check_file
    from halfcar_opt.results import write_json

    json_out = check_file(args.json, args.overwrite, "--json")
    if args.repeats < 1:
        raise UserError(f"--repeats must be at least 1, got {args.repeats}")
    only = [k.strip() for k in args.only.split(",") if k.strip()] if args.only else None
    r = run_benchmark(repeats=args.repeats, export_c=not args.no_export_c, only=only)
    print("\n" + format_table(r))
    out = json_out or results_path(RESULTS)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, "bench", r)
    print(f"wrote {out}")
    return 0
