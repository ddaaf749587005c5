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
        description="Time the baseline (solve_ivp RK45 + sympy.lambdify), cvodes, rk4 warm and "
        "cold, the simulate command, the RMS sweep and the exported C in one run, at matched "
        "accuracy (median of --repeats), with the load average; saves machine and versions.",
    )
    p.add_argument(
        "--repeats", type=int, default=5, help="repetitions per timing, median taken (default 5)"
    )
    p.add_argument(
        "--json",
        type=Path,
        default=None,
        help="where to write the figures (default benchmarks/results/bench.json in the repository, "
        "replaced on every run: it is the benchmark's tracked result; another existing file needs --force)",
    )
    p.add_argument(
        "--no-export-c", action="store_true", help="skip the exported-C steps/s measurement"
    )
    add_force_option(p)
    p.set_defaults(func=run)


def _fmt_ms(seconds: float) -> str:
    return f"{seconds * 1e3:9.2f} ms"


def run(args: argparse.Namespace) -> int:
    """Run and print the benchmark; write the JSON."""
    from halfcar_opt.bench.benchmark import RESULTS, TARGETS, run_benchmark
    from halfcar_opt.errors import UserError
    from halfcar_opt.outputs import check_file
    from halfcar_opt.results import write_json

    json_out = check_file(args.json, args.overwrite, "--json")
    if args.repeats < 1:
        raise UserError(f"--repeats must be at least 1, got {args.repeats}")
    r = run_benchmark(repeats=args.repeats, export_c=not args.no_export_c)
    print(
        f"\n{'path':22s} {'setting':22s} {'error':>9s} {'wall':>12s} {'CPU':>12s} {'vs baseline wall, CPU':>22s}"
    )
    for key in (
        "baseline",
        "cvodes",
        "rk4_warm",
        "rk4_previous_casadi",
        "rk4_cold",
        "rk4_first_run",
        "simulate_cli_rk4",
        "simulate_cli_cvodes",
        "sweep",
    ):
        e = r[key]
        if key == "baseline":
            ratio = "1x"
        elif "speedup" not in e:
            ratio = ""
        elif e["speedup"] is None:
            ratio = "accuracy not reached"
        else:
            ratio = f"{e['speedup']:.0f}x, {e['speedup_cpu']:.0f}x"
        err = f"{e['error']:.2e}" if "error" in e else ""
        print(
            f"{key:22s} {e.get('setting', '')[:22]:22s} {err:>9s} {_fmt_ms(e['seconds'])} "
            f"{_fmt_ms(e['cpu_seconds'])} {ratio:>22s}"
        )
    if "exported_c" in r:
        for label, e in r["exported_c"]["results"].items():
            print(
                f"{label:22s} {e['flags'][:22]:22s} {'':9s} {e['steps_per_s_wall'] / 1e6:9.2f} M steps/s wall, "
                f"{e['steps_per_s_cpu'] / 1e6:.2f} M steps/s CPU"
            )
    print(
        f"targets (quiet machine): {TARGETS}; 1-minute load average {r['load_average_1min'][0]:.1f} -> "
        f"{r['load_average_1min'][1]:.1f} on {r['machine']['cpus']} cores"
    )
    out = json_out or RESULTS
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, "bench", r)
    print(f"wrote {out}")
    return 0
