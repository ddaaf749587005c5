"""``bench``: engine speed against the solve_ivp + lambdify baseline (docs/conventions.md §4)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from halfcar_opt.outputs import add_force_option


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``bench`` sub-command."""
    p = sub.add_parser("bench", help="benchmark the integrators against the SciPy/lambdify baseline",
                       description="Time cvodes, compiled rk4 and the RMS sweep against solve_ivp RK45 "
                       "with a sympy.lambdify right-hand side, at matched accuracy (median of --repeats).")
    p.add_argument("--repeats", type=int, default=5, help="repetitions per timing, median taken (default 5)")
    p.add_argument("--json", type=Path, help="write the figures, machine and versions to this JSON file")
    add_force_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run and print the benchmark; write JSON if asked."""
    from halfcar_opt.bench.benchmark import run_benchmark
    from halfcar_opt.errors import UserError
    from halfcar_opt.outputs import check_file, write_text

    json_out = check_file(args.json, args.overwrite, "--json")
    if args.repeats < 1:
        raise UserError(f"--repeats must be at least 1, got {args.repeats}")
    result = run_benchmark(repeats=args.repeats)
    print(f"speed-up vs baseline: cvodes {result['cvodes']['speedup']:.0f}x, rk4 {result['rk4']['speedup']:.0f}x; "
          f"sweep {result['sweep']['seconds']:.2f} s")
    if json_out:
        write_text(json_out, json.dumps(result, indent=2))
        print(f"wrote {json_out}")
    return 0
