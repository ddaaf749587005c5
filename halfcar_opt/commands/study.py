"""``study damping``: sweeps of a damper-law parameter x speeds x roads (see docs/study_damping.md)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``study`` with ``damping``."""
    from halfcar_opt.optimize.ride_options import add_ride_options
    from halfcar_opt.outputs import add_force_option

    st = subparsers.add_parser("study", help="parameter studies (damping sweeps)",
                               description="Sweeps over damper-law parameters, speeds and roads.")
    sub = st.add_subparsers(dest="what", metavar="WHAT", required=True)
    d = sub.add_parser("damping", help="comfort / road holding / travel over a damping grid",
                       description="RK4 runs over parameter x speed x road, in parallel (CasADi "
                       "thread map) or on a Dask cluster: carpet plots, Pareto fronts and the best "
                       "parameter per speed.")
    d.add_argument("--parameter", choices=("c", "scale"), default="c",
                   help="c: linear damper F = c v [N s/m]; scale: s * BASE law [-] [default c]")
    d.add_argument("--base-law", default="paper", metavar="LAW",
                   help="law scaled by --parameter scale: paper, linear or a TOML file [default paper]")
    d.add_argument("--values", default="500:8000:16", metavar="A:B:N|LIST",
                   help="parameter values [default 500:8000:16]")
    d.add_argument("--speeds", default="2.5,5,7.5,10", metavar="A:B:N|LIST",
                   help="speeds [m/s] [default 2.5,5,7.5,10]")
    d.add_argument("--roads", default="bump", metavar="LIST",
                   help="comma-separated roads: bump, sine, iso8608:<A..H>, CSV [default bump]")
    add_ride_options(d)
    r = d.add_argument_group("runner")
    r.add_argument("--runner", choices=("threads", "dask"), default="threads",
                   help="threads: this process, CasADi thread map; dask: a Dask cluster "
                   "[default threads]")
    r.add_argument("--scheduler", metavar="ADDRESS",
                   help="existing Dask scheduler (implies --runner dask), e.g. tcp://host:8786")
    r.add_argument("--workers", type=int, default=0, metavar="N",
                   help="threads, or local Dask worker processes [default: CPU count]")
    o = d.add_argument_group("output")
    o.add_argument("--out", metavar="FILE.csv", help="one row per run")
    o.add_argument("--plot", metavar="FILE.png", help="carpet plots and Pareto fronts")
    o.add_argument("--json", metavar="FILE", help="best parameter per speed, grid, timings")
    add_force_option(o)
    d.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``study damping``."""
    import time

    from halfcar_opt.errors import UserError
    from halfcar_opt.limits import check_runs
    from halfcar_opt.optimize.report import markdown_table, plot_sweep
    from halfcar_opt.optimize.ride_options import grid_step, ride_spec
    from halfcar_opt.optimize.sweep import (
        UNITS,
        SweepSpec,
        best_per_speed,
        parse_range,
        run_dask,
        run_local,
    )
    from halfcar_opt.outputs import atomic_file, check_file, check_plot
    from halfcar_opt.results import write_csv, write_json

    out = check_file(args.out, args.overwrite, "--out")
    plot = check_plot(args.plot, args.overwrite)
    json_out = check_file(args.json, args.overwrite, "--json")
    if args.workers < 0:
        raise UserError(f"--workers must be >= 0, got {args.workers}")
    roads = tuple(r.strip() for r in args.roads.split(",") if r.strip())
    sweep = SweepSpec(args.parameter, parse_range(args.values, "--values"),
                      parse_range(args.speeds, "--speeds"), roads, base_law=args.base_law,
                      dt=grid_step(args), t_end=args.duration, spec=ride_spec(args))
    check_runs(sweep.size, f"--values ({len(sweep.values)}) x --speeds ({len(sweep.speeds)}) x "
               f"--roads ({len(roads)})")
    t0 = time.perf_counter()
    if args.runner == "dask" or args.scheduler:
        df = run_dask(sweep, args.scheduler, args.workers)
        runner = f"dask ({args.scheduler or 'local cluster'})"
    else:
        df = run_local(sweep, args.workers)
        runner = "threads"
    elapsed = time.perf_counter() - t0
    best = best_per_speed(sweep, df)
    print(f"study damping: {sweep.size} runs ({len(sweep.values)} {args.parameter} x "
          f"{len(sweep.speeds)} speeds x {len(roads)} roads) in {elapsed:.2f} s, {runner}")
    print(markdown_table(list(best.columns), best.to_numpy().tolist()))
    if out:
        write_csv(out, df, UNITS)
        print(f"wrote {out}")
    if plot:
        with atomic_file(plot) as tmp:
            plot_sweep(df, best, args.parameter, tmp)
        print(f"wrote {plot}")
    if json_out:
        write_json(json_out, "study damping", {"parameter": args.parameter, "runs": sweep.size, "runner": runner,
                                               "elapsed_s": elapsed, "spec": sweep.spec.describe(),
                                               "dt": sweep.dt, "values": list(sweep.values),
                                               "speeds": list(sweep.speeds), "roads": list(roads),
                                               "best_per_speed": best.to_dict(orient="records"),
                                               "pareto_runs": int(df["pareto"].sum()),
                                               "feasible_runs": int(df["feasible"].sum())})
    return 0
