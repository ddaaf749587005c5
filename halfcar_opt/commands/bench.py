"""``bench``: every engine speed figure in one run against the solve_ivp + lambdify baseline (CONVENTIONS §4)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``bench`` sub-command."""
    p = sub.add_parser("bench", help="benchmark every path against the SciPy/lambdify baseline, side by side",
                       description="Time the baseline (solve_ivp RK45 + sympy.lambdify), cvodes, rk4 warm and "
                       "cold, the simulate command, the RMS sweep and the exported C in one run, at matched "
                       "accuracy (median of --repeats), with the load average; saves machine and versions.")
    p.add_argument("--repeats", type=int, default=5, help="repetitions per timing, median taken (default 5)")
    p.add_argument("--json", type=Path, default=None,
                   help="where to write the figures (default benchmarks/results/bench.json in the repository)")
    p.add_argument("--no-export-c", action="store_true", help="skip the exported-C steps/s measurement")
    p.set_defaults(func=run)


def _fmt_ms(entry: dict) -> str:
    return f"{entry['seconds'] * 1e3:9.2f} ms"


def run(args: argparse.Namespace) -> int:
    """Run and print the benchmark; write the JSON."""
    from halfcar_opt.bench.benchmark import RESULTS, TARGETS, run_benchmark
    from halfcar_opt.errors import UserError

    if args.repeats < 1:
        raise UserError(f"--repeats must be at least 1, got {args.repeats}")
    r = run_benchmark(repeats=args.repeats, export_c=not args.no_export_c)
    print(f"\n{'path':24s} {'setting':24s} {'error':>9s} {'median':>12s} {'vs baseline':>12s}")
    for key in ("baseline", "cvodes", "rk4_warm", "rk4_previous_casadi", "rk4_cold", "rk4_first_run",
                "simulate_cli_rk4", "simulate_cli_cvodes", "sweep"):
        e = r[key]
        ratio = "1x" if key == "baseline" else ("not reached" if e.get("speedup", 0) is None
                                                else f"{e['speedup']:.0f}x" if "speedup" in e else "")
        err = f"{e['error']:.2e}" if "error" in e else ""
        print(f"{key:24s} {e.get('setting', ''):24s} {err:>9s} {_fmt_ms(e)} {ratio:>12s}")
    if "exported_c" in r:
        for label, e in r["exported_c"]["results"].items():
            print(f"{label:24s} {e['flags']:24s} {'':9s} {e['steps_per_s_wall'] / 1e6:9.2f} M steps/s wall, "
                  f"{e['steps_per_s_cpu'] / 1e6:.2f} CPU")
    print(f"targets (quiet machine): {TARGETS}; 1-minute load average {r['load_average_1min'][0]:.1f} -> "
          f"{r['load_average_1min'][1]:.1f} on {r['machine']['cpus']} cores")
    out = args.json or RESULTS
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(r, indent=2) + "\n")
    print(f"wrote {out}")
    return 0
