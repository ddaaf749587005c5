"""``simulate``: one run of a spec over a road at a speed with a damper law; CSV and plot out."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from halfcar_opt.cli_options import add_damper_option, add_spec_option
from halfcar_opt.outputs import add_force_option


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``simulate`` sub-command."""
    p = sub.add_parser(
        "simulate",
        help="simulate one run (road, speed, damper) and write channels",
        description="Simulate a spec over a road at constant forward speed with a damper "
        "law. Writes column t then every output channel (docs/conventions.md §2).",
    )
    add_scenario_options(p)
    p.add_argument(
        "--seat",
        default=None,
        metavar="SEAT:FLOOR",
        help="also print ISO 2631-1 Wk a_w, VDV, MTVV of the acceleration output SEAT "
        "and its SEAT value [%%] against FLOOR (an input or output height, or a *_acc "
        "channel), e.g. seat_acc:floor",
    )
    p.add_argument("--out", type=Path, help="write the channels to this CSV file")
    p.add_argument("--plot", type=Path, help="write a time-history plot (.png, .pdf, .svg, ...)")
    add_force_option(p)
    p.set_defaults(func=run)


def add_scenario_options(p: argparse.ArgumentParser) -> None:
    """Options shared by commands that describe one run."""
    add_spec_option(p)
    p.add_argument(
        "--road",
        default="bump",
        help="bump | sine | iso8608:CLASS (A-H) | path to a road file with "
        "x,w columns: CSV, Parquet, MATLAB .mat or MDF4 (default bump)",
    )
    p.add_argument(
        "--map",
        metavar="OLD=NEW,...",
        default=None,
        help="rename the columns of the road file (or of the --inputs recording) first, "
        "e.g. distance=x,height=w",
    )
    p.add_argument("--bump-height", type=float, default=0.03, help="bump height [m] (default 0.03)")
    p.add_argument("--bump-width", type=float, default=1.0, help="bump width [m] (default 1.0)")
    p.add_argument(
        "--bump-position",
        type=float,
        default=5.0,
        help="bump centre along the road [m] (default 5)",
    )
    p.add_argument(
        "--phases",
        default=None,
        help="sine road phases [rad]: comma list of 5 values, or 'random' "
        "(seeded by --seed); default all zero",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed for random phases and ISO 8608 roads (default 0)"
    )
    p.add_argument("--speed", type=float, default=5.0, help="forward speed [m/s] (default 5)")
    add_damper_option(p)
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="simulated time [s] (default: bump: until the rear wheel is past it + 3 s; else 10 s)",
    )
    p.add_argument("--dt", type=float, default=1e-3, help="output step [s] (default 0.001)")
    p.add_argument(
        "--integrator",
        default="cvodes",
        choices=["cvodes", "rk4", "dp5", "rk45"],
        help="cvodes (adaptive, default), rk4 (fixed step = dt), dp5 (Dormand-Prince 5th order, "
        "fixed step = dt, compiled), rk45 (SciPy, the seed's method)",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a spec parameter (repeatable), e.g. --param I=1300",
    )
    p.add_argument(
        "--inputs",
        default=None,
        metavar="FILE.csv",
        help="run on a recording of the model's inputs (columns t and the input names; "
        "a driven point's rate is differentiated when missing) instead of a road",
    )
    p.add_argument(
        "--initial",
        action="append",
        default=[],
        metavar="STATE=VALUE",
        help="start with a state entry set (repeatable), e.g. a free coordinate --initial x=0.1",
    )


def scenario_from_args(args: argparse.Namespace):
    """A :class:`~halfcar_opt.engine.scenario.Scenario` from parsed options."""
    from halfcar_opt.engine.scenario import Scenario, check_numbers
    from halfcar_opt.errors import UserError

    def pairs(items: list[str], option: str) -> dict[str, float]:
        out = {}
        for item in items:
            name, eq, value = item.partition("=")
            try:
                out[name.strip()] = float(value)
            except ValueError:
                raise UserError(
                    f"{option} expects NAME=VALUE with a number, got '{item}'"
                ) from None
            if not eq:
                raise UserError(f"{option} expects NAME=VALUE, got '{item}'")
        return out

    params = pairs(args.param, "--param")
    check_numbers(args.speed, args.dt, args.duration)
    return Scenario(
        spec=args.spec,
        road=args.road,
        speed=args.speed,
        damper=args.damper,  # None: the rule of engine.scenario.damper_for
        duration=args.duration,
        dt=args.dt,
        integrator=args.integrator,
        params=params,
        road_options={
            "bump_height": args.bump_height,
            "bump_width": args.bump_width,
            "bump_position": args.bump_position,
            "phases": args.phases,
            "seed": args.seed,
            "rename": args.map,
        },
        inputs=args.inputs,
        initial=pairs(args.initial, "--initial"),
    )


def run(args: argparse.Namespace) -> int:
    """Simulate, print a channel summary, write CSV/plot."""
    from halfcar_opt.outputs import atomic_file, check_file, check_plot

    out = check_file(args.out, args.overwrite, "--out")
    plot = check_plot(args.plot, args.overwrite)
    sc = scenario_from_args(args)
    from halfcar_opt.engine.metrics import summary_text
    from halfcar_opt.engine.run_metrics import headline_metrics, liftoff_messages, seat_metrics
    from halfcar_opt.engine.scenario import build_simulator, start_state
    from halfcar_opt.results import write_csv

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sim, p, law = build_simulator(sc)
        result = sim.run(p, speed=sc.speed, x0=start_state(sim, p, sc))
    for w in caught:
        if issubclass(w.category, UserWarning):
            print(f"warning: {w.message}")
    for message in liftoff_messages(result, sim.model, p):
        print(f"warning: {message}")
    road = getattr(sim.excitation, "road", None)
    where = f"inputs {sc.inputs}" if sc.inputs else f"road {sc.road} at {sc.speed:g} m/s"
    step = float(result.t[1] - result.t[0])
    damper = f"damper {law.name}" if "damper" in sim.model.port_types else "no damper port"
    print(
        f"{sim.model.name}: {where}, {damper}, {sc.integrator}, {result.t[-1]:g} s at dt {step:g} s"
    )
    print(summary_text(dict(zip(result.outputs, result.Y, strict=True))))
    headline = headline_metrics(result, sim.model, p, road, sc.speed)
    if args.seat:
        seat, _, floor = args.seat.partition(":")
        headline |= seat_metrics(result, sim.model, seat.strip(), floor.strip())
    for name, value in headline.items():
        print(f"{name}: {value:.4g}")
    if out:
        write_csv(
            out,
            result.frame(),
            {"t": "s", **dict(zip(sim.model.outputs, sim.model.output_units, strict=True))},
        )
        print(f"wrote {out}")
    if plot:
        from halfcar_opt.plots.run import plot_runs  # matplotlib: only when a plot is asked for

        with atomic_file(plot) as tmp:
            plot_runs({law.name: result}, tmp, title=f"{sim.model.name}, {where}")
        print(f"wrote {plot}")
    return 0
